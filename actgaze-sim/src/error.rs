//! The error type of `actgaze-sim`.

use std::path::PathBuf;

/// Everything that can go wrong in the simulator, its datasets and its renders.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// An error of the core crate (config validation, image shapes, JSON, file I/O there).
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
    /// Reading, writing or listing a file failed (the operation and the file are named).
    #[error(transparent)]
    Io(#[from] actgaze_core::io::IoError),
    /// A dataset file whose content disagrees with its manifest or is not what was written:
    /// a wrong checksum, size, tensor shape or dtype, a missing tensor, an invalid value.
    #[error("corrupt dataset file {path}, field `{field}`: {reason}")]
    Corrupt {
        /// The file (manifest or shard).
        path: PathBuf,
        /// The manifest field or tensor name that disagrees.
        field: String,
        /// What is wrong, with the expected and the found value where there are both.
        reason: String,
    },
    /// A manifest of another format version than the one this crate writes and reads; an older
    /// one (a dataset written by an older version of actgaze) must be regenerated.
    #[error(
        "dataset manifest {path}, field `format_version`: {found}, this version of actgaze reads \
         only format {expected}; {}",
        format_version_advice(path, *found, *expected)
    )]
    FormatVersion {
        /// The manifest.
        path: PathBuf,
        /// The version in the file.
        found: u32,
        /// The version this crate writes, the only one it reads.
        expected: u32,
    },
    /// A call whose arguments cannot be served (wrong number of actions, no seeds, a seed in the
    /// wrong range, a non-finite action).
    #[error("invalid argument `{what}`: {reason}")]
    InvalidArgument {
        /// The argument.
        what: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// Too many scripted-expert episodes failed while generating demonstrations.
    #[error("the scripted expert failed {failed} of {tried} {task} episodes (seed {seed})")]
    ExpertFailed {
        /// The task.
        task: actgaze_core::TaskName,
        /// Failed episodes.
        failed: usize,
        /// Episodes tried.
        tried: usize,
        /// The dataset seed.
        seed: u64,
    },
}

impl SimError {
    /// A [`SimError::Corrupt`] for `field` of `path`.
    pub fn corrupt(
        path: &std::path::Path,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        SimError::Corrupt {
            path: path.to_path_buf(),
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// A [`SimError::InvalidArgument`].
    pub fn invalid(what: &'static str, reason: impl Into<String>) -> Self {
        SimError::InvalidArgument {
            what,
            reason: reason.into(),
        }
    }
}

/// What a [`SimError::FormatVersion`] tells the user to do: regenerate a dataset of an older
/// version (deleting its directory), or read one of a newer version with a newer actgaze.
fn format_version_advice(manifest: &std::path::Path, found: u32, expected: u32) -> String {
    if found < expected {
        let dir = manifest
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        format!(
            "the dataset was written by an older version of actgaze and must be regenerated: \
             delete the directory {} (`cargo xtask train` regenerates its cache)",
            dir.display()
        )
    } else {
        "the dataset was written by a newer version of actgaze; read it with that version".into()
    }
}

/// Result alias of this crate.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
