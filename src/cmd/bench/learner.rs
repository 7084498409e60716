//! `iqrl bench learner`: updates/s of the iQRL update at the paper configuration.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchLearnerArgs {}

/// Runs the command.
pub fn run(_a: BenchLearnerArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
