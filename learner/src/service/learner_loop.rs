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
//! the episode is not counted as completed. When a stream's continuity is lost (the
//! learner resumed from a checkpoint older than what an actor had acknowledged, or the
//! learner restarted) the stream is closed: its further steps are dropped, and counted
//! as `dropped_transitions`, until that env starts a new episode.

use std::collections::{HashMap, VecDeque};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iqrl_common::proto::{Counters, RegisterReply, TransitionChunk};
use tokio::sync::watch;
use tonic::Status;

use super::identity::stream_key;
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
    /// Log training statistics every this many updates.
    pub log_every_updates: u64,
    /// Filled into registration replies.
    pub register_template: RegisterReply,
    /// Where `status.json` goes (updated every second or so), if anywhere.
    pub status_path: Option<std::path::PathBuf>,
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
    last_ckpt_episodes: u64,
    /// When this process's loop started (`wall_s` of train.csv).
    started: Instant,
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
        let mut st = resumed.unwrap_or_else(ServiceState::new_run);
        if st.actor_key.is_empty() {
            // A state saved before actors had secrets.
            st.actor_key = super::identity::ActorKeys::generate_hex();
        }
        let last_ckpt_episodes = st.episodes;
        Self {
            backend,
            s,
            st,
            open: HashMap::new(),
            held: VecDeque::new(),
            publish,
            train_log,
            last_status: Instant::now() - Duration::from_secs(10),
            last_ckpt_episodes,
            started: Instant::now(),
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
        // The initial (or, resumed, the restored) networks, under a new version.
        self.publish_weights()?;
        loop {
            // 1. Take every waiting command; inserts queue behind the limiter. Wait for
            //    one when there is neither an update to do nor a chunk to store.
            let c = self.counts();
            let can_update = self.s.limiter.owed(&c) > 0 && self.backend.can_update();
            let can_store = !self.held.is_empty() && (self.s.limiter.may_insert(&c) || self.done());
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
                        let _ = reply.send(r);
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
            // 2. Store what the limiter allows.
            while !self.held.is_empty()
                && (self.s.limiter.may_insert(&self.counts()) || self.done())
            {
                let (chunk, reply) = self.held.pop_front().expect("not empty");
                let r = self.insert(chunk);
                let _ = reply.send(r);
            }
            // 3. One owed update (once the replay can serve a batch).
            if self.s.limiter.owed(&self.counts()) > 0 && self.backend.can_update() {
                let log_due = self.s.log_every_updates > 0
                    && (self.st.updates + 1).is_multiple_of(self.s.log_every_updates)
                    && self.train_log.is_some();
                let stats = self.backend.update(log_due)?;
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
            }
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
            }
            self.maybe_status();
        }
        // Refuse whatever still waits: those chunks were never acknowledged.
        for (_, reply) in self.held.drain(..) {
            let _ = reply.send(Err(Status::unavailable("the learner is shutting down")));
        }
        self.checkpoint()?;
        self.write_status();
        Ok(self.st)
    }

    fn register(
        &mut self,
        eval: bool,
        num_envs: u32,
        actor_id: u64,
        next_seq: u64,
    ) -> Result<RegisterReply, Status> {
        // The handler has checked a known id's secret: it was handed out by this run.
        let id = if actor_id == 0 { self.st.next_actor_id } else { actor_id };
        if id >= super::identity::MAX_ACTOR_ID {
            return Err(Status::resource_exhausted(
                "actor_id: this run has no id left to hand out",
            ));
        }
        // A reconnect may come to a learner resumed from a checkpoint that never saw
        // this id: ids up to it are reserved so they are not handed out again.
        self.st.next_actor_id = self.st.next_actor_id.max(id + 1);
        let fresh = !self.st.actors.contains_key(&id);
        let rec = self.st.actors.entry(id).or_default();
        if !fresh && rec.eval != eval {
            return Err(Status::permission_denied(format!(
                "role: actor {id} registered in the {} role and keeps it",
                if rec.eval { "eval" } else { "train" }
            )));
        }
        if rec.num_envs != 0 && rec.num_envs != num_envs {
            return Err(Status::invalid_argument(format!(
                "num_envs: actor {id} registered {} envs before, now {num_envs}",
                rec.num_envs
            )));
        }
        rec.eval = eval;
        rec.num_envs = num_envs;
        if next_seq > rec.next_seq {
            // The actor holds nothing below `next_seq` any more, but this learner never
            // stored those chunks (it resumed from an older checkpoint): they are lost.
            tracing::warn!(
                actor = id,
                lost_chunks = next_seq - rec.next_seq,
                "chunks acknowledged before the learner restarted were not in its checkpoint"
            );
            rec.next_seq = next_seq;
            for e in 0..num_envs {
                self.open.insert((id, e), false);
            }
        }
        let mut reply = self.s.register_template.clone();
        reply.actor_id = id;
        reply.next_seq = rec.next_seq;
        reply.env_seeds = iqrl_common::env::env_seeds(reply.run_seed, id, num_envs as usize);
        tracing::info!(actor = id, eval, num_envs, next_seq = reply.next_seq, "actor registered");
        Ok(reply)
    }

    fn insert(&mut self, chunk: TransitionChunk) -> Result<Option<(u64, Counters)>, Status> {
        let id = chunk.actor_id;
        let Some(rec) = self.st.actors.get(&id) else {
            return Err(Status::failed_precondition(format!(
                "actor_id: {id} is not registered with this learner; call Register first"
            )));
        };
        if rec.eval {
            return Err(Status::failed_precondition(format!(
                "actor_id: {id} registered in the eval role, which sends no transitions"
            )));
        }
        if let Some(s) = chunk.segments.iter().find(|s| s.env_index >= rec.num_envs) {
            return Err(Status::invalid_argument(format!(
                "env_index: {} but actor {id} registered {} envs",
                s.env_index, rec.num_envs
            )));
        }
        if chunk.seq < rec.next_seq {
            self.st.duplicate_chunks += 1;
            return Ok(Some((rec.next_seq - 1, self.counters())));
        }
        if chunk.seq > rec.next_seq {
            return Err(Status::failed_precondition(format!(
                "seq: expected {} from actor {id}, got {}; chunks must be sent in order",
                rec.next_seq, chunk.seq
            )));
        }
        if self.done() {
            return Ok(None);
        }
        self.plan_whole(&chunk)?;
        let mut stored = 0u64;
        let mut episodes = 0u64;
        for s in &chunk.segments {
            let key = (id, s.env_index);
            let stream = stream_key(id, s.env_index);
            if !s.reset_obs.is_empty() {
                self.backend.replay().begin_episode(stream, &s.reset_obs).map_err(internal)?;
                self.open.insert(key, true);
            }
            let (od, ad) = (
                s.next_obs.len() / s.rewards.len().max(1),
                s.actions.len() / s.rewards.len().max(1),
            );
            for j in 0..s.rewards.len() {
                if !self.open.get(&key).copied().unwrap_or(false) {
                    self.st.dropped_transitions += 1;
                    continue;
                }
                let (t, u) = (s.terminated[j], s.truncated[j]);
                self.backend
                    .replay()
                    .push(
                        stream,
                        &s.actions[j * ad..(j + 1) * ad],
                        s.rewards[j],
                        &s.next_obs[j * od..(j + 1) * od],
                        t,
                        u,
                    )
                    .map_err(internal)?;
                stored += 1;
                if t || u {
                    self.open.insert(key, false);
                    episodes += 1;
                }
            }
        }
        let rec = self.st.actors.get_mut(&id).expect("checked above");
        rec.next_seq += 1;
        rec.stored += stored;
        rec.acted_version = rec.acted_version.max(chunk.weights_version);
        self.st.agent_steps += stored;
        self.st.env_steps += stored * self.s.action_repeat as u64;
        self.st.episodes += episodes;
        if self.st.learning_start_steps.is_none() && self.s.limiter.learning_started(&self.counts())
        {
            self.st.learning_start_steps = Some(self.st.agent_steps);
            tracing::info!(
                episodes = self.st.episodes,
                agent_steps = self.st.agent_steps,
                "learning starts"
            );
        }
        let acked = chunk.seq;
        if episodes > 0 {
            let c = self.counters();
            self.publish.send_modify(|p| p.counters = c);
            let every = self.s.checkpoint_every_episodes;
            if every > 0 && self.st.episodes >= self.last_ckpt_episodes + every {
                self.checkpoint().map_err(|e| Status::internal(format!("checkpoint: {e}")))?;
            }
        }
        Ok(Some((acked, self.counters())))
    }

    /// Makes sure that storing `chunk` cannot fail half-way: its slots fit the replay,
    /// and a stream it continues still holds its latest observation after the chunk's
    /// writes (otherwise that stream has lost continuity, as after a restart, and its
    /// steps are dropped until its next reset). Refuses before anything is stored.
    fn plan_whole(&mut self, chunk: &TransitionChunk) -> Result<(), Status> {
        let allocs: u64 = chunk
            .segments
            .iter()
            .map(|s| s.rewards.len() as u64 + u64::from(!s.reset_obs.is_empty()))
            .sum();
        let capacity = self.backend.replay().capacity() as u64;
        if allocs >= capacity {
            return Err(Status::resource_exhausted(format!(
                "segments: {allocs} steps and resets are more than the replay holds \
                 ({capacity}, td3.buffer_size)"
            )));
        }
        let mut seen = std::collections::HashSet::new();
        for s in &chunk.segments {
            let key = (chunk.actor_id, s.env_index);
            let first = seen.insert(key);
            if first
                && s.reset_obs.is_empty()
                && self.open.get(&key).copied().unwrap_or(false)
                && !self.backend.replay().can_continue(stream_key(key.0, key.1), allocs)
            {
                tracing::warn!(
                    actor = key.0,
                    env = key.1,
                    "an open episode's last observation left the replay: dropping its steps \
                     until the next reset"
                );
                self.open.insert(key, false);
            }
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

    fn checkpoint(&mut self) -> crate::Result<()> {
        let json = serde_json::to_string(&self.st).expect("service state serialises");
        self.backend.checkpoint(&json)?;
        self.last_ckpt_episodes = self.st.episodes;
        tracing::info!(
            episodes = self.st.episodes,
            env_steps = self.st.env_steps,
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
        let Some(path) = &self.s.status_path else { return };
        let c = self.counters();
        let mut state = serde_json::to_value(&self.st).expect("service state serialises");
        // The key proves actor identities; status.json is for anyone who reads the run.
        state.as_object_mut().map(|o| o.remove("actor_key"));
        let v = serde_json::json!({
            "state": state,
            "learning_started": c.learning_started,
            "done": c.done,
            "noise_std": c.noise_std,
        });
        // Written whole then renamed, so readers never see half a file.
        let tmp = path.with_extension("json.tmp");
        if std::fs::write(&tmp, v.to_string()).and_then(|_| std::fs::rename(&tmp, path)).is_err() {
            tracing::warn!(path = %path.display(), "cannot write status file");
        }
    }
}

fn internal(e: crate::LearnerError) -> Status {
    Status::internal(format!("storing the chunk: {e}"))
}
