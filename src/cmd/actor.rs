//! `iqrl actor`: one actor process (train or eval role).

use clap::Args;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct ActorArgs {}

/// Runs the command.
pub fn run(_a: ActorArgs) -> anyhow::Result<()> {
    anyhow::bail!("not built yet")
}
