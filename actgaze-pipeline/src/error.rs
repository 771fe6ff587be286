//! The error type of `actgaze-pipeline`.

use std::path::PathBuf;

/// Everything that can stop a job.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Config, data or file error.
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
    /// Simulator or dataset error.
    #[error(transparent)]
    Sim(#[from] actgaze_sim::SimError),
    /// LeRobot dataset error.
    #[error(transparent)]
    LeRobot(#[from] actgaze_lerobot::LeRobotError),
    /// Training error.
    #[error(transparent)]
    Train(#[from] actgaze_train::TrainError),
    /// Evaluation error.
    #[error(transparent)]
    Eval(#[from] actgaze_eval::EvalError),
    /// A file operation failed, naming the operation and the file.
    #[error(transparent)]
    Io(#[from] actgaze_core::IoError),
    /// A request that cannot be carried out (an unknown stage, a bad `--camera`, ...).
    #[error("{0}")]
    Invalid(String),
    /// A directory that cannot be used as asked.
    #[error("{path}: {reason}")]
    Dir {
        /// The directory.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;
