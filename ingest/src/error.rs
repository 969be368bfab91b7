//! The ingest crate's one error type. Each variant says whose problem it is:
//! the user's request, the data on disk, or an I/O failure.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request cannot be served as asked (unknown run, run exists, ...).
    #[error("{0}")]
    Usage(String),
    /// A file on disk is not what the lake says it should be.
    #[error("{path}: {message}")]
    Corrupt { path: PathBuf, message: String },
    /// (`err` rather than `source`, so the message is printed once.)
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error(transparent)]
    Data(#[from] magma_replay::DataError),
    /// A served model's endpoint is down (`health`): the server's problem,
    /// not the data's.
    #[error("{0}")]
    ModelServer(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// One line whatever the message quotes: a damaged file's bytes (a field
    /// name with a newline in it, found by the fuzzer) stay escaped.
    pub fn corrupt(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Error {
        let message = message.to_string().replace('\n', "\\n").replace('\r', "\\r");
        Error::Corrupt { path: path.into(), message }
    }
}

/// Attaches a path to an I/O error.
pub trait IoContext<T> {
    fn at(self, path: &std::path::Path) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: &std::path::Path) -> Result<T> {
        self.map_err(|err| Error::Io { path: path.to_path_buf(), err })
    }
}
