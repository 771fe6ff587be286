//! The error type of `actgaze-lerobot`: every variant names the file, and where there is one
//! the field (an `info.json` key, a parquet column, a camera key).

use std::path::PathBuf;

/// Everything that can go wrong reading or writing a LeRobot dataset.
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    /// Reading, writing, renaming or listing a file or directory failed (the operation and the
    /// file are named).
    #[error(transparent)]
    Io(#[from] actgaze_core::io::IoError),
    /// A JSON file that does not parse.
    #[error("{path}: not valid JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A required key is missing from a metadata file (`info.json`, a feature entry).
    #[error("{path}: missing key `{key}`")]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The dotted key, e.g. `features.observation.state.shape`.
        key: String,
    },
    /// A dataset of another LeRobot format version than the one this crate reads.
    #[error(
        "{path}: `codebase_version` is {found}; this reader reads LeRobot format {expected} \
         only (convert the dataset with LeRobot's converter)"
    )]
    Version {
        /// `info.json`.
        path: PathBuf,
        /// The version in the file.
        found: String,
        /// [`crate::CODEBASE_VERSION`].
        expected: &'static str,
    },
    /// A camera key of the config that is not a camera feature (video or image) of the
    /// dataset.
    #[error(
        "{path}: camera key `{key}` (for view {view}) is not a camera feature (dtype video or \
         image); the dataset's camera features are {}",
        camera_list(.available)
    )]
    Camera {
        /// `info.json`.
        path: PathBuf,
        /// The key asked for.
        key: String,
        /// The model view it was mapped to.
        view: String,
        /// The camera features the dataset has, each with its kind, e.g.
        /// `observation.images.front (image)`.
        available: Vec<String>,
    },
    /// A value of the wrong type, shape or length: a parquet column, a feature entry, a
    /// metadata value.
    #[error("{path}, field `{field}`: {reason}")]
    Field {
        /// The file.
        path: PathBuf,
        /// The column or key.
        field: String,
        /// What is wrong, with the expected and the found value where there are both.
        reason: String,
    },
    /// A parquet file that cannot be opened, read or written.
    #[error("{path}: parquet: {message}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The library's message.
        message: String,
    },
    /// A video file that cannot be opened, decoded or encoded.
    #[error("{path}: video: {message}")]
    Video {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A frame whose `from_timestamp + timestamp` has no frame in its video file.
    #[error(
        "{path}: episode {episode} frame {frame}: timestamp {timestamp:.4} s (from_timestamp + \
         timestamp) is outside the video, which holds frames from {first:.4} s to {last:.4} s"
    )]
    Timestamp {
        /// The video file.
        path: PathBuf,
        /// The episode index.
        episode: i64,
        /// The frame index within the episode.
        frame: usize,
        /// The time looked up, in seconds.
        timestamp: f64,
        /// The first decoded frame's time (or 0 for an empty video).
        first: f64,
        /// The last decoded frame's time (or 0 for an empty video).
        last: f64,
    },
    /// A call whose arguments cannot be served (an empty dataset, a dimension this version of
    /// actgaze cannot train on, an output directory that exists).
    #[error("invalid argument `{what}`: {reason}")]
    InvalidArgument {
        /// The argument.
        what: String,
        /// Why it is rejected.
        reason: String,
    },
    /// An error of the simulator crate (statistics, images).
    #[error(transparent)]
    Sim(#[from] actgaze_sim::SimError),
    /// An error of the core crate (normalizer fitting, config).
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
}

fn camera_list(available: &[String]) -> String {
    if available.is_empty() {
        "none".into()
    } else {
        available.join(", ")
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, LeRobotError>;

impl LeRobotError {
    /// A [`LeRobotError::Field`] error.
    pub fn field(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        LeRobotError::Field {
            path: path.into(),
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// A [`LeRobotError::Io`] error.
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LeRobotError::Io(actgaze_core::io::IoError::new(op, path, source))
    }

    /// A [`LeRobotError::Video`] error.
    pub fn video(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        LeRobotError::Video {
            path: path.into(),
            message: message.to_string(),
        }
    }

    /// A [`LeRobotError::Parquet`] error.
    pub fn parquet(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        LeRobotError::Parquet {
            path: path.into(),
            message: message.to_string(),
        }
    }

    /// A [`LeRobotError::InvalidArgument`] error.
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        LeRobotError::InvalidArgument {
            what: what.into(),
            reason: reason.into(),
        }
    }
}
