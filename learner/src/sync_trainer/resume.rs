//! Continuing a synchronous run from its latest checkpoint ([`SyncTrainer::resume`]).
//!
//! Checkpoints are written at episode ends, where the environments are between
//! episodes: what the next episodes depend on is then the agent (networks, optimisers,
//! its sampling generator, libtorch's generator: [`crate::checkpoint`]), the replay,
//! the trainer's counters and generator, the last update's statistics (logged with the
//! next evaluation), and the environments' generators that their resets draw from
//! ([`BatchEnv::rng_state`]). All of it is saved, so the continued run writes the same
//! rows as one that was never interrupted.

use serde::{Deserialize, Serialize};

use iqrl_common::config::Config;
use iqrl_common::env::BatchEnv;
use iqrl_common::rundir::RunDir;

use super::SyncTrainer;
use crate::checkpoint::{self, RngState};
use crate::error::{LearnerError, Result};
use crate::metrics::truncate_after;

/// The trainer's part of a checkpoint (its `extra`).
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    env_step: u64,
    episode: u64,
    /// Fields below are absent in checkpoints written before runs could be resumed.
    #[serde(default)]
    evaluated_last: bool,
    #[serde(default)]
    rng: Option<RngState>,
    /// The last update's statistics, values as `f64::to_bits` (exact, and NaN-safe).
    #[serde(default)]
    last_stats: Option<Vec<(String, u64)>>,
    #[serde(default)]
    train_env: Option<String>,
    #[serde(default)]
    eval_env: Option<String>,
}

fn env_err(what: &str) -> impl FnOnce(iqrl_common::env::EnvError) -> LearnerError + '_ {
    move |e| LearnerError::Env(format!("{what} environments: {e}").into())
}

impl<E: BatchEnv> SyncTrainer<E> {
    /// The trainer's state as a checkpoint's `extra`.
    pub(super) fn resume_state(&self) -> Result<serde_json::Value> {
        let state = TrainerState {
            env_step: self.env_step,
            episode: self.episode,
            evaluated_last: self.evaluated_last,
            rng: Some(RngState::of(&self.rng)),
            last_stats: (self.last_stats.is_some() || self.restored_stats.is_some()).then(|| {
                self.last_stats_values().into_iter().map(|(n, v)| (n, v.to_bits())).collect()
            }),
            train_env: self.env.rng_state().map_err(env_err("training"))?,
            eval_env: self.eval_env.rng_state().map_err(env_err("evaluation"))?,
        };
        Ok(serde_json::to_value(state).expect("the trainer state serialises"))
    }

    /// Continues the run in `run` from its latest checkpoint: `cfg` is the run's own
    /// (`config.toml`, with at most settings changed that do not change what is
    /// learned), `env` and `eval_env` freshly made as [`SyncTrainer::new`] takes them.
    /// Rows that the interrupted process wrote to `eval.csv` and `train.csv` after that
    /// checkpoint are dropped (they will be written again), and what a killed checkpoint
    /// writer left is removed (by [`SyncTrainer::new`]).
    pub fn resume(cfg: Config, run: RunDir, env: E, eval_env: E) -> Result<Self> {
        let dir = run.checkpoints_dir();
        let path = checkpoint::latest(&dir)?.ok_or_else(|| {
            LearnerError::Checkpoint(format!(
                "{} holds no checkpoint to resume from (a run writes one every \
                 train.checkpoint_every_episodes episodes, every \
                 train.checkpoint_every_minutes and at its end)",
                dir.display()
            ))
        })?;
        let bad = |why: String| LearnerError::Checkpoint(format!("{}: {why}", path.display()));
        let state: TrainerState =
            serde_json::from_value(checkpoint::read_extra(&path)?).map_err(|e| {
                bad(format!("no trainer counters ({e}); was it written by `iqrl train`?"))
            })?;
        let rng = state.rng.as_ref().ok_or_else(|| {
            bad("written before `iqrl train` could resume (no trainer generator state)".into())
        })?;
        let mut dropped = 0;
        for csv in [run.eval_csv(), run.train_csv()] {
            dropped += truncate_after(&csv, state.env_step)?;
        }
        let mut me = Self::new(cfg, run, env, eval_env)?;
        let (_, replay) = checkpoint::load(&path, &mut me.agent)?;
        me.torch_rng = super::seeds::TorchRng::capture(me.agent.device())?;
        me.replay = replay.ok_or_else(|| bad("holds no replay buffer".into()))?;
        me.rng = rng.restore()?;
        me.env_step = state.env_step;
        me.episode = state.episode;
        me.evaluated_last = state.evaluated_last;
        // Rates and the ETA count from here: the restored counts were not made in this
        // process's time.
        me.progress.resume_from(me.env_step, me.agent.updates());
        me.restored_stats = state
            .last_stats
            .map(|v| v.into_iter().map(|(n, bits)| (n, f64::from_bits(bits))).collect());
        for (saved, env, what) in [
            (&state.train_env, &mut me.env, "training"),
            (&state.eval_env, &mut me.eval_env, "evaluation"),
        ] {
            match saved {
                Some(s) => env.set_rng_state(s).map_err(env_err(what))?,
                None if env.rng_state().map_err(env_err(what))?.is_some() => {
                    return Err(bad(format!("holds no state of the {what} environments")));
                }
                None => {}
            }
        }
        let t = &me.cfg.train;
        me.cadence = checkpoint::Cadence::new(
            t.checkpoint_every_episodes as u64,
            t.checkpoint_every_minutes,
            me.episode,
        );
        tracing::info!(
            checkpoint = %path.display(), env_step = me.env_step, episode = me.episode,
            updates = me.agent.updates(), replay = me.replay.len(), dropped_rows = dropped,
            "resumed"
        );
        Ok(me)
    }
}
