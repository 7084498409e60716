//! `iqrl local`: learner, N actors and an evaluator as child processes on loopback.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct LocalArgs {}

/// Runs the command.
pub fn run(_a: LocalArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
