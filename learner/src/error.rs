//! Errors of the learner crate.

/// What can go wrong in `iqrl-learner`.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// Shared-crate errors (config, weights, tasks).
    #[error(transparent)]
    Common(#[from] iqrl_common::CommonError),
    /// The environments the synchronous trainer steps (or the policy acting in them).
    #[error(transparent)]
    Env(iqrl_common::env::EnvError),
    /// A tensor operation failed inside libtorch.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// The configured device is unknown or not visible; the message says what to use.
    #[error("device: {0}")]
    Device(String),
    /// A metrics log (CSV, TensorBoard) was used wrongly; the message names the file.
    #[error("metrics: {0}")]
    Metrics(String),
    /// The replay buffer was fed or asked something it cannot do; the message says what.
    #[error("replay: {0}")]
    Replay(String),
    /// A checkpoint is missing, incomplete or does not match this run's config.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// The learner service could not start or stopped; the message says why.
    #[error("service: {0}")]
    Service(String),
    /// Several seeds cannot be trained as one batch; the message says which setting.
    #[error("seed batch: {0}")]
    SeedBatch(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Result with [`LearnerError`].
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;
