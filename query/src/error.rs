//! The query crate's error type: the user's request, the SQL, or the lake.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request cannot be served as asked (unknown run, bad flag, ...).
    #[error("{0}")]
    Usage(String),
    /// The SQL does not parse, plan or run; one line, with its position
    /// when known.
    #[error("query: {0}")]
    Query(String),
    #[error(transparent)]
    Lake(#[from] magma_ingest::Error),
    #[error("{0}")]
    DataFusion(String),
    #[error("{path}: {message}")]
    Io { path: std::path::PathBuf, message: String },
}

impl From<datafusion::error::DataFusionError> for Error {
    fn from(e: datafusion::error::DataFusionError) -> Error {
        Error::DataFusion(crate::session::one_line(&e))
    }
}

pub type Result<T> = std::result::Result<T, Error>;
