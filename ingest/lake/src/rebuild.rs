//! `magma lake rebuild`: regenerates every Parquet table of a run from its
//! MCAP log alone, through the same projection the writer used, and reports
//! whether each file came out byte-identical to the one it replaces. Also
//! the repair of one damaged batch (`lake check --repair`). Both hold the
//! run's writer lock and write through the staging folder, so readers see
//! the old file or the new one, never a partial one.

use std::fs;

use crate::batch::{publish, rows_of, stage_tables};
use crate::error::{Error, Result};
use crate::lake::{Commit, Lake, WriterLock};
use crate::mcap_log::read_all;

#[derive(Debug, Default, PartialEq, Eq)]
pub struct Rebuilt {
    pub files: usize,
    /// Files whose bytes changed (or that were missing).
    pub changed: Vec<String>,
}

pub fn rebuild(lake: &Lake, run: &str) -> Result<Rebuilt> {
    lake.require_run(run)?;
    let lock = lake.lock_writer(run, "lake rebuild")?;
    let mut out = Rebuilt::default();
    for c in lake.commits(run)? {
        let r = rebuild_batch(lake, run, &c, &lock)?;
        out.files += r.files;
        out.changed.extend(r.changed);
    }
    Ok(out)
}

/// Rebuilds the Parquet files of one committed batch from its MCAP log,
/// which must match its commit record (else nothing is written), and
/// rewrites the commit record if any file's bytes changed.
pub fn rebuild_batch(lake: &Lake, run: &str, c: &Commit, _lock: &WriterLock) -> Result<Rebuilt> {
    let mut out = Rebuilt::default();
    let Some(log) = c.files.iter().find(|f| f.path.ends_with(".mcap")).cloned() else { return Ok(out) };
    lake.read_verified(&log)?;
    let events = read_all(&lake.abs(&log.path))?;
    let staging = lake.staging_dir(run, &format!("rebuild-{}", c.batch));
    let staged = stage_tables(lake, run, &c.batch, &staging, rows_of(&events))?;
    let mut all = vec![log];
    let mut same = true;
    for s in &staged {
        out.files += 1;
        let before = c.files.iter().find(|f| f.path == s.file.path);
        let intact = before.is_some_and(|b| b == &s.file)
            && fs::read(lake.abs(&s.file.path)).is_ok_and(|bytes| s.file.verify(&bytes).is_ok());
        same &= before == Some(&s.file);
        if !intact {
            out.changed.push(s.file.path.clone());
        }
        all.push(s.file.clone());
    }
    if c.files.iter().filter(|f| f.is_parquet()).count() != staged.len() {
        same = false;
    }
    if out.changed.is_empty() && same {
        fs::remove_dir_all(&staging).map_err(|err| Error::Io { path: staging.clone(), err })?;
        return Ok(out);
    }
    publish(lake, staged)?;
    fs::remove_dir_all(&staging).map_err(|err| Error::Io { path: staging.clone(), err })?;
    if !same {
        lake.commit(run, &Commit { batch: c.batch.clone(), tasks: c.tasks.clone(), files: all })?;
    }
    Ok(out)
}
