//! DataFusion over the lake: the session (tables with explicit schemas, the
//! Hive partition `run`, declared sort orders, a memory limit with
//! spilling), the views of `sql/` (subtree success, selection, coverage,
//! budget, proposals), the paper's Table 2 (`metrics`), the SFT export and
//! the HTML report (`report`).
//! The only crate that knows DataFusion.

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod error;
pub mod export;
pub mod export_verify;
pub mod extend_sql;
pub mod format;
pub mod metrics;
pub mod remote;
pub mod replay_fn;
pub mod report;
pub mod session;
pub mod snapshot;
pub mod views;

pub use error::{Error, Result};
pub use session::{LakeSession, SessionOptions};
