//! `iqrl bench ingest`: transitions/s stored from M synthetic actors, weight broadcast latency.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct BenchIngestArgs {}

/// Runs the command.
pub fn run(_a: BenchIngestArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
