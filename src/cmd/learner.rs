//! `iqrl learner`: the gRPC learner service.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct LearnerArgs {}

/// Runs the command.
pub fn run(_a: LearnerArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
