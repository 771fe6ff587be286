//! The error type of `actgaze-gaze`.

use std::path::PathBuf;

use actgaze_core::CoreError;
use actgaze_core::checkpoint::CheckpointFileError;

/// Everything the gaze head, its losses and its checkpoints reject.
#[derive(Debug, thiserror::Error)]
pub enum GazeError {
    /// A configuration value that cannot build a gaze head or loss.
    #[error("invalid gaze config field `{field}`: {reason}")]
    Config {
        /// The field, e.g. `hidden_layers`.
        field: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// A tensor or host buffer whose shape does not match the others or the head.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// The expected shape.
        expected: String,
        /// The shape that arrived.
        got: String,
    },
    /// Host-side targets or candidate indices that are not what the loss needs (a `q` or `w`
    /// that is not a distribution, a candidate id outside the set, a repeated candidate).
    #[error("invalid {what}: {reason}")]
    Targets {
        /// Which input (`q`, `w`, `sampled candidates`).
        what: &'static str,
        /// What is wrong, with the offending position.
        reason: String,
    },
    /// An error from `actgaze-core` (candidate sets, atomic writes), passed through.
    #[error(transparent)]
    Core(#[from] CoreError),
    /// Reading a checkpoint file failed, naming the operation and the file.
    #[error(transparent)]
    Io(#[from] actgaze_core::IoError),
    /// A checkpoint file that exists but cannot be used: truncated or corrupt weights, JSON that
    /// does not parse, another schema, weights that do not fit the recorded configuration.
    #[error("gaze checkpoint {path}: {reason}")]
    Checkpoint {
        /// The offending file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

impl From<CheckpointFileError> for GazeError {
    fn from(e: CheckpointFileError) -> Self {
        match e {
            CheckpointFileError::Io(e) => GazeError::Io(e),
            CheckpointFileError::Invalid { path, reason } => GazeError::Checkpoint { path, reason },
        }
    }
}

impl GazeError {
    pub(crate) fn shape(
        what: &'static str,
        expected: impl ToString,
        got: impl std::fmt::Debug,
    ) -> Self {
        GazeError::Shape {
            what,
            expected: expected.to_string(),
            got: format!("{got:?}"),
        }
    }

    pub(crate) fn config(field: &'static str, reason: impl Into<String>) -> Self {
        GazeError::Config {
            field,
            reason: reason.into(),
        }
    }

    pub(crate) fn targets(what: &'static str, reason: impl Into<String>) -> Self {
        GazeError::Targets {
            what,
            reason: reason.into(),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = GazeError> = std::result::Result<T, E>;
