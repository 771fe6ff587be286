//! The error type of `actgaze-core`.

use std::path::PathBuf;

/// Everything that can go wrong in the pure data and math of ActGaze.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    /// An image side that the 16x16 patch grid cannot tile.
    #[error("image side {side} is not a positive multiple of 16 (the patch grid is always 16x16)")]
    ImageSide {
        /// The rejected side length in pixels.
        side: usize,
    },
    /// More candidates asked for than the candidate set holds.
    #[error("K = {k} candidates asked for, but the candidate set holds only {available}")]
    TooManyCandidates {
        /// The requested number of candidates per view.
        k: usize,
        /// The size of the candidate set.
        available: usize,
    },
    /// A tensor-like buffer whose length or dimensions do not match what was declared.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which buffer or argument.
        what: String,
        /// The expected shape or length.
        expected: String,
        /// The shape or length that arrived.
        got: String,
    },
    /// An index outside its range (view, patch, candidate, dimension).
    #[error("{what} index {index} is out of range (0..{len})")]
    Index {
        /// Which index.
        what: &'static str,
        /// The offending index.
        index: usize,
        /// The exclusive upper bound.
        len: usize,
    },
    /// A value that is not finite where a finite value is required.
    #[error("non-finite value in {what} at position {index}")]
    NonFinite {
        /// Which buffer.
        what: String,
        /// The position of the first non-finite value.
        index: usize,
    },
    /// A configuration field with an impossible value.
    #[error("invalid config field `{field}`{}: {reason}", source_suffix(.source_path))]
    Config {
        /// Dotted path of the field, e.g. `sim.image_side`.
        field: String,
        /// Why the value is rejected.
        reason: String,
        /// The config file, when the config came from one.
        source_path: Option<PathBuf>,
    },
    /// A configuration file that is not valid TOML for [`crate::config::ExperimentConfig`]
    /// (syntax error, unknown key, wrong type).
    #[error("cannot parse config {path}: {message}")]
    ConfigParse {
        /// The file.
        path: PathBuf,
        /// The parser's message, which names the key and line.
        message: String,
    },
    /// An image could not be encoded as PNG.
    #[error("cannot encode PNG {path}: {message}")]
    Png {
        /// The file that was being written.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// Reading or writing a file failed, naming the operation and the file.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    /// An output directory that another process holds ([`crate::lock::DirLock`]).
    #[error("{}", locked_message(.dir, .file, *.owner))]
    Locked {
        /// The directory.
        dir: PathBuf,
        /// Its lock file.
        file: PathBuf,
        /// The process id the lock file records, when it records one.
        owner: Option<u32>,
    },
    /// A JSON document (metadata, manifest, statistics) that cannot be parsed.
    #[error("cannot parse JSON {path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
}

fn source_suffix(path: &Option<PathBuf>) -> String {
    match path {
        Some(p) => format!(" in {}", p.display()),
        None => String::new(),
    }
}

fn locked_message(dir: &std::path::Path, file: &std::path::Path, owner: Option<u32>) -> String {
    match owner {
        Some(pid) => format!(
            "{} is in use by process {pid} (lock file {}); wait for that job to finish, or \
             remove the lock file if process {pid} is not an actgaze job",
            dir.display(),
            file.display()
        ),
        None => format!(
            "{} is locked by {}, which names no process; remove it if no job uses the directory",
            dir.display(),
            file.display()
        ),
    }
}

impl CoreError {
    /// A [`CoreError::Config`] for `field` with `reason`, without a file.
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        CoreError::Config {
            field: field.into(),
            reason: reason.into(),
            source_path: None,
        }
    }

    /// A [`CoreError::Shape`] error.
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        CoreError::Shape {
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = CoreError> = std::result::Result<T, E>;
