//! `iqrl train --seeds 1,2,3`: several seeds in one process, their updates batched over
//! the seeds ([`iqrl_learner::sync_trainer::SeedGroup`]). The group's directory holds one
//! ordinary run directory per seed, `s<seed>/`, so `iqrl plot GROUP_DIR` draws them as
//! seeds of one variant and `iqrl eval` / `iqrl export` take each as they take any run.
//! `iqrl train --resume GROUP_DIR` continues the whole group.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use iqrl_common::config::{Config, Override};
use iqrl_common::rundir::RunDir;
use iqrl_learner::sync_trainer::{SeedGroup, SyncTrainer};

use super::{envs, resume_config, TrainArgs};

/// Whether `dir` is a group directory: no run of its own, run directories `s<seed>/` in it.
pub fn is_group(dir: &Path) -> bool {
    !dir.join("config.toml").exists() && !seed_dirs(dir).is_empty()
}

/// The seeds' run directories of a group, in seed order.
fn seed_dirs(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut dirs: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("config.toml").is_file())
        .filter_map(|p| {
            let seed = p.file_name()?.to_str()?.strip_prefix('s')?.parse().ok()?;
            Some((seed, p))
        })
        .collect();
    dirs.sort();
    dirs.into_iter().map(|(_, p)| p).collect()
}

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
    train(trainers, &group)
}

/// Continues the group in `group` from its seeds' latest checkpoints.
pub fn run_resume(group: &Path, overrides: &[Override]) -> anyhow::Result<()> {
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
    train(trainers, group)
}

fn train(trainers: Vec<SyncTrainer<iqrl_actor::env::VecEnv>>, group: &Path) -> anyhow::Result<()> {
    let mut g = SeedGroup::new(trainers)?;
    let evals = g.run()?;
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
