//! The iQRL learner: losses, optimisers, replay, the update step, the synchronous
//! trainer and the learner service. It depends on `iqrl-common` only: environments come
//! from the caller through [`iqrl_common::env::BatchEnv`], so the learner builds and
//! serves without Python.
//!
//! - [`agent`]: the iQRL agent (encoder, dynamics, TD3) and its update step, Eq. (5)-(7).
//! - [`replay`]: the replay buffer (each observation stored once, window sampling) and
//!   its device copy that samples batches with tensor ops (inside CUDA graphs).
//! - [`diagnostics`]: rank of the latent, active codebook, Q statistics.
//! - [`schedule`]: the exploration noise schedule.
//! - [`checkpoint`]: atomic checkpoints of everything a run needs to resume.
//! - [`sync_trainer`]: the synchronous trainer (paper Algorithm 1 in one process).
//! - [`seed_batch`]: several seeds' agents trained by one update batched over a leading
//!   seed dimension.
//! - [`metrics`]: CSV and TensorBoard writers of a run directory.
//! - [`service`]: the gRPC learner service (ingest, weights, evaluation reports) and the
//!   learner loop behind it, started by [`service::run`].
//! - [`rate_limit`]: keeps updates per inserted agent step at the configured UTD.
//! - [`device`]: the libtorch device `system.device` names.
//! - [`torch_ext`]: libtorch operations tch does not wrap (fused Adam, multi-tensor ops,
//!   CUDA graphs), compiled from `csrc/torch_ext.cpp`.
//! - [`host_memory`]: glibc malloc settings that keep libtorch's freed CPU memory.
//! - [`error`]: the crate's error type, [`LearnerError`].

pub mod agent;
pub mod checkpoint;
pub mod device;
pub mod diagnostics;
pub mod error;
pub mod host_memory;
pub mod metrics;
pub mod rate_limit;
pub mod replay;
pub mod schedule;
pub mod seed_batch;
pub mod service;
pub mod sync_trainer;
pub mod torch_ext;

pub use error::{LearnerError, Result};
