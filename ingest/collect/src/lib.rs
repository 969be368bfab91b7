//! The collectors: a plan's tasks run by a collector (MAGMA-GEN, Best-of-N,
//! CLEANER, AutoTraj, Expert, the ablations) with a policy and a coach from
//! `magma-models`, each task's events recorded into `magma-lake`; the
//! campaign around them (`generate`: batches, concurrency, resume, shards),
//! `--extend`, evaluation suites and calibration of the stand-ins.

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod baselines;
pub mod calibrate;
pub mod collect;
pub mod collector;
pub mod concurrent;
pub mod consult;
pub mod error;
pub mod eval;
pub mod extend;
pub mod generate;
pub mod magma_gen;
pub mod plan;
pub mod repair;

pub use error::{Error, ErrorKind, Result};
