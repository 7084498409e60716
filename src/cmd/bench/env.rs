//! `iqrl bench env`: agent steps/s through the actor layer next to a plain Python loop.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchEnvArgs {}

/// Runs the command.
pub fn run(_a: BenchEnvArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
