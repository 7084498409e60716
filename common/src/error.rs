//! Errors of the shared crate.

/// What can go wrong in `iqrl-common`.
#[derive(Debug, thiserror::Error)]
pub enum CommonError {
    /// A configuration key, type or value is wrong; the message names the key.
    #[error("config: {0}")]
    Config(String),
    /// A task name that dm_control does not have.
    #[error("unknown task `{name}`; closest: {close} (run `iqrl tasks` for the full list)")]
    UnknownTask {
        /// What was asked for.
        name: String,
        /// The closest known names, comma separated.
        close: String,
    },
    /// A tensor operation failed inside libtorch.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// Weights could not be encoded or decoded.
    #[error("weights: {0}")]
    Weights(String),
    /// A run directory is missing, incomplete or already used; the message says which.
    #[error("run directory: {0}")]
    RunDir(String),
    /// The metrics endpoint could not start.
    #[error("metrics: {0}")]
    Metrics(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Result with [`CommonError`].
pub type Result<T, E = CommonError> = std::result::Result<T, E>;
