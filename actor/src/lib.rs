//! iQRL actors: dm_control environments through embedded CPython, batched rollouts,
//! and the client that streams transitions to the learner.
//!
//! - [`env`]: dm_control tasks through pyo3 (live specs, stepping, seeding, rendering),
//!   and [`env::VecEnv`], the batch of K environments one actor steps together (the
//!   [`iqrl_common::env::BatchEnv`] the synchronous trainer is given too).
//! - [`client`]: the gRPC client of the learner service (register, stream, weights) and
//!   its one retry loop.
//! - [`rollout`]: the actor process loop (train and eval roles).
//! - [`metrics`]: what the actor's Prometheus endpoint reports.
//! - [`error`][]: [`ActorError`].

pub mod client;
pub mod env;
pub mod error;
pub mod metrics;
pub mod rollout;

pub use error::{ActorError, Result};
