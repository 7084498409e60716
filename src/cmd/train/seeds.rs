//! `iqrl train --seeds 1,2,3`: several seeds in one process, their updates batched over
//! the seeds ([`iqrl_learner::sync_trainer::SeedGroup`]). The group's directory holds one
//! ordinary run directory per seed, `s<seed>/`, so `iqrl plot GROUP_DIR` draws them as
//! seeds of one variant and `iqrl eval` / `iqrl export` take each as they take any run.
//! `iqrl train --resume GROUP_DIR` continues the whole group.

use std::path::Path;

use anyhow::{bail, Context};
use iqrl_common::config::{Config, Override};
pub use iqrl_common::rundir::is_group;
use iqrl_common::rundir::{group_seed_dirs as seed_dirs, RunDir};
use iqrl_learner::sync_trainer::{SeedGroup, SyncTrainer};

use super::{envs, resume_config, TrainArgs};

/// A new group for `seeds` (`extra` as `iqrl train` builds it, without the seed).
pub fn run_new(a: &TrainArgs, extra: &[Override]) -> anyhow::Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    if let Some(s) = a.seeds.iter().find(|s| !seen.insert(**s)) {
        bail!("--seeds lists seed {s} twice; give each seed once");
    }
    let base_cfg = a.config.resolve(extra)?;
    if let Some(why) = iqrl_learner::seed_batch::unsupported(&base_cfg) {
        bail!("--seeds: {why}");
    }
    let group = match &a.run_dir {
        Some(d) => d.clone(),
        None => RunDir::fresh_group_path(
            Path::new(&base_cfg.system.runs_dir),
            &base_cfg.train.task,
            &a.seeds,
        ),
    };
    if group.join("config.toml").exists() || !seed_dirs(&group).is_empty() {
        bail!("{} already holds runs; pick another --run-dir or remove it", group.display());
    }
    let mut trainers = Vec::with_capacity(a.seeds.len());
    for &seed in &a.seeds {
        let mut cfg = base_cfg.clone();
        cfg.train.seed = seed;
        let run = RunDir::create(&cfg, Some(&group.join(format!("s{seed}"))))?;
        if trainers.is_empty() {
            crate::logfile::attach(&run.log_path("train"))?;
        }
        let (env, eval_env) = envs(&cfg)?;
        trainers.push(SyncTrainer::new(cfg, run, env, eval_env)?);
    }
    println!("GROUP_DIR {}", group.display());
    train(trainers, &group, a.wandb)
}

/// Continues the group in `group` from its seeds' latest checkpoints.
pub fn run_resume(group: &Path, overrides: &[Override], wandb: bool) -> anyhow::Result<()> {
    let mut trainers = Vec::new();
    for dir in seed_dirs(group) {
        let run = RunDir::open(&dir)?;
        let cfg: Config = resume_config(run.read_config()?, overrides)?;
        run.write_config(&cfg)?;
        if trainers.is_empty() {
            crate::logfile::attach(&run.log_path("train"))?;
        }
        let (env, eval_env) = envs(&cfg)?;
        let root = dir.display().to_string();
        let t = SyncTrainer::resume(cfg, run, env, eval_env)
            .with_context(|| format!("resuming {root}"))?;
        trainers.push(t);
    }
    if trainers.iter().all(|t| t.env_step() >= t.config().train.env_steps) {
        bail!("{} is complete; pass --env-steps N with a larger N to train on", group.display());
    }
    println!("RESUMED group {} at env_step {}", group.display(), trainers[0].env_step());
    train(trainers, group, wandb)
}

fn train(
    trainers: Vec<SyncTrainer<iqrl_actor::env::VecEnv>>,
    group: &Path,
    wandb: bool,
) -> anyhow::Result<()> {
    // One W&B run per seed, grouped by the group's directory.
    let sidecars = match wandb {
        true => trainers
            .iter()
            .map(|t| crate::wandb::Sidecar::start(t.run_dir()))
            .collect::<anyhow::Result<Vec<_>>>()?,
        false => Vec::new(),
    };
    let stop = super::watch_stop_signals()?;
    let mut g = SeedGroup::new(trainers)?;
    g.stop_on(stop);
    let evals = g.run().map_err(anyhow::Error::from);
    for s in sidecars {
        s.finish(evals.is_ok());
    }
    let evals = evals?;
    if g.stopped() {
        super::print_stopped(g.trainers()[0].env_step(), group);
        return Ok(());
    }
    for (k, (t, rows)) in g.trainers().iter().zip(&evals).enumerate() {
        let seed = t.config().train.seed;
        match rows.last() {
            _ if g.diverged(k) => println!("seed {seed}: stopped, its losses diverged"),
            Some(last) => println!(
                "seed {seed}: final eval: env_step {} return {:.1} +- {:.1}",
                last.env_step, last.return_mean, last.return_std
            ),
            None => println!("seed {seed}: no evaluation"),
        }
    }
    println!("GROUP_DIR {}", group.display());
    Ok(())
}
