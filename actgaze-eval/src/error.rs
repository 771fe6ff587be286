//! The error type of `actgaze-eval`.

use std::path::PathBuf;

/// Everything that can stop an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Core data or file error.
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
    /// Simulator error.
    #[error(transparent)]
    Sim(#[from] actgaze_sim::SimError),
    /// Policy or checkpoint error.
    #[error(transparent)]
    Policy(#[from] actgaze_policy::PolicyError),
    /// Gaze head or checkpoint error.
    #[error(transparent)]
    Gaze(#[from] actgaze_gaze::GazeError),
    /// An argument that cannot be evaluated.
    #[error("invalid evaluation request: {0}")]
    Invalid(String),
    /// A plot that plotters failed to draw.
    #[error("drawing {what}: {message}")]
    Plot {
        /// The plot.
        what: String,
        /// plotters' error.
        message: String,
    },
    /// A run directory that lacks what the evaluation needs.
    #[error("run directory {path}: {reason}")]
    Run {
        /// The directory.
        path: PathBuf,
        /// What is missing or wrong.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T, E = EvalError> = std::result::Result<T, E>;
