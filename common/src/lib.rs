//! Shared parts of iqrl: what the learner and the actors both need.
//!
//! - [`config`]: the one TOML run configuration, presets applied, `--set` overrides.
//! - [`tasks`]: task names, tiers and per-task presets.
//! - [`fsq`]: Finite Scalar Quantization (REFERENCE.md section 1).
//! - [`nets`]: the networks (MLP blocks, encoder, dynamics, actor, critics) with stable
//!   parameter names.
//! - [`weights`]: the safetensors codec that moves weights between processes by name.
//! - [`proto`]: the generated gRPC types of `proto/iqrl/v1/*.proto`.
//! - [`rundir`]: the layout of a run directory.
//! - [`error`]: the crate's error type, [`CommonError`].

pub mod config;
pub mod error;
pub mod fsq;
pub mod nets;
pub mod proto;
pub mod rundir;
pub mod tasks;
pub mod weights;

pub use config::Config;
pub use error::{CommonError, Result};
