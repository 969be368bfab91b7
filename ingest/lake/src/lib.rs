//! The lake: MCAP as the append-only source of truth, the Parquet projection
//! beside it, batch commits that survive SIGKILL, the writer lock, resume
//! (`record`, `batch`), rebuild, check, shards, and reading a task back from
//! the log (`lake_replay`). Knows nothing of models or collectors.

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod batch;
pub mod check;
pub mod error;
pub mod lake;
pub mod lake_replay;
pub mod mcap_log;
pub mod parquet_out;
pub mod rebuild;
pub mod record;
pub mod shard;

pub use error::{Error, ErrorKind, Result};
pub use lake::Lake;

use std::collections::BTreeMap;

/// The versions of everything that shapes a run, recorded in `run.json`.
/// The pinned crate versions are checked against Cargo.lock by a tidy test.
pub const STACK: &[(&str, &str)] =
    &[("mcap", "0.26.0"), ("parquet", "60.2.0"), ("arrow", "60.2.0"), ("rapier3d", "0.36.1"), ("zstd", "0.14.5")];

pub fn versions() -> BTreeMap<String, String> {
    let mut v: BTreeMap<String, String> = STACK.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    v.insert("magma-lake".into(), env!("CARGO_PKG_VERSION").into());
    v.insert("format".into(), magma_schemas::FORMAT_VERSION.to_string());
    v.insert("events".into(), magma_schemas::events::EVENTS_VERSION.to_string());
    v
}

/// The library string written into every MCAP and Parquet file: pinned, so
/// equal runs give equal bytes.
pub fn library_string() -> String {
    format!("magma-lake {} (mcap 0.26, parquet 60)", env!("CARGO_PKG_VERSION"))
}
