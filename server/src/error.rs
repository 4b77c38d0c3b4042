//! One error type for the engine. Each kind maps onto one gRPC status code in the service
//! layer (`service::status_of`), so the engine never sees proto types.

use thiserror::Error;

/// Errors raised by the engine.
#[derive(Debug, Error)]
pub enum DiceError {
    /// The caller sent something malformed: names the field, what was expected and what came.
    #[error("invalid argument `{field}`: expected {expected}, got {actual}")]
    InvalidArgument {
        /// The offending field, e.g. `obs` or `learner.batch_size`.
        field: String,
        /// What a valid value looks like.
        expected: String,
        /// What arrived.
        actual: String,
    },
    /// The request is well-formed but the engine is not in a state to serve it.
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// Something that should exist does not (an agent, a checkpoint).
    #[error("not found: {0}")]
    NotFound(String),
    /// What a create would make exists already (an agent id in use).
    #[error("already exists: {0}")]
    AlreadyExists(String),
    /// A limit was hit (queue full, too many agents, message too large).
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// What the request needs is going away (an agent deleted while the request waited).
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The request's deadline passed before it was served.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// A file could not be read or written.
    #[error("io error on {path}: {source}")]
    Io {
        /// The file concerned.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A checkpoint or data file is damaged or from an incompatible version.
    #[error("corrupt file {path}: {reason}")]
    Corrupt {
        /// The file concerned.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
    /// An error from libtorch.
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    /// A replay-buffer error.
    #[error(transparent)]
    Replay(#[from] crate::replay::ReplayError),
    /// An environment error.
    #[error(transparent)]
    Env(#[from] crate::envs::EnvError),
}

impl DiceError {
    /// Shorthand for [`DiceError::InvalidArgument`].
    pub fn invalid(
        field: impl Into<String>,
        expected: impl std::fmt::Display,
        actual: impl std::fmt::Display,
    ) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            expected: expected.to_string(),
            actual: actual.to_string(),
        }
    }

    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}

/// Result alias for the engine.
pub type Result<T, E = DiceError> = std::result::Result<T, E>;
