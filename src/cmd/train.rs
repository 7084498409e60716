//! `iqrl train`: the synchronous trainer (paper Algorithm 1 in one process).

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct TrainArgs {}

/// Runs the command.
pub fn run(_a: TrainArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
