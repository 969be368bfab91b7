//! The query crate's error type: the user's request, the SQL, the lake, or
//! a bug; [`Error::kind`] says whose problem it is.

use datafusion::error::DataFusionError;
use magma_lake::ErrorKind as Kind;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request cannot be served as asked (unknown run, bad flag, ...).
    #[error("{0}")]
    Usage(String),
    /// The SQL does not parse, plan or run; one line, with its position
    /// when known.
    #[error("query: {0}")]
    Query(String),
    /// The lake (or a row read from it) is damaged, or the lake layer
    /// failed; its own error says which.
    #[error(transparent)]
    Lake(#[from] magma_lake::Error),
    /// DataFusion's error, kept as its type so its kind survives.
    #[error("{}", one_line(.0))]
    DataFusion(#[from] DataFusionError),
    #[error("{path}: {message}")]
    Io { path: std::path::PathBuf, message: String },
    /// A lake's object store cannot be reached or fails (`remote/`).
    #[error("{0}")]
    Unavailable(String),
    /// A broken invariant of this program's own: a bug, to be reported.
    #[error("internal error (a bug in magma): {0}")]
    Internal(String),
}

impl Error {
    /// A row read from the lake that breaks its invariants: a data error
    /// naming `path` (the file, or the table's folder) and the row.
    pub fn corrupt(path: impl Into<std::path::PathBuf>, message: impl std::fmt::Display) -> Error {
        Error::Lake(magma_lake::Error::corrupt(path, message))
    }

    pub fn kind(&self) -> Kind {
        match self {
            Error::Usage(_) | Error::Query(_) => Kind::Usage,
            Error::Lake(e) => e.kind(),
            Error::DataFusion(e) => datafusion_kind(e),
            Error::Io { .. } => Kind::Io,
            Error::Unavailable(_) => Kind::Unavailable,
            Error::Internal(_) => Kind::Internal,
        }
    }
}

/// Whose problem a DataFusion error is: the file system's, the data's (a
/// Parquet file it cannot decode), ours (an error of the lake layer passed
/// through a table provider or a function, or DataFusion's own internal
/// error), or else the request's (SQL, plan, schema, memory limit).
fn datafusion_kind(e: &DataFusionError) -> Kind {
    if let Some(lake) = lake_error_in(e) {
        return lake.kind();
    }
    match e.find_root() {
        DataFusionError::IoError(_) | DataFusionError::ObjectStore(_) => Kind::Io,
        DataFusionError::ParquetError(_) => Kind::Data,
        DataFusionError::External(x) => {
            if let Some(e) = x.downcast_ref::<Error>() {
                e.kind()
            } else if x.is::<std::io::Error>() {
                Kind::Io
            } else {
                Kind::Internal
            }
        }
        DataFusionError::Internal(_) => Kind::Internal,
        _ => Kind::Usage,
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// The lake layer's error an error carries somewhere in its chain of
/// sources (a table provider's, the snapshot store's through Parquet and
/// object_store, a replay function's), if any.
pub fn lake_error_in<'a>(e: &'a (dyn std::error::Error + 'static)) -> Option<&'a magma_lake::Error> {
    let mut cur = Some(e);
    while let Some(c) = cur {
        if let Some(lake) = c.downcast_ref::<magma_lake::Error>() {
            return Some(lake);
        }
        cur = c.source();
    }
    None
}

/// A DataFusion error as one line (its text with whitespace runs, newlines
/// among them, folded to one space).
pub fn one_line(e: &DataFusionError) -> String {
    // An error of the lake layer passed through DataFusion reads as itself.
    if let Some(lake) = lake_error_in(e) {
        return lake.to_string();
    }
    let s = e.to_string();
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(e: Error, kind: Kind) {
        assert_eq!(e.kind(), kind, "{e}");
        assert!(!e.to_string().contains('\n'), "{e}");
    }

    #[test]
    fn each_error_names_its_kind_through_datafusion_wrappers() {
        check(Error::Usage("x".into()), Kind::Usage);
        check(Error::corrupt("lake/tables/transitions/run=r", "node 3: bad"), Kind::Data);
        check(DataFusionError::Plan("no column\nx".into()).into(), Kind::Usage);
        check(DataFusionError::Internal("oops".into()).into(), Kind::Internal);
        let lake = magma_lake::Error::corrupt("f.parquet", "damaged");
        let wrapped = DataFusionError::Context("scan".into(), Box::new(DataFusionError::External(Box::new(lake))));
        check(wrapped.into(), Kind::Data);
        let io = std::io::Error::other("disk");
        check(DataFusionError::External(Box::new(io)).into(), Kind::Io);
        check(DataFusionError::IoError(std::io::Error::other("disk")).into(), Kind::Io);
    }
}
