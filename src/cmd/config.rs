//! `iqrl config`: print the resolved configuration.

use clap::Args;

/// Flags of `iqrl config`.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    #[command(flatten)]
    flags: super::ConfigFlags,
}

/// Prints the configuration a run with these flags would use.
pub fn run(a: ConfigArgs) -> anyhow::Result<()> {
    let cfg = a.flags.resolve(&[])?;
    print!("{}", cfg.to_toml_string());
    Ok(())
}
