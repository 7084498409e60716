//! Several seeds in one process ([`SeedGroup`]): one [`SyncTrainer`] per seed (its own
//! environments, replay, generators, run directory, evaluations and checkpoints) whose
//! updates run as one [`SeedBatch`] update over all seeds.
//!
//! Per training episode, in the single-seed trainer's order: every seed collects its
//! episode (and evaluates when due); then the updates its transitions call for run
//! batched. dm_control episodes have a fixed length, so every seed calls for the same
//! number and each seed's schedule is exactly its single-seed schedule; where episodes
//! end early (Gymnasium), a seed whose episodes were longer keeps the updates it is
//! owed for the next round, so it lags its single-seed schedule by at most one episode.
//! After the updates each seed's state is written back into its agent, which acts,
//! evaluates and checkpoints as in a single-seed run, so each run directory is a
//! single-seed run directory (`iqrl train --resume` continues one seed alone, too).
//!
//! Each seed has its own libtorch generator ([`TorchRng`], swapped in around everything
//! the seed draws: its exploration noise, its share of the smoothing noise, its
//! checkpoint), so seed `k` draws exactly the random numbers it draws alone, and its
//! first updates equal a single-seed run's to float tolerance (the batched products add
//! in another order); `tests/train_seeds.rs` checks it.
//!
//! A seed whose losses become NaN or infinite is reported and stopped: it collects,
//! logs and checkpoints no more (its latest checkpoint is its last finite state) and
//! the other seeds go on. Checkpoints of all seeds are written together, so a group
//! resumes from one moment: [`SyncTrainer::resume`] of every seed, then
//! [`SeedGroup::new`]. A stop ([`SeedGroup::stop_on`]) ends the group at the next
//! episode end, after a checkpoint of every seed still training.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use tch::Device;

use iqrl_common::env::BatchEnv;

use super::{EvalRow, SyncTrainer};
use crate::agent::UpdateStats;
use crate::error::{LearnerError, Result};
use crate::seed_batch::{SeedBatch, SeedDraws};
use crate::torch_ext;

/// The state of libtorch's default generators that an agent draws from: the CPU one and,
/// for an agent on a GPU, that device's.
#[derive(Debug, Clone)]
pub(super) struct TorchRng {
    cpu: Vec<u8>,
    cuda: Option<(Device, Vec<u8>)>,
}

impl TorchRng {
    /// The generators' state now, for an agent on `device`.
    pub(super) fn capture(device: Device) -> Result<Self> {
        let cuda = match device {
            d @ Device::Cuda(_) => Some((d, torch_ext::rng_state(d)?)),
            _ => None,
        };
        Ok(Self { cpu: torch_ext::rng_state(Device::Cpu)?, cuda })
    }

    /// Puts this state into the generators.
    fn install(&self) -> Result<()> {
        torch_ext::set_rng_state(Device::Cpu, &self.cpu)?;
        if let Some((d, s)) = &self.cuda {
            torch_ext::set_rng_state(*d, s)?;
        }
        Ok(())
    }
}

/// `S` synchronous trainers whose updates run batched; see the module docs.
pub struct SeedGroup<E: BatchEnv> {
    trainers: Vec<SyncTrainer<E>>,
    batch: SeedBatch,
    /// Updates each seed is owed by its collected transitions and has not had yet.
    owed: Vec<u64>,
    /// Seeds stopped because their losses diverged.
    diverged: Vec<bool>,
    /// Each seed's own libtorch generators, between its uses.
    rngs: Vec<TorchRng>,
}

impl<E: BatchEnv> SeedGroup<E> {
    /// The group of `trainers` (fresh or resumed, one per seed, the same config but for
    /// the seed, all at the same update count).
    pub fn new(mut trainers: Vec<SyncTrainer<E>>) -> Result<Self> {
        if trainers.is_empty() {
            return Err(LearnerError::SeedBatch("no seeds to train".into()));
        }
        let (step, episode) = (trainers[0].env_step, trainers[0].episode);
        if let Some(t) = trainers.iter().find(|t| t.env_step != step || t.episode != episode) {
            return Err(LearnerError::SeedBatch(format!(
                "{} is at env_step {} (episode {}), {} at {step} (episode {episode}): a group \
                 resumes from checkpoints written together; resume the seeds one by one",
                t.run.root().display(),
                t.env_step,
                t.episode,
                trainers[0].run.root().display()
            )));
        }
        let mut agents: Vec<&mut crate::agent::Agent> =
            trainers.iter_mut().map(|t| &mut t.agent).collect();
        let batch = SeedBatch::from_agents(&mut agents)?;
        let s = trainers.len();
        let rngs = trainers.iter().map(|t| t.torch_rng.clone()).collect();
        Ok(Self { trainers, batch, owed: vec![0; s], diverged: vec![false; s], rngs })
    }

    /// The seeds' trainers, in the order given.
    pub fn trainers(&self) -> &[SyncTrainer<E>] {
        &self.trainers
    }

    /// Whether seed `k` (by position) was stopped because its losses diverged.
    pub fn diverged(&self, k: usize) -> bool {
        self.diverged[k]
    }

    /// Runs `f` on seed `k`'s trainer with seed `k`'s generators in libtorch.
    fn with_rng<T>(
        &mut self,
        k: usize,
        f: impl FnOnce(&mut SyncTrainer<E>) -> Result<T>,
    ) -> Result<T> {
        self.rngs[k].install()?;
        let out = f(&mut self.trainers[k]);
        self.rngs[k] = TorchRng::capture(self.batch.device())?;
        out
    }

    fn active(&self, k: usize) -> bool {
        let t = &self.trainers[k];
        !self.diverged[k] && t.env_step < t.cfg.train.env_steps
    }

    /// Ends [`SeedGroup::run`] at the first episode end after `stop` is set, with a
    /// checkpoint of every seed still training there.
    pub fn stop_on(&mut self, stop: Arc<AtomicBool>) {
        self.trainers[0].stop_on(stop);
    }

    /// Whether the last [`SeedGroup::run`] ended at a stop, before the budget.
    pub fn stopped(&self) -> bool {
        self.trainers.iter().any(|t| t.stopped)
    }

    /// Trains every seed until `train.env_steps`, or until a stop
    /// ([`SeedGroup::stop_on`]); returns each seed's evaluations.
    pub fn run(&mut self) -> Result<Vec<Vec<EvalRow>>> {
        let t = self.trainers[0].cfg.train.clone();
        let s = self.trainers.len();
        while (0..s).any(|k| self.active(k)) {
            let active: Vec<usize> = (0..s).filter(|&k| self.active(k)).collect();
            for &k in &active {
                let transitions = self.with_rng(k, |tr| {
                    let transitions = tr.collect_episode()?;
                    tr.evaluated_last = false;
                    if tr.episode.is_multiple_of(t.eval_every_episodes as u64) {
                        tr.evaluate()?;
                        tr.evaluated_last = true;
                    }
                    Ok(transitions)
                })?;
                if self.trainers[k].episode >= t.random_episodes as u64 {
                    self.owed[k] += (transitions as f64 * t.utd).round() as u64;
                }
            }
            let n = active.iter().map(|&k| self.owed[k]).min().unwrap_or(0);
            self.update(&active, n)?;
            let first = &self.trainers[active[0]];
            first.progress.update(first.env_step, first.agent.updates());
            let due = first.cadence.due(first.episode, Instant::now());
            let stop = first.stop_asked() && (0..s).any(|k| self.active(k));
            if due || stop {
                for &k in &active {
                    if !self.diverged[k] {
                        self.with_rng(k, |tr| tr.checkpoint())?;
                    }
                }
            }
            if stop {
                for &k in &active {
                    self.trainers[k].stopped = true;
                }
                self.trainers[0].progress.finish();
                tracing::info!(
                    env_step = self.trainers[active[0]].env_step,
                    "stopped at an episode end, after a checkpoint of every seed"
                );
                return Ok(self.trainers.iter().map(|t| t.evals.clone()).collect());
            }
        }
        let mut all = Vec::with_capacity(s);
        for k in 0..s {
            if !self.diverged[k] {
                self.with_rng(k, |tr| {
                    if !tr.evaluated_last {
                        tr.evaluate()?;
                    }
                    tr.checkpoint()
                })?;
            }
            all.push(self.trainers[k].evals.clone());
        }
        self.trainers[0].progress.finish();
        Ok(all)
    }

    /// `n` batched updates; the `active` seeds' agents take their results (statistics
    /// logged as a single-seed run logs them), the others' are not written back.
    fn update(&mut self, active: &[usize], n: u64) -> Result<()> {
        if n == 0 {
            return Ok(());
        }
        let log_every = self.trainers[0].cfg.system.log_every_updates.max(1);
        for _ in 0..n {
            let mut batches = Vec::with_capacity(self.trainers.len());
            let mut draws = Vec::with_capacity(self.trainers.len());
            for k in 0..self.trainers.len() {
                let b = {
                    let tr = &mut self.trainers[k];
                    tr.agent.sample(&tr.replay)?
                };
                // What the single-seed update draws, in its order, from the seed's own
                // generator: the smoothing noise, then any critic subsets.
                self.rngs[k].install()?;
                draws.push(self.batch.draw(&b));
                self.rngs[k] = TorchRng::capture(self.batch.device())?;
                batches.push(b);
            }
            let stats = self.batch.update_with_draws(&batches, &SeedDraws::stack(&draws));
            let mut stats: Vec<Option<UpdateStats>> = stats.into_iter().map(Some).collect();
            for &k in active {
                let tr = &mut self.trainers[k];
                let st = stats[k].take().expect("one statistics per seed");
                let st = st.carrying_actor_loss(tr.last_stats.as_ref());
                if st.updates.is_multiple_of(log_every) {
                    tr.log_train(&st)?;
                }
                tr.last_stats = Some(st);
                tr.restored_stats = None;
            }
        }
        for &k in active {
            self.owed[k] -= n;
            let tr = &mut self.trainers[k];
            self.batch.write_back(k, &mut tr.agent)?;
            tr.evaluated_last = false;
            let finite = tr.last_stats.as_ref().is_some_and(UpdateStats::losses_finite);
            if !finite {
                self.diverged[k] = true;
                tracing::error!(
                    seed = tr.cfg.train.seed,
                    env_step = tr.env_step,
                    updates = tr.agent.updates(),
                    run_dir = %tr.run.root().display(),
                    "this seed's losses are no longer finite: it is stopped (its latest \
                     checkpoint is its last finite state); the other seeds go on"
                );
            }
        }
        Ok(())
    }
}
