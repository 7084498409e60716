//! What the learner loop keeps and exchanges: its counters ([`ServiceState`], saved in
//! every checkpoint), what it publishes to the handlers ([`Published`]), and the
//! requests they send it ([`Command`]).

use std::collections::BTreeMap;

use iqrl_common::proto::{Counters, RegisterReply, TransitionChunk};
use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;
use tonic::Status;

/// Everything of the service that a checkpoint must hold to resume.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ServiceState {
    /// Env steps stored.
    pub env_steps: u64,
    /// Agent steps (transitions) stored.
    pub agent_steps: u64,
    /// Completed training episodes.
    pub episodes: u64,
    /// Updates done.
    pub updates: u64,
    /// Last published weights version.
    pub weights_version: u64,
    /// Env steps stored when that version was made.
    pub version_env_step: u64,
    /// Agent steps stored when learning started (the rate limiter counts from there).
    #[serde(default)]
    pub learning_start_steps: Option<u64>,
    /// Transitions dropped because their stream had lost continuity.
    pub dropped_transitions: u64,
    /// Chunks received again after a reconnect and dropped as already stored.
    pub duplicate_chunks: u64,
    /// The next actor id to hand out.
    pub next_actor_id: u64,
    /// Per actor: the next sequence number to store, transitions stored, the newest
    /// weights version its chunks were acted with.
    pub actors: BTreeMap<u64, ActorRecord>,
    /// The key actor secrets derive from (hex, [`super::identity`]); drawn when the run
    /// starts, never written to `status.json`.
    #[serde(default)]
    pub actor_key: String,
    /// The ingest journal's epoch that continues after this state
    /// ([`super::journal`]); every checkpoint starts the next.
    #[serde(default)]
    pub journal_epoch: u64,
    /// Streams (actor id, env index) with an open episode: a resumed learner continues
    /// them.
    #[serde(default)]
    pub open_streams: Vec<(u64, u32)>,
}

impl ServiceState {
    /// The state of a new run: no actor yet, ids from 1, a fresh actor key.
    pub fn new_run() -> Self {
        Self {
            next_actor_id: 1,
            actor_key: super::identity::ActorKeys::generate_hex(),
            ..Default::default()
        }
    }
}

/// What the learner remembers of one actor.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ActorRecord {
    /// Train or eval.
    pub eval: bool,
    /// Environments it steps.
    pub num_envs: u32,
    /// Next sequence number to store.
    pub next_seq: u64,
    /// Transitions stored from it.
    pub stored: u64,
    /// Newest weights version it acted with.
    pub acted_version: u64,
}

/// What the thread publishes: the newest weights and the counters.
#[derive(Debug, Clone, Default)]
pub struct Published {
    /// Weights version (1 = the initial networks).
    pub version: u64,
    /// Safetensors of encoder and actor.
    pub weights: bytes::Bytes,
    /// Env steps stored when `version` was made.
    pub version_env_step: u64,
    /// The counters now.
    pub counters: Counters,
    /// The budget is spent and every owed update done: these are the final weights.
    pub is_final: bool,
}

/// The answer to an insert: the acknowledged sequence number and counters, or `None`
/// when the budget is spent and the chunk was not stored.
pub type InsertReply = oneshot::Sender<Result<Option<(u64, Counters)>, Status>>;

/// A request to the thread.
#[derive(Debug)]
pub enum Command {
    /// Register a new actor or re-register a known one.
    Register {
        /// Train or eval role.
        eval: bool,
        /// Environments it steps.
        num_envs: u32,
        /// 0: new; otherwise the id it had.
        actor_id: u64,
        /// Its lowest unacknowledged sequence number.
        next_seq: u64,
        /// Answer.
        reply: oneshot::Sender<Result<RegisterReply, Status>>,
    },
    /// Store a validated chunk (or drop it as a resend) and acknowledge.
    Insert {
        /// The chunk.
        chunk: TransitionChunk,
        /// Answer.
        reply: InsertReply,
    },
    /// The columns an evaluation row adds after its returns: `updates`, the latent
    /// diagnostics on a replay batch and the last update's statistics, as the
    /// synchronous trainer writes them.
    EvalColumns {
        /// Answer.
        reply: oneshot::Sender<Result<Vec<(String, f64)>, Status>>,
    },
    /// Write a checkpoint now and stop.
    Shutdown,
}
