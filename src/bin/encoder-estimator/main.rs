//! `encoder-estimator`: the command-line entry point. Each command lives in
//! its own file; `main` maps errors to exit code 1 and prints the chain once.

mod cli;
mod design;
mod evaluate;
mod monitor;
mod serve;
mod source;

use clap::Parser;

/// Counts allocations of the real-time thread after start-up (`rt_allocations`).
#[global_allocator]
static GLOBAL: encoder_estimator::rt::alloc::CountingAllocator =
    encoder_estimator::rt::alloc::CountingAllocator;
use cli::{Cli, Command};

fn main() {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
        Command::Serve(a) => serve::run(&a),
        Command::Source(a) => source::run(&a),
        Command::Bench(_) => Err(anyhow::anyhow!("bench: not built yet")),
        Command::Design(args) => design::run(&args),
        Command::Monitor(a) => monitor::run(&a),
        Command::Evaluate(args) => evaluate::run(&args),
        Command::BenchChild(_) => Err(anyhow::anyhow!("bench-child: not built yet")),
    };
    if let Err(e) = result {
        eprintln!("encoder-estimator: error: {e:#}");
        std::process::exit(1);
    }
}
