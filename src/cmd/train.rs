//! `iqrl train`: the synchronous trainer (paper Algorithm 1 in one process) on
//! dm_control: K = `system.envs_per_actor` training environments (actor 0 of the run's
//! seeds) and one evaluation environment per `train.eval_episodes`.

use clap::Args;
use iqrl_actor::env::VecEnv;
use iqrl_common::config::Override;
use iqrl_common::env::{env_seeds, EVAL_ACTOR_ID};
use iqrl_common::rundir::RunDir;
use iqrl_learner::sync_trainer::SyncTrainer;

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
    let t = &cfg.train;
    let env = VecEnv::new(&t.task, cfg.system.envs_per_actor, t.seed, 0, t.action_repeat)?;
    let eval_seeds = env_seeds(t.seed, EVAL_ACTOR_ID, t.eval_episodes.max(1) as usize);
    let eval_env = VecEnv::with_seeds(&t.task, &eval_seeds, t.action_repeat)?;
    let mut trainer = SyncTrainer::new(cfg, run, env, eval_env)?;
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
