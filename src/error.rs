//! The library's error type: every variant names the file (and field) it is about.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    // The I/O error is part of the message, not a separate source, so error chains do not
    // print it twice.
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: {field}: {problem}")]
    Config {
        path: PathBuf,
        field: String,
        problem: String,
    },
    #[error("{path}: {problem}")]
    Output { path: PathBuf, problem: String },
    #[error("{path}: not a valid MCAP file: {error}")]
    Mcap { path: PathBuf, error: mcap::McapError },
    #[error("{path}: {problem}")]
    Input { path: PathBuf, problem: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A failure writing the MCAP file `path`: the operating system's error as such (a full
    /// disk says "No space left on device"), anything else as a failed write, never as a
    /// damaged input.
    pub fn mcap_write(path: impl Into<PathBuf>, source: mcap::McapError) -> Self {
        let path = path.into();
        match source {
            mcap::McapError::Io(error) => Error::Io { path, error },
            other => Error::Output { path, problem: format!("writing MCAP failed: {other}") },
        }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            error: source,
        }
    }
}
