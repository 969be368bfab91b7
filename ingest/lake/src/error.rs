//! The lake crate's error type. Each variant says whose problem it is
//! ([`ErrorKind`]): the user's request, the data in a lake, the file system,
//! or a bug of ours.

use std::path::PathBuf;

pub use magma_schemas::ErrorKind;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request cannot be served as asked: a flag, a name (unknown run,
    /// run exists, unknown node).
    #[error("{0}")]
    Usage(String),
    /// Data read from a lake is not what the lake says it should be: a
    /// damaged file, or a row that breaks the lake's invariants. `path`
    /// names the file (or the table's folder) and `message` the row.
    #[error("{path}: {message}")]
    Corrupt { path: PathBuf, message: String },
    /// (`err` rather than `source`, so the message is printed once.)
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    /// A task replayed from the log names scenario data that does not load.
    #[error(transparent)]
    Data(#[from] magma_replay::DataError),
    /// A broken invariant of this program's own: a bug, to be reported.
    #[error("internal error (a bug in magma): {0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::Usage(_) => ErrorKind::Usage,
            Error::Corrupt { .. } => ErrorKind::Data,
            Error::Io { .. } => ErrorKind::Io,
            // Scenario data files are the user's (`--data DIR`) or embedded.
            Error::Data(_) => ErrorKind::Usage,
            Error::Internal(_) => ErrorKind::Internal,
        }
    }

    /// One line whatever the message quotes (`escape_lines`).
    pub fn corrupt(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Error {
        Error::Corrupt { path: path.into(), message: magma_schemas::error_kind::escape_lines(message) }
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
