//! `encoder-estimator`: the command-line entry point. Each command lives in
//! its own file; `main` maps errors to exit code 1 and prints the chain once.

mod bench;
mod bench_child;
mod check;
mod cli;
mod design;
mod evaluate;
mod monitor;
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

fn main() {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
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
    };
    if let Err(e) = result {
        eprintln!("encoder-estimator: error: {e:#}");
        // A command may say which exit status its failure means (`tune`: 2 = no server).
        let code = e.downcast_ref::<tune::Failure>().map_or(1, |f| f.code);
        std::process::exit(code);
    }
}
