//! File I/O that names what failed: [`IoError`] carries the operation and the file with the
//! operating system's error, so that a user reads `read runs/x/stage1.json: No such file or
//! directory` rather than the bare OS message. Every crate's error enum wraps it
//! (`#[error(transparent)] Io(#[from] IoError)`), so the message is the same wherever it
//! surfaces. [`IoContext::io`] names a `std::io::Result`; [`read`], [`read_to_string`] and
//! [`create_dir_all`] are the `std::fs` calls the workspace uses, already named. Atomic writes
//! are [`crate::run::atomic_write`].
//!
//! The message carries the OS error's text itself, so [`IoError`] has no `source()`: a
//! printer that walks the error chain (`anyhow`'s `{:#}`) names the cause once.
//!
//! ```
//! use actgaze_core::io::{self, IoContext};
//!
//! let missing = std::path::Path::new("no/such/file.json");
//! let err = io::read_to_string(missing).unwrap_err();
//! assert_eq!(err.op, "read");
//! assert!(err.to_string().starts_with("read no/such/file.json: "));
//!
//! let same = std::fs::read(missing).io("read", missing).unwrap_err();
//! assert_eq!(same.path, missing);
//! ```

use std::path::{Path, PathBuf};

/// A file operation that failed: what was being done, to which file, and why. The OS error is
/// part of the message, not a `source()`, so that it is printed once.
#[derive(Debug, thiserror::Error)]
#[error("{op} {path}: {os}")]
pub struct IoError {
    /// What was being done (`read`, `write`, `create directory`, `rename into`, ...).
    pub op: &'static str,
    /// The file or directory involved.
    pub path: PathBuf,
    /// The operating system's error.
    pub os: std::io::Error,
}

impl IoError {
    /// An [`IoError`] for `op` on `path`.
    pub fn new(op: &'static str, path: impl Into<PathBuf>, os: std::io::Error) -> Self {
        IoError {
            op,
            path: path.into(),
            os,
        }
    }

    /// Whether the file or directory does not exist.
    pub fn is_not_found(&self) -> bool {
        self.os.kind() == std::io::ErrorKind::NotFound
    }
}

/// Names the operation and the file of a `std::io::Result`.
pub trait IoContext<T> {
    /// The value, or an [`IoError`] for `op` on `path`.
    ///
    /// # Errors
    /// [`IoError`] when `self` is an error.
    fn io(self, op: &'static str, path: &Path) -> Result<T, IoError>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn io(self, op: &'static str, path: &Path) -> Result<T, IoError> {
        self.map_err(|source| IoError::new(op, path, source))
    }
}

/// [`std::fs::read`], naming the file.
///
/// # Errors
/// [`IoError`] with op `read`.
pub fn read(path: &Path) -> Result<Vec<u8>, IoError> {
    std::fs::read(path).io("read", path)
}

/// [`std::fs::read_to_string`], naming the file.
///
/// # Errors
/// [`IoError`] with op `read`.
pub fn read_to_string(path: &Path) -> Result<String, IoError> {
    std::fs::read_to_string(path).io("read", path)
}

/// [`std::fs::create_dir_all`], naming the directory.
///
/// # Errors
/// [`IoError`] with op `create directory`.
pub fn create_dir_all(path: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(path).io("create directory", path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_names_the_operation_and_the_file() {
        let dir = std::env::temp_dir().join(format!("actgaze-io-{}", std::process::id()));
        let path = dir.join("missing.json");
        let err = read(&path).expect_err("the file does not exist");
        assert_eq!(err.op, "read");
        assert_eq!(err.path, path);
        assert!(err.is_not_found());
        let text = err.to_string();
        assert!(
            text.starts_with(&format!("read {}: ", path.display())),
            "{text}"
        );
        assert!(text.ends_with(&err.os.to_string()), "{text}");
        // The cause is in the message, so a chain printer does not print it a second time.
        assert!(std::error::Error::source(&err).is_none());
        let chained = format!("{:#}", ChainDisplay(&err));
        assert_eq!(chained.matches(&err.os.to_string()).count(), 1, "{chained}");
    }

    /// Prints an error and its `source()` chain as `anyhow`'s `{:#}` does.
    struct ChainDisplay<'a>(&'a dyn std::error::Error);

    impl std::fmt::Display for ChainDisplay<'_> {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "{}", self.0)?;
            let mut next = self.0.source();
            while let Some(e) = next {
                write!(f, ": {e}")?;
                next = e.source();
            }
            Ok(())
        }
    }

    #[test]
    fn io_context_keeps_the_value_and_names_the_error() {
        let path = Path::new("x");
        assert_eq!(Ok::<_, std::io::Error>(3).io("write", path).ok(), Some(3));
        let err = Err::<(), _>(std::io::Error::other("disk full"))
            .io("write", path)
            .expect_err("an error");
        assert_eq!(err.to_string(), "write x: disk full");
        assert!(!err.is_not_found());
    }

    #[test]
    fn a_directory_is_not_read_as_a_file() {
        let dir = std::env::temp_dir();
        let err = read_to_string(&dir).expect_err("a directory is not a file");
        assert_eq!(err.op, "read");
        assert_eq!(err.path, dir);
    }
}
