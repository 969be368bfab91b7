//! Policies, the coach, the collectors (MAGMA-GEN and the baselines) and the
//! lake writer (MCAP + Parquet + commits, resume). This crate exists and
//! builds with its pinned stack (mcap, parquet, arrow, rayon); its contents
//! arrive with the event-lake and collector issues.
