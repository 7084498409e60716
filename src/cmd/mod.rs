//! Subcommands of `iqrl`, one module each. Those that step dm_control (`train`, `actor`,
//! `local`, `eval`, `bench env`) exist only with the `python` feature (the default); the
//! learner-only build (`--no-default-features`, `scripts/build-learner-binary`) leaves
//! them out and runs `learner`, `export`, `bench learner|ingest|seeds`, `config`, `tasks`,
//! `plot` and `report` without libpython.

#[cfg(feature = "python")]
mod actor;
mod bench;
mod config;
#[cfg(feature = "python")]
mod eval;
mod export;
mod learner;
#[cfg(feature = "python")]
mod local;
mod plot;
mod policy;
mod report;
mod signals;
#[cfg(feature = "python")]
mod sweep;
mod tasks;
#[cfg(feature = "python")]
mod train;

use clap::{Args, Subcommand};
use iqrl_common::config::{Config, Override};

/// What `iqrl` can do.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print the fully resolved configuration of a run as TOML.
    Config(config::ConfigArgs),
    /// List every dm_control and Gymnasium task with its sizes and tier, or probe one.
    Tasks(tasks::TasksArgs),
    /// Train in one process: collect an episode, update, evaluate (paper Algorithm 1).
    #[cfg(feature = "python")]
    Train(train::TrainArgs),
    /// Run the gRPC learner service that actors stream transitions to.
    Learner(learner::LearnerArgs),
    /// Run one actor process against a learner (train or eval role).
    #[cfg(feature = "python")]
    Actor(actor::ActorArgs),
    /// Start a learner, N actors and an evaluator as child processes on loopback.
    #[cfg(feature = "python")]
    Local(local::LocalArgs),
    /// Evaluate a run's checkpoint; optionally save a rendered episode as a video.
    #[cfg(feature = "python")]
    Eval(eval::EvalArgs),
    /// Plot eval return, latent rank and active codebook of run directories.
    Plot(plot::PlotArgs),
    /// Print a Markdown table of eval return at chosen env steps, per task and variant.
    Report(report::ReportArgs),
    /// Run tasks x seeds x a grid of settings as `iqrl train` runs in one sweep directory.
    #[cfg(feature = "python")]
    Sweep(sweep::SweepArgs),
    /// Export the encoder and policy of a run as one safetensors file.
    Export(export::ExportArgs),
    /// Speed measurements.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

impl Command {
    /// Whether this command runs learning updates in this process (and so benefits from
    /// the learner's allocator settings).
    pub fn trains(&self) -> bool {
        match self {
            #[cfg(feature = "python")]
            Command::Train(_) => true,
            Command::Learner(_) | Command::Bench(_) => true,
            _ => false,
        }
    }
}

/// Runs one subcommand.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Config(a) => config::run(a),
        Command::Tasks(a) => tasks::run(a),
        #[cfg(feature = "python")]
        Command::Train(a) => train::run(a),
        Command::Learner(a) => learner::run(a),
        #[cfg(feature = "python")]
        Command::Actor(a) => actor::run(a),
        #[cfg(feature = "python")]
        Command::Local(a) => local::run(a),
        #[cfg(feature = "python")]
        Command::Eval(a) => eval::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Report(a) => report::run(a),
        #[cfg(feature = "python")]
        Command::Sweep(a) => sweep::run(a),
        Command::Export(a) => export::run(a),
        Command::Bench(c) => bench::run(c),
    }
}

/// The keys `--set` may change on `--resume`: the budget, checkpoint cadence and
/// retention, logging, and the CPU threads libtorch uses (a run moved to a machine
/// with more cores learns the same way, though no longer bit for bit: sums over
/// threads add in another order). Every other key would make the continued run a
/// different run from the one its checkpoint belongs to.
pub const RESUME_KEYS: &[&str] = &[
    "train.env_steps",
    "train.checkpoint_every_episodes",
    "train.checkpoint_every_minutes",
    "train.keep_checkpoints",
    "system.log_every_updates",
    "system.torch_threads",
];

/// The flags every command that builds a run configuration takes.
#[derive(Debug, Clone, Args)]
pub struct ConfigFlags {
    /// Task as `domain-task` or `gym:<Id>` (see `iqrl tasks`), or your own environment as
    /// `py:MODULE:FUNCTION`; its preset is applied before the file and the overrides.
    #[arg(long)]
    pub task: Option<String>,
    /// A TOML file with any subset of the config's keys.
    #[arg(long, value_name = "FILE")]
    pub config: Option<std::path::PathBuf>,
    /// Override one key, e.g. `--set td3.batch_size=128` (repeatable; last wins).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub set: Vec<Override>,
}

impl ConfigFlags {
    /// Resolves defaults, preset, file and overrides (plus `extra`, applied last); for a
    /// custom (`py:`) environment, fills an empty `[custom_env]` from one instance of it.
    pub fn resolve(&self, extra: &[Override]) -> anyhow::Result<Config> {
        let mut all = self.set.clone();
        all.extend_from_slice(extra);
        let cfg = Config::resolve(self.task.as_deref(), self.config.as_deref(), &all)?;
        tasks::fill_custom_env(cfg)
    }
}
