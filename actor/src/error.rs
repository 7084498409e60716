//! Errors of the actor crate.

/// What can go wrong in `iqrl-actor`.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// Shared-crate errors (config, weights, tasks).
    #[error(transparent)]
    Common(#[from] iqrl_common::CommonError),
    /// A tensor operation failed inside libtorch.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Result with [`ActorError`].
pub type Result<T, E = ActorError> = std::result::Result<T, E>;
