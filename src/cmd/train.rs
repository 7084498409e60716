//! `iqrl train`: the synchronous trainer (paper Algorithm 1 in one process).

use clap::Args;
use iqrl_common::config::Override;
use iqrl_common::rundir::RunDir;

use super::ConfigFlags;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigFlags,
    /// Run seed (same as `--set train.seed=S`).
    #[arg(long)]
    seed: Option<u64>,
    /// Environment steps to train for (same as `--set train.env_steps=N`).
    #[arg(long)]
    env_steps: Option<u64>,
    /// Write the run here instead of `runs/<task>-s<seed>-<time>/`.
    #[arg(long, value_name = "DIR")]
    run_dir: Option<std::path::PathBuf>,
}

/// Runs the command.
pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let mut extra = Vec::new();
    if let Some(s) = a.seed {
        extra.push(Override { key: "train.seed".into(), value: toml::Value::Integer(s as i64) });
    }
    if let Some(n) = a.env_steps {
        extra.push(Override {
            key: "train.env_steps".into(),
            value: toml::Value::Integer(n as i64),
        });
    }
    let cfg = a.config.resolve(&extra)?;
    let run = RunDir::create(&cfg, a.run_dir.as_deref())?;
    crate::logfile::attach(&run.log_path("train"))?;
    println!("RUN_DIR {}", run.root().display());
    let mut trainer = iqrl_learner::train::SyncTrainer::new(cfg, run)?;
    let evals = trainer.run()?;
    if let Some(last) = evals.last() {
        println!(
            "final eval: env_step {} return {:.1} +- {:.1}",
            last.env_step, last.return_mean, last.return_std
        );
    }
    println!("RUN_DIR {}", trainer.run_dir().root().display());
    Ok(())
}
