//! `iqrl plot`: eval return, rank and active-codebook curves of run directories.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct PlotArgs {}

/// Runs the command.
pub fn run(_a: PlotArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
