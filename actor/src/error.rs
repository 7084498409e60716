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
    /// The embedded Python, dm_control or a helper cannot be started; the message names
    /// the fix.
    #[error("python environment: {0}")]
    PythonSetup(String),
    /// A Python exception while working on a task (message and traceback tail).
    #[error("task `{task}`: {message}")]
    Python {
        /// The task being loaded, stepped or rendered.
        task: String,
        /// The Python exception.
        message: String,
    },
    /// An action batch of the wrong length, out of the spec bounds, or NaN.
    #[error("invalid action: {0}")]
    InvalidAction(String),
    /// The environment API was used wrongly (step before reset, bad size, ...).
    #[error("environment: {0}")]
    EnvUsage(String),
    /// An environment was asked for in a build without the `python` feature.
    #[error(
        "this binary was built without the `python` feature, so it has no dm_control, \
         Gymnasium or custom environments"
    )]
    NoPython,
    /// An environment or policy error met in the shared evaluation loop.
    #[error(transparent)]
    Env(iqrl_common::env::EnvError),
    /// The learner cannot be reached or refused this actor; the message says which.
    #[error("learner link: {0}")]
    Net(String),
}

/// Result with [`ActorError`].
pub type Result<T, E = ActorError> = std::result::Result<T, E>;
