//! The policy of a run directory's checkpoint, as `iqrl eval` and `iqrl export` need it:
//! the run's config, the task's spec (from the static table: no Python needed), and an
//! [`ActingPolicy`] holding the checkpoint's encoder and actor weights.
//!
//! The checkpoint is read through the learner's own code (`checkpoint::load` into an
//! `Agent` built from the run's config, then `Agent::acting_weights`), so what is
//! evaluated and exported is exactly what the actors ran.

use std::path::{Path, PathBuf};

use anyhow::bail;
use iqrl_common::nets::ActingPolicy;
use iqrl_common::rundir::RunDir;
use iqrl_common::{weights, Config, TaskSpec};
use iqrl_learner::agent::Agent;
use iqrl_learner::checkpoint;
use tch::{nn, Device};

/// A run's policy loaded from one checkpoint, on the CPU.
pub struct LoadedPolicy {
    /// Its config.toml.
    pub cfg: Config,
    /// The task's spec.
    pub spec: TaskSpec,
    /// The checkpoint folder read.
    pub checkpoint: PathBuf,
    /// Env steps of the run when the checkpoint was written.
    pub env_step: u64,
    /// Holds the policy's variables (`encoder.*`, `actor.*`).
    pub vs: nn::VarStore,
    /// The encoder and actor (`iqrl eval` acts with them; the learner-only build has no
    /// `iqrl eval`).
    #[cfg_attr(not(feature = "python"), allow(dead_code))]
    pub policy: ActingPolicy,
}

impl LoadedPolicy {
    /// Loads the checkpoint `ckpt-<which>` (the latest when `None`) of `run_dir`.
    /// `expect_task`: refuse a run of another task.
    pub fn load(
        run_dir: &Path,
        which: Option<u64>,
        expect_task: Option<&str>,
    ) -> anyhow::Result<Self> {
        let run = RunDir::open(run_dir)?;
        let cfg = run.read_config()?;
        if let Some(want) = expect_task {
            let want_task = iqrl_common::tasks::find(want)?;
            let have_task = iqrl_common::tasks::find(&cfg.train.task)?;
            if want_task.name != have_task.name {
                bail!(
                    "{} is a run of task {}, not {want}; pick a run directory of {want}",
                    run_dir.display(),
                    cfg.train.task
                );
            }
        }
        let ckpt = find_checkpoint(&run, which)?;
        let spec = TaskSpec::of_config(&cfg)?;
        let mut agent = Agent::new(&cfg, &spec, Device::Cpu)?;
        let (extra, _) = checkpoint::load(&ckpt, &mut agent).map_err(|e| {
            anyhow::anyhow!(
                "checkpoint {} is corrupt, incomplete or not of this run's task {} \
                 (obs {}, action {}): {e}",
                ckpt.display(),
                cfg.train.task,
                spec.obs_dim,
                spec.action_dim
            )
        })?;
        let env_step = extra.get("env_step").and_then(|v| v.as_u64()).unwrap_or(0);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let policy = ActingPolicy::new(
            &vs.root(),
            &cfg,
            spec.obs_dim,
            spec.action_dim,
            &spec.action_low,
            &spec.action_high,
        );
        weights::decode_into(&mut vs, &agent.acting_weights()?)?;
        Ok(Self { cfg, spec, checkpoint: ckpt, env_step, vs, policy })
    }
}

/// The newest checkpoint at update count N for `--checkpoint N`, else the one
/// `checkpoints/latest` names.
fn find_checkpoint(run: &RunDir, which: Option<u64>) -> anyhow::Result<PathBuf> {
    let dir = run.checkpoints_dir();
    let all = checkpoint::list(&dir)?;
    let available = || -> String {
        let mut counts: Vec<String> = all.iter().map(|e| e.updates.to_string()).collect();
        counts.dedup();
        if counts.is_empty() {
            "none".into()
        } else {
            counts.join(", ")
        }
    };
    let path = match which {
        Some(n) => match all.iter().rev().find(|e| e.updates == n) {
            Some(e) => e.path.clone(),
            None => bail!(
                "{} has no checkpoint {n} (checkpoints are named by update count; \
                 available: {})",
                run.root().display(),
                available()
            ),
        },
        None => match checkpoint::latest(&dir)? {
            Some(p) if p.is_dir() => p,
            Some(p) => bail!(
                "{}/latest names {}, which does not exist; pass --checkpoint N (available: {})",
                dir.display(),
                p.display(),
                available()
            ),
            None => bail!(
                "{} has no checkpoint yet (no checkpoints/latest); the run saves one every \
                 train.checkpoint_every_episodes episodes and at its end",
                run.root().display()
            ),
        },
    };
    Ok(path)
}
