//! `magma lake rebuild`: regenerates every Parquet table of a run from its
//! MCAP log alone, through the same projection the writer used, and reports
//! whether each file came out byte-identical to the one it replaces.

use std::fs;

use crate::batch::{rows_of, write_tables};
use crate::error::{IoContext, Result};
use crate::lake::{Commit, Lake};
use crate::mcap_log::read_all;

#[derive(Debug, Default, PartialEq, Eq)]
pub struct Rebuilt {
    pub files: usize,
    /// Files whose bytes changed (or that were missing).
    pub changed: Vec<String>,
}

pub fn rebuild(lake: &Lake, run: &str) -> Result<Rebuilt> {
    lake.require_run(run)?;
    let mut out = Rebuilt::default();
    for c in lake.commits(run)? {
        let Some(log) = c.files.iter().find(|f| f.path.ends_with(".mcap")).cloned() else { continue };
        let events = read_all(&lake.abs(&log.path))?;
        let before: std::collections::BTreeMap<String, Option<Vec<u8>>> = c
            .files
            .iter()
            .filter(|f| f.path.ends_with(".parquet"))
            .map(|f| (f.path.clone(), fs::read(lake.abs(&f.path)).ok()))
            .collect();
        let files = write_tables(lake, run, &c.batch, rows_of(&events))?;
        for f in &files {
            out.files += 1;
            let now = fs::read(lake.abs(&f.path)).at(&lake.abs(&f.path))?;
            if before.get(&f.path).cloned().flatten().as_deref() != Some(now.as_slice()) {
                out.changed.push(f.path.clone());
            }
        }
        let mut all = vec![log];
        all.extend(files);
        lake.commit(run, &Commit { batch: c.batch.clone(), tasks: c.tasks.clone(), files: all })?;
    }
    Ok(out)
}
