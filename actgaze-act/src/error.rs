//! Errors of this crate: each names the file it comes from and, for a configuration, the key.

use std::path::{Path, PathBuf};

/// What can go wrong reading, building or writing an ACT checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum ActError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A configuration file is invalid or asks for something this crate does not build.
    #[error("{}: `{key}`: {message}", path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// The offending key (dotted for nested keys).
        key: String,
        /// What is wrong with it.
        message: String,
    },
    /// A weights or statistics file is unreadable or does not fit the configuration.
    #[error("{}: {message}", path.display())]
    Weights {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// Inputs given to the policy do not fit its configuration.
    #[error("input: {0}")]
    Input(String),
}

impl ActError {
    /// A [`ActError::Config`] error.
    pub fn config(path: &Path, key: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Config {
            path: path.to_path_buf(),
            key: key.into(),
            message: message.into(),
        }
    }

    /// A [`ActError::Weights`] error.
    pub fn weights(path: &Path, message: impl Into<String>) -> Self {
        Self::Weights {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// A [`ActError::Io`] error.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// This crate's result type.
pub type Result<T> = std::result::Result<T, ActError>;
