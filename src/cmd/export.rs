//! `iqrl export`: the encoder and policy as one safetensors file for PyTorch users.

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct ExportArgs {}

/// Runs the command.
pub fn run(_a: ExportArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
