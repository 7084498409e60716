//! `iqrl train`: the synchronous trainer (paper Algorithm 1 in one process) on
//! dm_control, Gymnasium or a custom environment: K = `system.envs_per_actor` training
//! environments (actor 0 of the run's seeds) and one evaluation environment per
//! `train.eval_episodes`. `--resume RUN_DIR`
//! continues an interrupted run from its latest checkpoint, with the config stored there.
//! `--seeds 1,2,3` trains several seeds in one process (`seeds`). SIGINT or SIGTERM stops
//! the run at the next episode end after a checkpoint (a second one exits at once).

mod seeds;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::Args;
use iqrl_actor::env::VecEnv;
use iqrl_common::config::{Config, Override};
use iqrl_common::env::{env_seeds, EVAL_ACTOR_ID};
use iqrl_common::rundir::RunDir;
use iqrl_learner::sync_trainer::SyncTrainer;

use super::{ConfigFlags, RESUME_KEYS};

/// Flags of this command.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigFlags,
    /// Run seed (same as `--set train.seed=S`).
    #[arg(long, conflicts_with = "resume")]
    seed: Option<u64>,
    /// Train these seeds in one process, their updates batched over the seeds (e.g.
    /// `--seeds 1,2,3`); each seed gets its own run directory `s<seed>/` under the
    /// group's directory (`--run-dir`, or `runs/<task>-seeds1-2-3-<time>/`).
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["seed", "resume"])]
    seeds: Vec<u64>,
    /// Environment steps to train for (same as `--set train.env_steps=N`).
    #[arg(long)]
    env_steps: Option<u64>,
    /// Write the run here instead of `runs/<task>-s<seed>-<time>/` (with `--seeds`: the
    /// group's directory).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    run_dir: Option<std::path::PathBuf>,
    /// Continue the run in RUN_DIR from its latest checkpoint, with its `config.toml`
    /// (`--set` may change only the budget, checkpointing and logging keys).
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<std::path::PathBuf>,
    /// Log the run to Weights & Biases (offline unless logged in; README, "Weights &
    /// Biases"); a resumed run continues the same W&B run.
    #[arg(long)]
    wandb: bool,
}

/// Runs the command.
pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    if a.wandb {
        crate::wandb::check()?;
    }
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
    if !a.seeds.is_empty() {
        return seeds::run_new(&a, &extra);
    }
    if let Some(dir) = a.resume.as_deref().filter(|d| seeds::is_group(d)) {
        if a.config.task.is_some() || a.config.config.is_some() {
            bail!("--resume takes the runs' own config.toml; drop --task and --config");
        }
        let mut overrides = a.config.set.clone();
        overrides.extend(extra);
        return seeds::run_resume(dir, &overrides, a.wandb);
    }
    let (cfg, run) = match &a.resume {
        Some(dir) => {
            if a.config.task.is_some() || a.config.config.is_some() {
                bail!("--resume takes the run's own config.toml; drop --task and --config");
            }
            let mut overrides = a.config.set.clone();
            overrides.extend(extra);
            let run = RunDir::open(dir)?;
            let cfg = resume_config(run.read_config()?, &overrides)?;
            run.write_config(&cfg)?;
            (cfg, run)
        }
        None => {
            let cfg = a.config.resolve(&extra)?;
            let run = RunDir::create(&cfg, a.run_dir.as_deref())?;
            (cfg, run)
        }
    };
    crate::logfile::attach(&run.log_path("train"))?;
    println!("RUN_DIR {}", run.root().display());
    let stop = watch_stop_signals()?;
    let (env, eval_env) = envs(&cfg)?;
    let mut trainer = match a.resume {
        Some(_) => {
            let root = run.root().display().to_string();
            let trainer = SyncTrainer::resume(cfg.clone(), run, env, eval_env)
                .with_context(|| format!("resuming {root}"))?;
            if trainer.env_step() >= cfg.train.env_steps {
                bail!(
                    "{root} is complete ({} of train.env_steps = {} env steps); pass \
                     --env-steps N with a larger N to train on",
                    trainer.env_step(),
                    cfg.train.env_steps
                );
            }
            println!("RESUMED at env_step {}", trainer.env_step());
            trainer
        }
        None => SyncTrainer::new(cfg, run, env, eval_env)?,
    };
    trainer.stop_on(stop);
    let wandb = a.wandb.then(|| crate::wandb::Sidecar::start(trainer.run_dir())).transpose()?;
    let evals = crate::wandb::finish(wandb, trainer.run().map_err(anyhow::Error::from))?;
    if trainer.stopped() {
        print_stopped(trainer.env_step(), trainer.run_dir().root());
        return Ok(());
    }
    if let Some(last) = evals.last() {
        println!(
            "final eval: env_step {} return {:.1} +- {:.1}",
            last.env_step, last.return_mean, last.return_std
        );
    }
    println!("RUN_DIR {}", trainer.run_dir().root().display());
    Ok(())
}

/// The flag SIGINT and SIGTERM set: the run stops at the next episode end, after a
/// checkpoint; a second signal exits at once.
fn watch_stop_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    super::signals::watch_twice(stop.clone()).context("installing SIGINT/SIGTERM")?;
    Ok(stop)
}

fn print_stopped(env_step: u64, dir: &std::path::Path) {
    println!(
        "stopped at env_step {env_step}, checkpoint written; continue with `iqrl train \
         --resume {}`",
        dir.display()
    );
}

/// The training environments of a run (actor 0 of its seed) and its evaluation ones.
fn envs(cfg: &Config) -> anyhow::Result<(VecEnv, VecEnv)> {
    let t = &cfg.train;
    let env = VecEnv::new(&t.task, cfg.system.envs_per_actor, t.seed, 0, t.action_repeat)?;
    let eval_seeds = env_seeds(t.seed, EVAL_ACTOR_ID, t.eval_episodes.max(1) as usize);
    let eval_env = VecEnv::with_seeds(&t.task, &eval_seeds, t.action_repeat)?;
    iqrl_actor::env::check_same_shape(env.spec(), &iqrl_common::TaskSpec::of_config(cfg)?)?;
    Ok((env, eval_env))
}

/// The run's stored config with `overrides` applied; a key outside [`RESUME_KEYS`] is
/// an error naming it, and each changed value is logged.
fn resume_config(stored: Config, overrides: &[Override]) -> anyhow::Result<Config> {
    if let Some(o) = overrides.iter().find(|o| !RESUME_KEYS.contains(&o.key.as_str())) {
        bail!(
            "`{}` cannot change on --resume: the checkpoint was trained with the run's \
             config.toml, and a continued run must be the same run; keys that may change: {}",
            o.key,
            RESUME_KEYS.join(", ")
        );
    }
    let cfg = stored.with_overrides(overrides)?;
    if cfg.system.torch_threads != stored.system.torch_threads {
        tracing::warn!(
            from = stored.system.torch_threads,
            to = cfg.system.torch_threads,
            "--resume with other torch threads: the run goes on with the same settings, but \
             its results will not match an uninterrupted run bit for bit"
        );
    }
    if cfg != stored {
        tracing::warn!(
            overrides = ?overrides.iter().map(|o| format!("{}={}", o.key, o.value)).collect::<Vec<_>>(),
            "--resume: the run's config.toml is updated with these values"
        );
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resume_takes_only_budget_checkpoint_and_logging_keys() {
        let stored = Config::default();
        let ok: Vec<Override> = [
            "train.env_steps=5000",
            "system.log_every_updates=7",
            "train.keep_checkpoints=0",
            "system.torch_threads=3",
        ]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
        let cfg = resume_config(stored.clone(), &ok).unwrap();
        assert_eq!(
            (cfg.train.env_steps, cfg.system.log_every_updates, cfg.train.keep_checkpoints),
            (5000, 7, 0)
        );
        assert_eq!(cfg.system.torch_threads, 3);
        assert_eq!((cfg.td3, cfg.train.seed), (stored.td3.clone(), stored.train.seed));
        for bad in ["td3.lr=0.1", "train.seed=2", "train.task=cartpole-balance"] {
            let err = resume_config(stored.clone(), &[bad.parse().unwrap()]).unwrap_err();
            let msg = format!("{err:#}");
            assert!(msg.contains(bad.split('=').next().unwrap()), "{msg}");
            assert!(msg.contains("cannot change on --resume"), "{msg}");
        }
        let err = resume_config(stored, &["train.env_steps=-1".parse().unwrap()]).unwrap_err();
        assert!(format!("{err:#}").contains("env_steps"), "{err:#}");
    }
}
