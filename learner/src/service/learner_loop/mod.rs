//! The learner loop: the thread that alone owns the replay buffer and the agent. The
//! gRPC handlers send it [`Command`]s over a channel and await the reply; it stores
//! chunks (dropping resends by sequence number), runs updates as the [`RateLimiter`]
//! allows, publishes weights and counters on a `watch` channel, and checkpoints.
//!
//! tch work blocks, so this runs on its own OS thread, never on a tokio worker.
//!
//! Partial episodes: the steps of an episode are stored as they arrive. When an actor
//! dies mid-episode the steps stored so far stay in the replay buffer as ordinary
//! transitions (the stream just has no end; windows never reach past its last step) and
//! the episode is not counted as completed. Which episodes are open is saved in every
//! checkpoint, so a resumed learner continues them. When a stream's continuity is lost
//! (an actor acknowledged chunks that this learner does not hold: a resume without the
//! journal) the stream is closed: its further steps are dropped, and counted as
//! `dropped_transitions`, until that env starts a new episode.
//!
//! Durable acknowledgements: with a journal ([`LoopSettings::journal_dir`]) every
//! registration and stored chunk is journalled and fsynced before its answer is sent,
//! and a resumed loop replays the journal on top of the checkpoint
//! ([`super::journal`]); so an acknowledged chunk is never lost. Without one, acks mean
//! "received", and what came after the last checkpoint is lost in a crash.
//!
//! The rate limiter holds chunks back only while the learner can pay off updates: when
//! the replay cannot yet serve a batch, chunks are stored whatever is owed (otherwise
//! both sides would wait on each other for ever).

mod store;

use std::collections::{HashMap, VecDeque};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iqrl_common::proto::{Counters, RegisterReply, TransitionChunk};
use tokio::sync::watch;
use tonic::Status;

use self::store::Stored;
use super::journal::{Entry, Journal};
pub use super::state::{ActorRecord, Command, InsertReply, Published, ServiceState};
use crate::rate_limit::{Counts, RateLimiter};

/// The learning side the loop drives: replay buffer plus agent for real runs, a
/// replay buffer alone for `iqrl bench ingest` (see [`super::backend`]).
pub trait Backend: Send + 'static {
    /// The replay buffer that ingested transitions go to.
    fn replay(&mut self) -> &mut crate::replay::ReplayBuffer;
    /// Whether the replay holds enough to sample an update from.
    fn can_update(&self) -> bool;
    /// One update of the agent; with `want_stats`, its statistics to log as `(name,
    /// value)` (reading them waits for the device, so it is asked only when logging).
    fn update(&mut self, want_stats: bool) -> crate::Result<Option<Vec<(String, f64)>>>;
    /// [`Self::update`], or `None` when it cannot be done now (a seed of a batched group
    /// waiting for the others): the loop then serves a turn and asks again.
    #[allow(clippy::type_complexity)]
    fn try_update(
        &mut self,
        want_stats: bool,
    ) -> crate::Result<Option<Option<Vec<(String, f64)>>>> {
        self.update(want_stats).map(Some)
    }
    /// Encoder and actor as safetensors.
    fn acting_weights(&mut self) -> crate::Result<Vec<u8>>;
    /// Exploration noise std for a given number of completed training episodes.
    fn noise_std(&self, episodes: u64) -> f64;
    /// Writes a checkpoint holding the backend's state and `service` (the service's
    /// counters, as JSON), atomically.
    fn checkpoint(&mut self, service: &str) -> crate::Result<()>;
    /// Columns of an evaluation row after the returns and `updates`: the latent
    /// diagnostics and the last update's statistics (none without an agent).
    fn eval_columns(&mut self) -> crate::Result<Vec<(String, f64)>> {
        Ok(Vec::new())
    }
    /// Called once when the budget is spent and every owed update is done: no update
    /// follows (a seed of a batched group leaves the batch here).
    fn finished(&mut self) -> crate::Result<()> {
        Ok(())
    }
}

/// Fixed settings of the loop.
#[derive(Debug, Clone)]
pub struct LoopSettings {
    /// Rate limiter.
    pub limiter: RateLimiter,
    /// Env steps per agent step.
    pub action_repeat: u32,
    /// Stop storing once this many env steps are stored.
    pub env_step_budget: u64,
    /// Publish new weights every this many updates.
    pub publish_every_updates: u64,
    /// Checkpoint every this many training episodes (0: only at the end).
    pub checkpoint_every_episodes: u64,
    /// And once this many minutes have passed since the last checkpoint (0: off).
    pub checkpoint_every_minutes: f64,
    /// Log training statistics every this many updates.
    pub log_every_updates: u64,
    /// Filled into registration replies.
    pub register_template: RegisterReply,
    /// Most actors the run registers (`distributed.max_actors`).
    pub max_actors: u64,
    /// Where `status.json` goes (updated every second or so), if anywhere.
    pub status_path: Option<std::path::PathBuf>,
    /// Where the ingest journal goes (the checkpoint directory): acks are sent once what
    /// they acknowledge is on disk. `None`: acks at receipt, no journal.
    pub journal_dir: Option<std::path::PathBuf>,
    /// Beaten at every turn of the loop (health reads it).
    pub heartbeat: std::sync::Arc<super::health::Heartbeat>,
    /// Where the loop's counters go for the metrics endpoint, with checkpoint times.
    pub observed: std::sync::Arc<super::prometheus::Observed>,
}

/// Called with `(env_step, stats)` every `log_every_updates` updates.
pub type TrainLog = Box<dyn FnMut(u64, &[(String, f64)]) + Send>;

/// The learner loop's state.
pub struct LearnerLoop<B: Backend> {
    backend: B,
    s: LoopSettings,
    st: ServiceState,
    /// Streams (actor id, env index) whose episode is open.
    open: HashMap<(u64, u32), bool>,
    held: VecDeque<(TransitionChunk, InsertReply)>,
    publish: watch::Sender<Published>,
    train_log: Option<TrainLog>,
    last_status: Instant,
    /// When the next checkpoint is due.
    cadence: crate::checkpoint::Cadence,
    /// When this process's loop started (`wall_s` of train.csv).
    started: Instant,
    /// A new run (not resumed): it checkpoints before serving, so that a crash at any
    /// moment leaves something to resume from (with the actor key).
    fresh: bool,
    journal: Option<Journal>,
    /// Answers to send once the journal is committed.
    unsent: Vec<Answer>,
}

/// An answer that waits for the journal's commit.
enum Answer {
    Insert(InsertReply, Result<Option<(u64, Counters)>, Status>),
    Register(
        tokio::sync::oneshot::Sender<Result<RegisterReply, Status>>,
        Result<RegisterReply, Status>,
    ),
}

impl<B: Backend> LearnerLoop<B> {
    /// A loop from a backend and, when resuming, the saved service state.
    pub fn new(
        backend: B,
        s: LoopSettings,
        resumed: Option<ServiceState>,
        publish: watch::Sender<Published>,
        train_log: Option<TrainLog>,
    ) -> Self {
        let fresh = resumed.is_none();
        let mut st = resumed.unwrap_or_else(ServiceState::new_run);
        if st.actor_key.is_empty() {
            // A state saved before actors had secrets.
            st.actor_key = super::identity::ActorKeys::generate_hex();
        }
        let cadence = crate::checkpoint::Cadence::new(
            s.checkpoint_every_episodes,
            s.checkpoint_every_minutes,
            st.episodes,
        );
        let open = st.open_streams.iter().map(|&k| (k, true)).collect();
        Self {
            backend,
            s,
            st,
            open,
            held: VecDeque::new(),
            publish,
            train_log,
            last_status: Instant::now() - Duration::from_secs(10),
            cadence,
            started: Instant::now(),
            fresh,
            journal: None,
            unsent: Vec::new(),
        }
    }

    /// The service state (for tests and the final status).
    pub fn state(&self) -> &ServiceState {
        &self.st
    }

    fn counts(&self) -> Counts {
        Counts {
            agent_steps: self.st.agent_steps,
            episodes: self.st.episodes,
            updates: self.st.updates,
            start_steps: self.st.learning_start_steps,
        }
    }

    fn done(&self) -> bool {
        self.st.env_steps >= self.s.env_step_budget
    }

    /// The counters as sent to actors.
    pub fn counters(&self) -> Counters {
        let c = self.counts();
        Counters {
            env_steps: self.st.env_steps,
            agent_steps: self.st.agent_steps,
            episodes: self.st.episodes,
            updates: self.st.updates,
            learning_started: self.s.limiter.learning_started(&c),
            done: self.done(),
            noise_std: self.backend.noise_std(self.st.episodes),
        }
    }

    /// Runs until [`Command::Shutdown`] or until every sender is gone; writes a final
    /// checkpoint either way.
    pub fn run(mut self, rx: mpsc::Receiver<Command>) -> crate::Result<ServiceState> {
        let mut was_done = false;
        self.open_journal()?;
        // The initial (or, resumed, the restored) networks, under a new version.
        self.publish_weights()?;
        loop {
            self.s.heartbeat.beat();
            // 1. Take every waiting command; inserts queue behind the limiter. Wait for
            //    one when there is neither an update to do nor a chunk to store.
            let c = self.counts();
            let can_update = self.s.limiter.owed(&c) > 0 && self.backend.can_update();
            let can_store = !self.held.is_empty() && self.may_store();
            let first = if !can_update && !can_store {
                match rx.recv_timeout(Duration::from_millis(200)) {
                    Ok(c) => Some(c),
                    Err(mpsc::RecvTimeoutError::Timeout) => None,
                    Err(mpsc::RecvTimeoutError::Disconnected) => break,
                }
            } else {
                match rx.try_recv() {
                    Ok(c) => Some(c),
                    Err(mpsc::TryRecvError::Empty) => None,
                    Err(mpsc::TryRecvError::Disconnected) => break,
                }
            };
            let mut stop = false;
            let mut cmds: Vec<Command> = first.into_iter().collect();
            while let Ok(c) = rx.try_recv() {
                cmds.push(c);
            }
            for c in cmds {
                match c {
                    Command::Register { eval, num_envs, actor_id, next_seq, reply } => {
                        let r = self.register(eval, num_envs, actor_id, next_seq);
                        if let (Ok(r), Some(j)) = (&r, self.journal.as_mut()) {
                            let actor_id = r.actor_id;
                            j.append(&Entry::Register { eval, num_envs, actor_id, next_seq });
                        }
                        self.unsent.push(Answer::Register(reply, r));
                    }
                    Command::Insert { chunk, reply } => self.held.push_back((chunk, reply)),
                    Command::EvalColumns { reply } => {
                        let mut cols = vec![("updates".to_string(), self.st.updates as f64)];
                        let r = self.backend.eval_columns().map(|c| {
                            cols.extend(c);
                            cols
                        });
                        let _ = reply.send(r.map_err(|e| Status::internal(format!("{e:#}"))));
                    }
                    Command::Shutdown => stop = true,
                }
            }
            if stop {
                break;
            }
            // 2. Store what the limiter allows, then make it durable and answer.
            while !self.held.is_empty() && self.may_store() {
                let (chunk, reply) = self.held.pop_front().expect("not empty");
                let r = match self.insert(&chunk) {
                    Ok(Stored::New(seq)) => {
                        if let Some(j) = self.journal.as_mut() {
                            j.append(&Entry::Chunk(chunk));
                        }
                        Ok(Some((seq, self.counters())))
                    }
                    Ok(Stored::Resend(seq)) => Ok(Some((seq, self.counters()))),
                    Ok(Stored::BudgetSpent) => Ok(None),
                    Err(s) => Err(s),
                };
                self.unsent.push(Answer::Insert(reply, r));
            }
            if self.cadence.due(self.st.episodes, Instant::now()) {
                self.checkpoint()?;
            }
            self.answer()?;
            // 3. One owed update (once the replay can serve a batch).
            self.update_if_owed()?;
            let done = self.done() && self.s.limiter.owed(&self.counts()) == 0;
            if done && !was_done {
                was_done = true;
                tracing::info!(
                    env_steps = self.st.env_steps,
                    updates = self.st.updates,
                    "budget spent"
                );
                // The last update may have published the final weights already: one final
                // version only, so that its evaluation is the one the service waits for.
                if !self.publish.borrow().is_final {
                    self.publish_weights()?;
                }
                self.checkpoint()?;
                self.backend.finished()?;
            }
            self.maybe_status();
        }
        // Answer what is stored; refuse whatever still waits: never acknowledged.
        self.answer()?;
        for (_, reply) in self.held.drain(..) {
            let _ = reply.send(Err(Status::unavailable("the learner is shutting down")));
        }
        self.checkpoint()?;
        self.write_status();
        Ok(self.st)
    }

    /// One owed update, once the replay can serve a batch (and the backend can do it
    /// now): logged and published as the synchronous trainer would.
    fn update_if_owed(&mut self) -> crate::Result<()> {
        if self.s.limiter.owed(&self.counts()) == 0 || !self.backend.can_update() {
            return Ok(());
        }
        let log_due = self.s.log_every_updates > 0
            && (self.st.updates + 1).is_multiple_of(self.s.log_every_updates)
            && self.train_log.is_some();
        let Some(stats) = self.backend.try_update(log_due)? else { return Ok(()) };
        self.st.updates += 1;
        if let (Some(stats), Some(log)) = (stats, self.train_log.as_mut()) {
            // The synchronous trainer's train.csv columns, in its order.
            let mut cols = vec![("update".to_string(), self.st.updates as f64)];
            cols.extend(stats);
            let explore = self.backend.noise_std(self.st.episodes);
            cols.push(("explore_std".into(), explore));
            cols.push(("replay_size".into(), self.backend.replay().len() as f64));
            cols.push(("wall_s".into(), self.started.elapsed().as_secs_f64()));
            log(self.st.env_steps, &cols);
        }
        if self.st.updates.is_multiple_of(self.s.publish_every_updates.max(1)) {
            self.publish_weights()?;
        }
        Ok(())
    }

    fn publish_weights(&mut self) -> crate::Result<()> {
        let w = self.backend.acting_weights()?;
        self.st.weights_version += 1;
        self.st.version_env_step = self.st.env_steps;
        let p = Published {
            version: self.st.weights_version,
            weights: bytes::Bytes::from(w),
            version_env_step: self.st.env_steps,
            counters: self.counters(),
            is_final: self.done() && self.s.limiter.owed(&self.counts()) == 0,
        };
        self.publish.send_replace(p);
        Ok(())
    }

    /// Whether a held chunk may be stored now: the limiter allows it, or the budget is
    /// spent (the chunk is answered without storing), or the replay cannot serve a
    /// batch until more is stored (so no owed update can be paid off before).
    fn may_store(&mut self) -> bool {
        self.s.limiter.may_insert(&self.counts())
            || self.done()
            || self.backend.replay().sampleable() == 0
    }

    /// Opens the journal (when there is one): replays what it holds on top of the
    /// resumed state, or, for a new run, writes the first checkpoint.
    fn open_journal(&mut self) -> crate::Result<()> {
        let Some(dir) = self.s.journal_dir.clone() else { return Ok(()) };
        let (journal, entries) = Journal::open(&dir, self.st.journal_epoch)?;
        let fresh = std::mem::replace(&mut self.fresh, false);
        if fresh {
            self.journal = Some(journal);
            return self.checkpoint();
        }
        let (mut chunks, mut refused) = (0u64, 0u64);
        for e in &entries {
            let ok = match e {
                Entry::Register { eval, num_envs, actor_id, next_seq } => {
                    self.register(*eval, *num_envs, *actor_id, *next_seq).is_ok()
                }
                Entry::Chunk(c) => {
                    chunks += 1;
                    self.insert(c).is_ok()
                }
            };
            refused += u64::from(!ok);
        }
        if refused > 0 {
            tracing::error!(refused, "journal entries that no longer apply (a changed config?)");
        }
        tracing::info!(
            chunks,
            entries = entries.len(),
            agent_steps = self.st.agent_steps,
            "replayed the ingest journal"
        );
        self.journal = Some(journal);
        Ok(())
    }

    /// Commits the journal, then sends the answers that waited for it.
    fn answer(&mut self) -> crate::Result<()> {
        if self.unsent.is_empty() {
            return Ok(());
        }
        let committed = self.journal.as_mut().map_or(Ok(()), Journal::commit);
        let refusal = |e: &crate::LearnerError| {
            Status::unavailable(format!("the learner cannot write its journal: {e}"))
        };
        for a in self.unsent.drain(..) {
            // Unless the journal holds it, nothing is acknowledged.
            let failed = committed.as_ref().err().map(refusal);
            match a {
                Answer::Insert(tx, r) => drop(tx.send(failed.map_or(r, Err))),
                Answer::Register(tx, r) => drop(tx.send(failed.map_or(r, Err))),
            }
        }
        committed
    }

    fn checkpoint(&mut self) -> crate::Result<()> {
        let started = Instant::now();
        // Everything journalled so far is in this checkpoint: the next epoch starts.
        self.st.journal_epoch += 1;
        self.st.open_streams = self.open.iter().filter(|e| *e.1).map(|e| *e.0).collect();
        self.st.open_streams.sort_unstable();
        let json = serde_json::to_string(&self.st).expect("service state serialises");
        self.backend.checkpoint(&json)?;
        if let Some(j) = self.journal.as_mut() {
            j.rotate(self.st.journal_epoch)?;
        }
        self.cadence.mark(self.st.episodes);
        let took = started.elapsed();
        self.s.observed.checkpoint_took(took);
        tracing::info!(
            episodes = self.st.episodes,
            env_steps = self.st.env_steps,
            took_s = took.as_secs_f64(),
            "checkpoint written"
        );
        Ok(())
    }

    fn maybe_status(&mut self) {
        if self.last_status.elapsed() >= Duration::from_secs(1) {
            self.write_status();
        }
    }

    fn write_status(&mut self) {
        self.last_status = Instant::now();
        let c = self.counters();
        // The metrics endpoint reads the same counters as this file, taken together.
        let replay = self.backend.replay();
        let (replay_len, replay_capacity) = (replay.len() as u64, replay.capacity() as u64);
        self.s.observed.publish(super::prometheus::Snapshot {
            state: self.st.clone(),
            counters: c,
            replay_len,
            replay_capacity,
            env_step_budget: self.s.env_step_budget,
        });
        let Some(path) = &self.s.status_path else { return };
        let mut state = serde_json::to_value(&self.st).expect("service state serialises");
        // The key proves actor identities; status.json is for anyone who reads the run.
        state.as_object_mut().map(|o| o.remove("actor_key"));
        let (stalls, stalled, actors_gone) = self.s.heartbeat.report();
        let v = serde_json::json!({
            "state": state,
            "learning_started": c.learning_started,
            "done": c.done,
            "noise_std": c.noise_std,
            "stalls": stalls,
            "stalled": stalled,
            "actors_gone": actors_gone,
        });
        // Written whole then renamed, so readers never see half a file.
        let tmp = path.with_extension("json.tmp");
        if std::fs::write(&tmp, v.to_string()).and_then(|_| std::fs::rename(&tmp, path)).is_err() {
            tracing::warn!(path = %path.display(), "cannot write status file");
        }
    }
}
