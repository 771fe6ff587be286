//! The error type of `actgaze-train`.

use std::path::PathBuf;

/// Everything that can stop a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Core data, config or file error.
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
    /// Simulator or dataset error.
    #[error(transparent)]
    Sim(#[from] actgaze_sim::SimError),
    /// A LeRobot dataset (`data.source`) that cannot be read, naming file and field.
    #[error(transparent)]
    LeRobot(#[from] actgaze_lerobot::LeRobotError),
    /// Policy network or checkpoint error.
    #[error(transparent)]
    Policy(#[from] actgaze_policy::PolicyError),
    /// Vision encoder error.
    #[error(transparent)]
    Vision(#[from] actgaze_vision::VisionError),
    /// Gaze head or gaze checkpoint error.
    #[error(transparent)]
    Gaze(#[from] actgaze_gaze::GazeError),
    /// A loss that is NaN or infinite: the run stops and names where.
    #[error(
        "non-finite {what} ({value}) in {stage} at step {step}; batch frames (episode seed, t): {frames}"
    )]
    NonFinite {
        /// Which quantity (`action loss`, `gaze loss`, ...).
        what: &'static str,
        /// The value.
        value: f32,
        /// The stage.
        stage: String,
        /// The optimization step.
        step: usize,
        /// The frames of the batch, as `(episode seed, t)` pairs.
        frames: String,
    },
    /// The run stopped on request after a checkpoint ([`crate::TrainContext::interrupt_after`]).
    #[error("interrupted after the checkpoint of step {step} of {stage}")]
    Interrupted {
        /// The stage.
        stage: String,
        /// The last checkpointed step.
        step: usize,
    },
    /// A run directory that cannot be used as asked.
    #[error("run directory {path}: {reason}")]
    RunDir {
        /// The directory.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A resume checkpoint that is missing, inconsistent or corrupt.
    #[error("cannot resume from {path}: {reason}")]
    Resume {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A file operation failed, naming the operation and the file.
    #[error(transparent)]
    Io(#[from] actgaze_core::IoError),
}

/// Result alias of this crate.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
