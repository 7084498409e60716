//! Several seeds in one learner service: each seed has its own learner loop (its own
//! port, replay, counters, run directory, checkpoints, actors), and their updates run
//! as one [`SeedBatch`] update through a shared [`SeedEngine`].
//!
//! The seeds' loops meet at the engine: a loop that owes an update samples its batch
//! from its own replay and hands it in; once every seed still training has handed one
//! in, the last to arrive runs the batched update for all and each loop takes its own
//! statistics. So the seeds advance in lockstep, one update each per round: a seed
//! whose actors are slower holds the others back (their actors are then held back by
//! their rate limiters), and a seed without actors pauses the group's updates until it
//! has some again. A loop waits for its round at most [`ROUND_WAIT`], then takes its
//! batch back and serves a turn (its actors' chunks and registrations, its status,
//! metrics and checkpoints) before it hands a batch in again, so a waiting seed keeps
//! serving. A seed leaves the batch when its budget is spent or its loop ends (its slot
//! is then still computed, on another seed's batch, and never read again), so the
//! others go on at their own pace.
//!
//! The batch holds the seeds' current state; a seed's [`Agent`] takes it
//! ([`SeedBatch::write_back`]) only when something reads the agent: publishing
//! weights, an evaluation row's diagnostics, a checkpoint. A seed whose losses are no
//! longer finite leaves the batch and its loop stops with an error (its latest
//! checkpoint is its last finite state); the others go on.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use crate::agent::{Agent, UpdateStats};
use crate::error::{LearnerError, Result};
use crate::replay::{Batch, ReplayBuffer};
use crate::seed_batch::SeedBatch;
use crate::service::health::Heartbeat;
use crate::service::learner_loop::Backend;

use super::AgentBackend;

/// Check the losses for NaN/inf every this many updates (reading them waits for the
/// device).
const FINITE_CHECK_EVERY: u64 = 50;

/// How long a seed's loop waits for the other seeds' batches before it serves a turn
/// (its commands, status, checkpoints) and hands a batch in again.
const ROUND_WAIT: Duration = Duration::from_millis(500);

/// The batched update the seeds' loops share; see the module docs.
pub struct SeedEngine {
    inner: Mutex<Round>,
    turned: Condvar,
}

/// What the engine's lock guards.
struct Round {
    batch: SeedBatch,
    /// Seed `k`'s batch for the next round, once its loop has handed it in.
    pending: Vec<Option<Batch>>,
    /// Seed `k`'s statistics of the round it took part in, until its loop takes them.
    results: Vec<Option<UpdateStats>>,
    /// Seeds out of the batch (budget spent, loop ended, diverged).
    left: Vec<bool>,
}

impl SeedEngine {
    /// The engine of `agents` (seed `k` is `agents[k]`, each built for its own seed).
    /// Resumed agents may have been checkpointed a few updates apart (each seed's loop
    /// checkpoints on its own cadence): they are aligned to the largest update count
    /// first, which shifts a seed's actor-step parity and Adam bias correction by those
    /// few updates at most.
    pub fn new(agents: &mut [&mut Agent]) -> Result<Arc<Self>> {
        align_update_counts(agents)?;
        let batch = SeedBatch::from_agents(agents)?;
        let s = batch.seeds();
        Ok(Arc::new(Self {
            inner: Mutex::new(Round {
                batch,
                pending: (0..s).map(|_| None).collect(),
                results: (0..s).map(|_| None).collect(),
                left: vec![false; s],
            }),
            turned: Condvar::new(),
        }))
    }

    fn lock(&self) -> MutexGuard<'_, Round> {
        // A panic inside a round poisons the lock; the state is the batch's, still whole.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Seed `k`'s next update on `batch`, batched with the other seeds' (waits until
    /// every seed still in the batch has handed in its own); beats `beat` while waiting.
    /// With `within`, gives up after that long if the round has not formed: the batch
    /// is taken back and `None` returned (the seed's loop serves a turn, then asks again).
    fn update(
        &self,
        k: usize,
        batch: Batch,
        beat: &Heartbeat,
        within: Option<Duration>,
    ) -> Result<Option<UpdateStats>> {
        let give_up = within.map(|d| std::time::Instant::now() + d);
        let mut g = self.lock();
        if g.left[k] {
            return Err(LearnerError::SeedBatch(format!("seed {k} has left the batch")));
        }
        g.pending[k] = Some(batch);
        loop {
            if let Some(st) = g.results[k].take() {
                return Ok(Some(st));
            }
            if g.pending[k].is_none() {
                // A round took this seed's batch and gave nothing back: it panicked.
                return Err(LearnerError::SeedBatch(
                    "the batched update of the seeds failed (see the log of the seed that ran it)"
                        .into(),
                ));
            }
            let all_in = (0..g.left.len()).all(|j| g.left[j] || g.pending[j].is_some());
            if all_in {
                g.run_round();
                self.turned.notify_all();
                continue;
            }
            if give_up.is_some_and(|t| std::time::Instant::now() >= t) {
                // No round has taken it (rounds run under this lock): take it back.
                g.pending[k] = None;
                return Ok(None);
            }
            beat.beat();
            g = self
                .turned
                .wait_timeout(g, Duration::from_millis(200))
                .map(|r| r.0)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Copies seed `k`'s state from the batch into its agent.
    fn write_back(&self, k: usize, agent: &mut Agent) -> Result<()> {
        self.lock().batch.write_back(k, agent)
    }

    /// Seed `k` leaves the batch; the others no longer wait for it.
    fn leave(&self, k: usize) {
        let mut g = self.lock();
        g.left[k] = true;
        g.pending[k] = None;
        drop(g);
        self.turned.notify_all();
    }
}

impl Round {
    /// One batched update of every seed that handed in a batch; the slots of seeds that
    /// left are computed on another seed's batch and never read.
    fn run_round(&mut self) {
        let any = self
            .pending
            .iter()
            .flatten()
            .next()
            .map(Batch::shallow_clone)
            .expect("a seed handed in");
        let batches: Vec<Batch> = self
            .pending
            .iter_mut()
            .map(|p| p.take().unwrap_or_else(|| any.shallow_clone()))
            .collect();
        let stats = self.batch.update_on(&batches);
        for (k, st) in stats.into_iter().enumerate() {
            if !self.left[k] {
                self.results[k] = Some(st);
            }
        }
    }
}

/// Sets every agent's update count and optimiser step counts to the largest among them.
fn align_update_counts(agents: &mut [&mut Agent]) -> Result<()> {
    let most = agents.iter().map(|a| a.updates()).max().unwrap_or(0);
    let mut steps = std::collections::HashMap::new();
    for a in agents.iter_mut() {
        for (role, opt) in a.optimisers_mut() {
            let e = steps.entry(role).or_insert(0u64);
            *e = (*e).max(opt.state().1);
        }
    }
    for a in agents.iter_mut() {
        a.set_updates(most);
        for (role, opt) in a.optimisers_mut() {
            let (state, n) = opt.state();
            if n != steps[role] {
                let state: std::collections::HashMap<String, tch::Tensor> =
                    state.into_iter().collect();
                opt.load_state(&state, steps[role]).map_err(LearnerError::SeedBatch)?;
            }
        }
    }
    Ok(())
}

/// One seed of a batched group: an [`AgentBackend`] whose updates go through the
/// group's [`SeedEngine`].
pub struct SeedBackend {
    inner: AgentBackend,
    /// This seed's index in the engine.
    k: usize,
    engine: Arc<SeedEngine>,
    /// The batch holds updates the agent has not taken yet.
    stale_agent: bool,
    /// Out of the batch: the agent holds this seed's final state, the batch's slot is
    /// no longer this seed's.
    left: bool,
    /// This seed's loop heartbeat, beaten while waiting for the other seeds.
    beat: Arc<Heartbeat>,
    since_check: u64,
}

impl SeedBackend {
    /// Seed `k` of `engine` (built from the agents of `backends`, in order), beating
    /// `beat` (its loop's heartbeat) while it waits for the other seeds.
    pub fn new(
        inner: AgentBackend,
        k: usize,
        engine: Arc<SeedEngine>,
        beat: Arc<Heartbeat>,
    ) -> Self {
        Self { inner, k, engine, stale_agent: false, left: false, beat, since_check: 0 }
    }

    /// The agents of `backends`, for [`SeedEngine::new`].
    pub fn agents(backends: &mut [AgentBackend]) -> Vec<&mut Agent> {
        backends.iter_mut().map(|b| &mut b.agent).collect()
    }

    /// Brings the agent up to the batch's state.
    fn sync_agent(&mut self) -> Result<()> {
        if self.stale_agent && !self.left {
            self.engine.write_back(self.k, &mut self.inner.agent)?;
            self.stale_agent = false;
        }
        Ok(())
    }

    /// Leaves the batch, keeping the agent as it is.
    fn leave(&mut self) {
        self.left = true;
        self.engine.leave(self.k);
    }

    /// One batched update, waiting at most `within` for the round (`None`: not done).
    #[allow(clippy::type_complexity)]
    fn update_within(
        &mut self,
        want_stats: bool,
        within: Option<Duration>,
    ) -> Result<Option<Option<Vec<(String, f64)>>>> {
        let batch = self.inner.agent.sample(&self.inner.replay)?;
        let Some(stats) = self.engine.update(self.k, batch, &self.beat, within)? else {
            return Ok(None);
        };
        self.stale_agent = true;
        self.since_check += 1;
        if want_stats || self.since_check >= FINITE_CHECK_EVERY {
            self.since_check = 0;
            if !stats.losses_finite() {
                self.leave();
                return Err(LearnerError::SeedBatch(format!(
                    "seed {}: the losses are no longer finite after {} updates; this seed \
                     stops (its latest checkpoint is its last finite state), the others go on",
                    self.inner.agent.config().train.seed,
                    stats.updates
                )));
            }
        }
        let stats = stats.carrying_actor_loss(self.inner.last_stats.as_ref());
        let values = want_stats
            .then(|| stats.values().into_iter().map(|(k, v)| (k.to_string(), v)).collect());
        self.inner.last_stats = Some(stats);
        Ok(Some(values))
    }
}

impl Backend for SeedBackend {
    fn replay(&mut self) -> &mut ReplayBuffer {
        &mut self.inner.replay
    }

    fn can_update(&self) -> bool {
        self.inner.can_update()
    }

    fn update(&mut self, want_stats: bool) -> Result<Option<Vec<(String, f64)>>> {
        Ok(self.update_within(want_stats, None)?.expect("waits for its round"))
    }

    fn try_update(&mut self, want_stats: bool) -> Result<Option<Option<Vec<(String, f64)>>>> {
        self.update_within(want_stats, Some(ROUND_WAIT))
    }

    fn acting_weights(&mut self) -> Result<Vec<u8>> {
        self.sync_agent()?;
        self.inner.acting_weights()
    }

    fn noise_std(&self, episodes: u64) -> f64 {
        self.inner.noise_std(episodes)
    }

    fn checkpoint(&mut self, service: &str) -> Result<()> {
        self.sync_agent()?;
        self.inner.checkpoint(service)
    }

    fn eval_columns(&mut self) -> Result<Vec<(String, f64)>> {
        self.sync_agent()?;
        self.inner.eval_columns()
    }

    fn finished(&mut self) -> Result<()> {
        self.sync_agent()?;
        self.leave();
        Ok(())
    }
}

impl Drop for SeedBackend {
    fn drop(&mut self) {
        self.engine.leave(self.k);
    }
}
