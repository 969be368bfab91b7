//! The models crate's error type: a model spec or prompt file the user got
//! wrong, or a model server that is down.

pub use magma_schemas::ErrorKind;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A spec (`--policy`, `--coach`, `--simuser`), a profile or a prompt
    /// template that cannot be used as written.
    #[error("{0}")]
    Usage(String),
    /// A served model's endpoint is down (`health`): the server's problem,
    /// not the data's.
    #[error("{0}")]
    ModelServer(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::Usage(_) => ErrorKind::Usage,
            Error::ModelServer(_) => ErrorKind::Unavailable,
        }
    }
}
