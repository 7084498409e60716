//! Storing what actors send: registrations and chunks, each applied whole or refused
//! before anything changes. The loop calls these for live requests and, on resume, for
//! the entries of the journal ([`super::super::journal`]), which must give the same
//! state: they read only the loop's state and the request.

use iqrl_common::proto::{RegisterReply, TransitionChunk};
use tonic::Status;

use super::{Backend, LearnerLoop};
use crate::service::identity::stream_key;

/// What [`LearnerLoop::insert`] did with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Stored {
    /// Stored now; acknowledge this sequence number.
    New(u64),
    /// Stored before (a resend after a reconnect); acknowledge this sequence number.
    Resend(u64),
    /// The budget is spent: not stored, not acknowledged.
    BudgetSpent,
}

impl<B: Backend> LearnerLoop<B> {
    /// Registers a new actor (`actor_id` 0) or a known one again.
    pub(super) fn register(
        &mut self,
        eval: bool,
        num_envs: u32,
        actor_id: u64,
        next_seq: u64,
    ) -> Result<RegisterReply, Status> {
        // The handler has checked a known id's secret: it was handed out by this run.
        let id = if actor_id == 0 { self.st.next_actor_id } else { actor_id };
        if id >= crate::service::identity::MAX_ACTOR_ID {
            return Err(Status::resource_exhausted(
                "actor_id: this run has no id left to hand out",
            ));
        }
        let fresh = !self.st.actors.contains_key(&id);
        let most = self.s.max_actors;
        if fresh && self.st.actors.len() as u64 >= most {
            return Err(crate::service::validate::over(
                "actor_id",
                format!("a new actor beyond the {} registered", self.st.actors.len()),
                most,
                "max_actors",
            ));
        }
        // A reconnect may come to a learner resumed from a checkpoint that never saw
        // this id: ids up to it are reserved so they are not handed out again.
        self.st.next_actor_id = self.st.next_actor_id.max(id + 1);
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

    /// Stores `chunk` whole (or refuses it before storing anything), or recognises it as
    /// a resend of a stored one.
    pub(super) fn insert(&mut self, chunk: &TransitionChunk) -> Result<Stored, Status> {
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
            return Ok(Stored::Resend(rec.next_seq - 1));
        }
        if chunk.seq > rec.next_seq {
            return Err(Status::failed_precondition(format!(
                "seq: expected {} from actor {id}, got {}; chunks must be sent in order",
                rec.next_seq, chunk.seq
            )));
        }
        if self.done() {
            return Ok(Stored::BudgetSpent);
        }
        self.plan_whole(chunk)?;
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
        if episodes > 0 {
            let c = self.counters();
            self.publish.send_modify(|p| p.counters = c);
        }
        Ok(Stored::New(chunk.seq))
    }

    /// Makes sure that storing `chunk` cannot fail half-way: its slots fit the replay,
    /// and a stream it continues still holds its latest observation after the chunk's
    /// writes (otherwise that stream has lost continuity, as after a restart, and its
    /// steps are dropped until its next reset). Refuses before anything is stored.
    pub(super) fn plan_whole(&mut self, chunk: &TransitionChunk) -> Result<(), Status> {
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
}

fn internal(e: crate::LearnerError) -> Status {
    Status::internal(format!("storing the chunk: {e}"))
}
