//! The error type of `actgaze-policy`.

use std::path::PathBuf;

use actgaze_core::checkpoint::CheckpointFileError;

/// Everything the policy rejects at its public entry points.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The vision encoder rejected its configuration or input.
    #[error(transparent)]
    Vision(#[from] actgaze_vision::VisionError),
    /// A configuration value that cannot build a policy, naming the field.
    #[error("invalid policy config field `{field}`: {reason}")]
    Config {
        /// Dotted field path, e.g. `policy.expert_heads`.
        field: String,
        /// Why it is rejected.
        reason: String,
    },
    /// A tensor or buffer whose shape does not match the policy's configuration.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which input (e.g. `observation.state`).
        what: String,
        /// The expected shape.
        expected: String,
        /// The shape that arrived.
        got: String,
    },
    /// Reading or writing a checkpoint file failed at the operating-system level, naming the
    /// operation and the file.
    #[error(transparent)]
    Io(#[from] actgaze_core::IoError),
    /// A checkpoint file that exists but is truncated, corrupt, or does not match its metadata.
    #[error("invalid checkpoint {path}: {reason}")]
    Checkpoint {
        /// The offending file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An error of `actgaze-core` (atomic writes, normalizers).
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
}

impl From<CheckpointFileError> for PolicyError {
    fn from(e: CheckpointFileError) -> Self {
        match e {
            CheckpointFileError::Io(e) => PolicyError::Io(e),
            CheckpointFileError::Invalid { path, reason } => {
                PolicyError::Checkpoint { path, reason }
            }
        }
    }
}

impl PolicyError {
    /// A [`PolicyError::Shape`] error.
    pub fn shape(
        what: impl Into<String>,
        expected: impl ToString,
        got: impl std::fmt::Debug,
    ) -> Self {
        PolicyError::Shape {
            what: what.into(),
            expected: expected.to_string(),
            got: format!("{got:?}"),
        }
    }

    /// A [`PolicyError::Config`] error.
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        PolicyError::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
