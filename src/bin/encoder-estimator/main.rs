//! `encoder-estimator`: the command-line entry point. Each command lives in
//! its own file; `main` maps errors to exit code 1 and prints the chain once.

mod cli;
mod design;

use clap::Parser;
use cli::{Cli, Command};

fn main() {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
        Command::Serve(_) => Err(anyhow::anyhow!("serve: not built yet")),
        Command::Source(_) => Err(anyhow::anyhow!("source: not built yet")),
        Command::Bench(_) => Err(anyhow::anyhow!("bench: not built yet")),
        Command::Design(args) => design::run(&args),
        Command::Evaluate(_) => Err(anyhow::anyhow!("evaluate: not built yet")),
        Command::Monitor(_) => Err(anyhow::anyhow!("monitor: not built yet")),
        Command::BenchChild(_) => Err(anyhow::anyhow!("bench-child: not built yet")),
    };
    if let Err(e) = result {
        eprintln!("encoder-estimator: error: {e:#}");
        std::process::exit(1);
    }
}
