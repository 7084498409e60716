//! The synchronous trainer: the paper's Algorithm 1 in one process, the reference that
//! the distributed mode must match.
//!
//! Per training episode (K = `system.envs_per_actor` environments in lockstep; the
//! paper's setting is K = 1):
//! 1. collect one episode from each environment into the replay (each to its own end:
//!    an environment whose episode ended first waits, parked, for the others), with
//!    `train.random_policy` for the first `train.random_episodes` episodes (uniform random
//!    actions, or the untrained actor with noise std `explore.std_start`) and afterwards
//!    the actor with Gaussian noise of std `schedule x action scale` ([`crate::schedule`]);
//! 2. every `train.eval_every_episodes` episodes: evaluate `train.eval_episodes`
//!    deterministic episodes (run in lockstep) and the latent diagnostics on a replay
//!    batch, one row of `eval.csv` (the row at the end of the random episodes is the
//!    "start of training" row, before any update);
//! 3. once the random episodes are done: `transitions x train.utd` updates, the
//!    transitions of the K episodes just collected;
//! 4. every `train.checkpoint_every_episodes` episodes, and at the first episode end
//!    `train.checkpoint_every_minutes` after the last one: a checkpoint, replay included.
//!
//! After the last episode: a final evaluation (unless step 2 just did one) and a
//! checkpoint. A stop asked for from outside ([`SyncTrainer::stop_on`]: the binary sets it
//! on SIGINT or SIGTERM) ends the run at the next episode end instead, after a checkpoint
//! there, so that `--resume` goes on exactly as if nothing had stopped it. On CPU the
//! same seed gives the same `eval.csv`, and so does a run interrupted and continued from
//! its latest checkpoint ([`SyncTrainer::resume`]).
//!
//! The trainer is generic over [`BatchEnv`]: the binary hands it dm_control, Gymnasium or
//! custom environments (`iqrl_actor::env::VecEnv`), K training environments of actor 0
//! and one evaluation environment per evaluation episode, seeded
//! `env_seed(seed, EVAL_ACTOR_ID, i)`.

mod resume;
mod seeds;

pub use seeds::SeedGroup;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use iqrl_common::config::{Config, RandomPolicy};
use iqrl_common::env::{mean_std, run_episodes, BatchEnv};
use iqrl_common::rundir::RunDir;

use crate::agent::{replay_window, Agent, UpdateStats};
use crate::checkpoint::{remove_stale_temporaries, Cadence};
use crate::diagnostics::{diagnose, diagnostic_batch, LatentDiagnostics};
use crate::error::{LearnerError, Result};
use crate::metrics::{Progress, RunLogger};
use crate::replay::ReplayBuffer;
use crate::schedule::exploration_std;

/// One evaluation: returns and diagnostics.
#[derive(Debug, Clone)]
pub struct EvalRow {
    /// Environment steps of training collected so far.
    pub env_step: u64,
    /// Training episodes completed.
    pub episode: u64,
    /// Mean undiscounted return of the deterministic episodes.
    pub return_mean: f64,
    /// Population std of the returns.
    pub return_std: f64,
    /// Latent diagnostics on a replay batch (`None` before the replay holds a window).
    pub diagnostics: Option<LatentDiagnostics>,
}

/// Algorithm 1 in one process; see the module docs.
pub struct SyncTrainer<E: BatchEnv> {
    cfg: Config,
    run: RunDir,
    logger: RunLogger,
    agent: Agent,
    replay: ReplayBuffer,
    env: E,
    eval_env: E,
    rng: ChaCha8Rng,
    env_step: u64,
    episode: u64,
    last_stats: Option<UpdateStats>,
    /// The last update's statistics as a resumed checkpoint held them (until this
    /// process has made an update of its own).
    restored_stats: Option<Vec<(String, f64)>>,
    /// The latest episode's evaluation has run and no update followed it.
    evaluated_last: bool,
    /// When the next checkpoint is due.
    cadence: Cadence,
    evals: Vec<EvalRow>,
    started: Instant,
    /// The live progress line (a log line every 30 s when stderr is no terminal).
    progress: Progress,
    /// libtorch's generators as this trainer's agent left them when it was built or
    /// restored: where a [`SeedGroup`] starts this seed's own generator.
    torch_rng: seeds::TorchRng,
    /// Set from outside to end the run at the next episode end ([`SyncTrainer::stop_on`]).
    stop: Option<Arc<AtomicBool>>,
    /// The run ended at a stop, before its budget.
    stopped: bool,
}

impl<E: BatchEnv> SyncTrainer<E> {
    /// Builds agent and replay for `cfg`, writing into `run`; `env` are the K training
    /// environments, `eval_env` the evaluation ones (one per evaluation episode).
    pub fn new(cfg: Config, run: RunDir, env: E, eval_env: E) -> Result<Self> {
        if cfg.system.torch_threads > 0 {
            tch::set_num_threads(cfg.system.torch_threads);
        }
        let spec = env.spec().clone();
        if spec.task != iqrl_common::tasks::find(&cfg.train.task)?.name {
            return Err(LearnerError::Env(
                format!("the environments run {}, the config trains {}", spec.task, cfg.train.task)
                    .into(),
            ));
        }
        let agent = Agent::new(&cfg, &spec, crate::device::device_of(&cfg)?)?;
        let torch_rng = seeds::TorchRng::capture(agent.device())?;
        let replay = ReplayBuffer::new(
            cfg.td3.buffer_size,
            spec.obs_dim,
            spec.action_dim,
            replay_window(&cfg),
        );
        remove_stale_temporaries(&run.checkpoints_dir())?;
        let logger = RunLogger::new(&run)?;
        let t = &cfg.train;
        let progress = Progress::new(t.env_steps);
        let cadence =
            Cadence::new(t.checkpoint_every_episodes as u64, t.checkpoint_every_minutes, 0);
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(t.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xac7),
            cfg,
            run,
            logger,
            agent,
            replay,
            env,
            eval_env,
            env_step: 0,
            episode: 0,
            last_stats: None,
            restored_stats: None,
            evaluated_last: false,
            cadence,
            evals: Vec::new(),
            started: Instant::now(),
            progress,
            torch_rng,
            stop: None,
            stopped: false,
        })
    }

    /// Ends [`SyncTrainer::run`] at the first episode end after `stop` is set, with a
    /// checkpoint there (the run is then resumable to the same rows as an uninterrupted one).
    pub fn stop_on(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }

    /// Whether the last [`SyncTrainer::run`] ended at a stop, before `train.env_steps`.
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    fn stop_asked(&self) -> bool {
        self.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst))
    }

    /// The run directory.
    pub fn run_dir(&self) -> &RunDir {
        &self.run
    }

    /// The run's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The agent.
    pub fn agent(&self) -> &Agent {
        &self.agent
    }

    /// Environment steps collected so far.
    pub fn env_step(&self) -> u64 {
        self.env_step
    }

    /// Evaluations so far (by this process).
    pub fn evals(&self) -> &[EvalRow] {
        &self.evals
    }

    /// Trains until `train.env_steps`, or until a stop ([`SyncTrainer::stop_on`]);
    /// returns every evaluation.
    pub fn run(&mut self) -> Result<Vec<EvalRow>> {
        let t = self.cfg.train.clone();
        while self.env_step < t.env_steps {
            let transitions = self.collect_episode()?;
            self.evaluated_last = false;
            if self.episode.is_multiple_of(t.eval_every_episodes as u64) {
                self.evaluate()?;
                self.evaluated_last = true;
            }
            if self.episode >= t.random_episodes as u64 {
                let n = (transitions as f64 * t.utd).round() as u64;
                for _ in 0..n {
                    let stats = self
                        .agent
                        .update(&mut self.replay)?
                        .carrying_actor_loss(self.last_stats.as_ref());
                    if stats.updates % self.cfg.system.log_every_updates.max(1) == 0 {
                        self.log_train(&stats)?;
                    }
                    self.last_stats = Some(stats);
                    self.restored_stats = None;
                    self.progress.update(self.env_step, self.agent.updates());
                }
                if n > 0 {
                    self.evaluated_last = false;
                }
            }
            self.progress.update(self.env_step, self.agent.updates());
            let due = self.cadence.due(self.episode, Instant::now());
            let stop = self.stop_asked() && self.env_step < t.env_steps;
            if due || stop {
                self.checkpoint()?;
            }
            if stop {
                self.stopped = true;
                self.progress.finish();
                tracing::info!(
                    env_step = self.env_step,
                    episode = self.episode,
                    updates = self.agent.updates(),
                    "stopped at an episode end, after a checkpoint"
                );
                return Ok(self.evals.clone());
            }
        }
        if !self.evaluated_last {
            self.evaluate()?;
        }
        self.checkpoint()?;
        self.progress.finish();
        Ok(self.evals.clone())
    }

    fn explore_std(&self) -> Option<f64> {
        let r = self.cfg.train.random_episodes as u64;
        (self.episode >= r).then(|| exploration_std(&self.cfg.explore, self.episode - r))
    }

    /// One episode from every training environment, each to its own end; returns the
    /// transitions collected (agent steps, all K envs together).
    fn collect_episode(&mut self) -> Result<usize> {
        let spec = self.env.spec().clone();
        let (k, od, ad) = (self.env.num_envs(), spec.obs_dim, spec.action_dim);
        let std = self.explore_std();
        let mut obs = self.env.reset().map_err(LearnerError::Env)?;
        for i in 0..k {
            self.replay.begin_episode(i as u64, &obs[i * od..(i + 1) * od])?;
        }
        let mut transitions = 0usize;
        let mut ended = vec![false; k];
        loop {
            let actions: Vec<f32> = match (std, self.cfg.train.random_policy) {
                (Some(s), _) => self.agent.act(&obs, s),
                (None, RandomPolicy::InitialPolicy) => {
                    self.agent.act(&obs, self.cfg.explore.std_start)
                }
                (None, RandomPolicy::Uniform) => (0..k * ad)
                    .map(|j| {
                        let (lo, hi) = (spec.action_low[j % ad], spec.action_high[j % ad]);
                        self.rng.random_range(lo..=hi)
                    })
                    .collect(),
            };
            let sb = self.env.step(&actions).map_err(LearnerError::Env)?;
            let mut active = 0u64;
            for i in 0..k {
                if ended[i] {
                    continue;
                }
                self.replay.push(
                    i as u64,
                    &actions[i * ad..(i + 1) * ad],
                    sb.reward[i],
                    &sb.obs[i * od..(i + 1) * od],
                    sb.terminated[i],
                    sb.truncated[i],
                )?;
                ended[i] = sb.done(i);
                active += 1;
            }
            transitions += active as usize;
            self.env_step += active * spec.action_repeat as u64;
            if ended.iter().all(|&e| e) {
                break;
            }
            obs = sb.obs;
        }
        self.episode += k as u64;
        Ok(transitions)
    }

    /// Runs the deterministic evaluation episodes in lockstep and logs one row.
    fn evaluate(&mut self) -> Result<()> {
        let agent = &self.agent;
        let returns =
            run_episodes(&mut self.eval_env, |obs| Ok(agent.act(obs, 0.0)), |_, _| Ok(()))
                .map_err(LearnerError::Env)?;
        let (mean, std) = mean_std(&returns);
        let n = diagnostic_batch(&self.agent);
        let diagnostics = diagnose(&self.agent, &self.replay, n, &mut self.rng)?;
        let row = EvalRow {
            env_step: self.env_step,
            episode: self.episode,
            return_mean: mean,
            return_std: std,
            diagnostics,
        };
        let mut cols: Vec<(String, f64)> = vec![("episode".into(), row.episode as f64)];
        let return_cols = iqrl_common::env::return_columns(&returns);
        cols.extend(return_cols.map(|(k, v)| (k.to_string(), v)));
        cols.push(("updates".into(), self.agent.updates() as f64));
        let diag = row.diagnostics.clone().unwrap_or_else(LatentDiagnostics::empty);
        cols.extend(diag.columns());
        cols.extend(self.last_stats_values());
        let refs: Vec<(&str, f64)> = cols.iter().map(|(n, v)| (n.as_str(), *v)).collect();
        self.logger.eval(self.env_step, &refs)?;
        self.progress.set_eval_return(mean);
        tracing::info!(
            env_step = row.env_step,
            episode = row.episode,
            return_mean = mean,
            return_std = std,
            rank_pct_1e_3 = row.diagnostics.as_ref().map(|d| d.rank_pct(2)),
            updates = self.agent.updates(),
            wall_s = self.started.elapsed().as_secs_f64(),
            "eval"
        );
        self.evals.push(row);
        Ok(())
    }

    fn log_train(&self, stats: &UpdateStats) -> Result<()> {
        let mut cols: Vec<(&str, f64)> = vec![("update", stats.updates as f64)];
        cols.extend(stats.values());
        cols.push(("explore_std", self.explore_std().unwrap_or(1.0)));
        cols.push(("replay_size", self.replay.len() as f64));
        cols.push(("wall_s", self.started.elapsed().as_secs_f64()));
        self.logger.train(self.env_step, &cols)
    }

    /// The last update's statistics as `(name, value)`; NaN before any update.
    fn last_stats_values(&self) -> Vec<(String, f64)> {
        match (&self.last_stats, &self.restored_stats) {
            (Some(s), _) => s.values().into_iter().map(|(n, v)| (n.to_string(), v)).collect(),
            (None, Some(v)) => v.clone(),
            (None, None) => {
                UpdateStats::nan_values().into_iter().map(|(n, v)| (n.to_string(), v)).collect()
            }
        }
    }

    /// Everything a resumed run needs (the trainer's counters and generators, the
    /// environments' generators, agent and replay), written atomically.
    fn checkpoint(&mut self) -> Result<()> {
        let extra = self.resume_state()?;
        let path = crate::checkpoint::save(
            &self.run.checkpoints_dir(),
            &mut self.agent,
            &extra,
            Some(&self.replay),
            self.cfg.train.keep_checkpoints as usize,
        )?;
        self.cadence.mark(self.episode);
        tracing::debug!(path = %path.display(), "checkpoint");
        Ok(())
    }
}
