//! `iqrl`: the one user-facing binary. Each subcommand lives in `cmd/<name>.rs`, parses
//! its flags there and calls into the library crates.

mod cmd;
mod logfile;
mod plot;
mod wandb;

use clap::Parser;

/// iQRL (implicitly Quantized Reinforcement Learning) at scale.
#[derive(Debug, Parser)]
#[command(name = "iqrl", version, about, propagate_version = true)]
struct Cli {
    /// Log level filter (error, warn, info, debug, trace, or a tracing filter such as
    /// `iqrl_learner=debug`); RUST_LOG is used when this is not given.
    #[arg(long, global = true, env = "IQRL_LOG")]
    log_level: Option<String>,
    #[command(subcommand)]
    cmd: cmd::Command,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    init_tracing(cli.log_level.as_deref());
    if cli.cmd.trains() {
        // Before any tensor exists: keeps libtorch's freed CPU memory in the heap
        // (see iqrl_learner::host_memory; ~10% more updates/s on CPU, BENCHMARKS.md).
        iqrl_learner::host_memory::keep_freed_memory();
    }
    match cmd::run(cli.cmd) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn init_tracing(level: Option<&str>) {
    use tracing_subscriber::EnvFilter;
    let filter = match level {
        Some(l) => EnvFilter::new(l),
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    use tracing_subscriber::prelude::*;
    // stderr for people, and the run's log file (plain text) once a command attaches it.
    tracing_subscriber::registry()
        .with(filter)
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
        .with(tracing_subscriber::fmt::layer().with_ansi(false).with_writer(logfile::writer))
        .init();
}
