//! The collector crate's error type: the lake's and the models' errors,
//! kept variant for variant (so a caller matches one enum), and the
//! collectors' own. Each variant says whose problem it is ([`ErrorKind`]).

use std::path::PathBuf;

pub use magma_schemas::ErrorKind;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request cannot be served as asked: a flag, a name (unknown run,
    /// run exists), or a file the user wrote (a plan, a profile, a suite).
    #[error("{0}")]
    Usage(String),
    /// Data read from a lake is not what the lake says it should be.
    #[error("{path}: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error(transparent)]
    Data(#[from] magma_replay::DataError),
    /// A served model's endpoint is down: the server's problem.
    #[error("{0}")]
    ModelServer(String),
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
            Error::Data(_) => ErrorKind::Usage,
            Error::ModelServer(_) => ErrorKind::Unavailable,
            Error::Internal(_) => ErrorKind::Internal,
        }
    }

    /// One line whatever the message quotes (`escape_lines`).
    pub fn corrupt(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Error {
        Error::Corrupt { path: path.into(), message: magma_schemas::error_kind::escape_lines(message) }
    }
}

impl From<magma_lake::Error> for Error {
    fn from(e: magma_lake::Error) -> Error {
        use magma_lake::Error as L;
        match e {
            L::Usage(m) => Error::Usage(m),
            L::Corrupt { path, message } => Error::Corrupt { path, message },
            L::Io { path, err } => Error::Io { path, err },
            L::Data(e) => Error::Data(e),
            L::Internal(m) => Error::Internal(m),
        }
    }
}

impl From<magma_models::Error> for Error {
    fn from(e: magma_models::Error) -> Error {
        match e {
            magma_models::Error::Usage(m) => Error::Usage(m),
            magma_models::Error::ModelServer(m) => Error::ModelServer(m),
        }
    }
}
