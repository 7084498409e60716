//! Shared parts of iqrl: what the learner and the actors both need.
//!
//! - [`config`]: the one TOML run configuration, presets applied, `--set` overrides.
//! - [`tasks`]: task names (dm_control, `gym:`, `py:`), tiers and per-task presets.
//! - [`task_spec`]: [`TaskSpec`], a task's sizes, bounds, episode length, action repeat
//!   and observation keys; [`task_table`]: dm_control's specs of every task;
//!   [`gym_table`]: Gymnasium's MuJoCo tasks with their specs and our presets.
//! - [`env`]: the [`env::BatchEnv`] trait (K environments in lockstep), the run's
//!   environment seeds and the evaluation routine everyone shares.
//! - [`fsq`]: Finite Scalar Quantization (Mentzer et al. 2023), one CPU kernel in float32
//!   (`csrc/fsq.cpp`).
//! - [`fused`]: LayerNorm -> affine -> Mish as one CPU kernel (`csrc/norm_mish.cpp`).
//! - [`nets`]: the networks (MLP blocks, encoder, dynamics, actor, critics) with stable
//!   parameter names.
//! - [`precision`]: `system.precision`, the linear layers in bf16 inside a scope.
//! - [`weights`]: the safetensors codec that moves weights between processes by name.
//! - [`prom`]: Prometheus metrics: the text format and the bounded `/metrics` endpoint.
//! - [`proto`]: the generated gRPC types of `proto/iqrl/v1/*.proto`.
//! - [`rundir`]: the layout of a run directory.
//! - [`error`]: the crate's error type, [`CommonError`].

pub mod config;
pub mod env;
pub mod error;
pub mod fsq;
pub mod fused;
pub mod gym_table;
pub mod nets;
pub mod precision;
pub mod prom;
pub mod proto;
pub mod rundir;
pub mod task_spec;
pub mod task_table;
pub mod tasks;
pub mod weights;

pub use config::Config;
pub use error::{CommonError, Result};
pub use task_spec::TaskSpec;
