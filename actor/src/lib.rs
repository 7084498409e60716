//! iQRL actors: dm_control environments through embedded CPython, batched rollouts,
//! and the client that streams transitions to the learner.
//!
//! - [`env`]: dm_control tasks through pyo3 (specs, stepping, seeding, rendering), and
//!   the batch of K environments one actor steps together.
//! - [`client`]: the gRPC client of the learner service (register, stream, weights).
//! - [`worker`]: the actor process loop (train and eval roles).
//! - [`error`][]: [`ActorError`].

pub mod client;
pub mod env;
pub mod error;
pub mod worker;

pub use error::{ActorError, Result};
