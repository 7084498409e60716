//! `iqrl eval`: evaluate a checkpoint, optionally saving a video.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct EvalArgs {}

/// Runs the command.
pub fn run(_a: EvalArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
