//! `encoder-estimator`: the command-line entry point. Each command lives in
//! its own file; `main` maps errors to exit code 1 and prints the chain once.

mod bench;
mod bench_child;
mod check;
mod cli;
mod design;
mod encoder_args;
mod evaluate;
mod evaluate_common;
mod monitor;
mod plot;
mod publish_times;
mod record;
mod replay;
mod serve;
mod source;
mod tune;

use clap::Parser;
use cli::{Cli, Command};

/// Counts allocations of the real-time thread after start-up (`rt_allocations`).
#[global_allocator]
static GLOBAL: encoder_estimator::rt::alloc::CountingAllocator =
    encoder_estimator::rt::alloc::CountingAllocator;

/// Whether a panic's payload is std's "failed printing to stdout: Broken pipe".
fn is_broken_stdout(payload: &(dyn std::any::Any + Send)) -> bool {
    let text = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("");
    text.starts_with("failed printing to stdout") && text.contains("Broken pipe")
}

/// Whether an error is a write to a closed pipe (`evaluate --csv - | head`).
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Err(e) = encoder_estimator::filter::simd::check_kernel_env() {
        anyhow::bail!("{e}");
    }
    match cli.command {
        Command::Serve(a) => serve::run(&a),
        Command::Source(a) => source::run(&a),
        Command::Bench(a) => bench::run(&a),
        Command::Design(args) => design::run(&args),
        Command::Monitor(a) => monitor::run(&a),
        Command::Evaluate(args) => evaluate::run(&args),
        Command::BenchChild(a) => bench_child::run(&a),
        Command::Tune(a) => tune::run(&a),
        Command::Record(a) => record::run(&a),
        Command::Check(a) => check::run(&a),
    }
}

/// Exit status: 0 done; 1 an error (printed once, as a chain); `tune` 2 when no
/// server answered. A closed stdout (`evaluate | head -1`) ends any command
/// quietly with status 0, as the readers of a pipe expect: the panic of
/// `println!` is caught after unwinding (so every iceoryx2 resource is
/// dropped), a write error of kind `BrokenPipe` likewise.
fn main() {
    // The library's warnings on stderr, as the command line's own lines.
    encoder_estimator::log::set_sink(encoder_estimator::log::stderr);
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_broken_stdout(info.payload()) {
            default_hook(info);
        }
    }));
    let cli = Cli::parse();
    let result = match std::panic::catch_unwind(move || run(cli)) {
        Ok(r) => r,
        Err(payload) if is_broken_stdout(payload.as_ref()) => std::process::exit(0),
        Err(payload) => std::panic::resume_unwind(payload),
    };
    if let Err(e) = result {
        if is_broken_pipe(&e) {
            std::process::exit(0);
        }
        eprintln!("encoder-estimator: error: {e:#}");
        // A command may say which exit status its failure means (`tune`: 2 = no server).
        let code = e.downcast_ref::<tune::Failure>().map_or(1, |f| f.code);
        std::process::exit(code);
    }
}
