//! `iqrl bench ...`: speed measurements (figures go to BENCHMARKS.md, never asserted).

#[cfg(feature = "python")]
mod env;
mod ingest;
mod learner;
mod seeds;

use clap::Subcommand;

use super::ConfigFlags;

/// The benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Agent steps/s through the actor layer, next to plain Python dm_control.
    #[cfg(feature = "python")]
    Env(env::BenchEnvArgs),
    /// Updates/s of the learner at the paper configuration (CPU and CUDA).
    Learner(learner::BenchLearnerArgs),
    /// Transitions/s the learner stores from M synthetic actors, and weight latency.
    Ingest(ingest::BenchIngestArgs),
    /// Agent updates/s of several seeds in one batched learner, against one process per
    /// seed and against one seed alone.
    Seeds(seeds::BenchSeedsArgs),
}

/// Runs one benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        #[cfg(feature = "python")]
        BenchCommand::Env(a) => env::run(a),
        BenchCommand::Learner(a) => learner::run(a),
        BenchCommand::Ingest(a) => ingest::run(a),
        BenchCommand::Seeds(a) => seeds::run(a),
    }
}

/// The config of `flags` for `task`, with `system.device` set to `device` (the bench's
/// `--device`, applied last).
fn config_on(
    flags: &ConfigFlags,
    task: &str,
    device: &str,
) -> anyhow::Result<iqrl_common::config::Config> {
    let mut flags = flags.clone();
    flags.task = Some(task.to_string());
    let extra = [iqrl_common::config::Override {
        key: "system.device".into(),
        value: toml::Value::String(device.to_string()),
    }];
    flags.resolve(&extra)
}
