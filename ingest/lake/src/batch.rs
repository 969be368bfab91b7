//! Batches: the unit of writing and of commit. A batch covers a fixed set of
//! tasks (or the run header); its events stream into an MCAP file in the
//! run's staging folder while the tasks run, its Parquet rows are buffered,
//! and `commit` writes the tables beside it, renames every file into place
//! and then writes the commit record that makes the batch visible. Each
//! rayon worker owns its batch outright: no lock on the hot path. The
//! caller holds the run's writer lock.

use std::collections::BTreeMap;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use magma_schemas::events::{Event, EventKind};

use crate::error::{Error, IoContext, Result};
use crate::lake::{Commit, CommitFile, Lake, digest, segments_of, sync_dir};
use crate::mcap_log::McapLog;
use crate::parquet_out::{TableBuilder, write_table};

/// Where events go.
pub trait EventSink {
    fn emit(&mut self, log_time: u64, event: &Event) -> Result<()>;
}

/// Discards events (to measure the cost of logging).
pub struct NullSink;

impl EventSink for NullSink {
    fn emit(&mut self, _: u64, _: &Event) -> Result<()> {
        Ok(())
    }
}

/// Keeps events in memory (tests, rebuild).
#[derive(Default)]
pub struct VecSink(pub Vec<(u64, Event)>);

impl EventSink for VecSink {
    fn emit(&mut self, t: u64, e: &Event) -> Result<()> {
        self.0.push((t, e.clone()));
        Ok(())
    }
}

pub struct BatchWriter<'a> {
    lake: &'a Lake,
    run: String,
    batch: String,
    tasks: Vec<u32>,
    mcap: McapLog<BufWriter<fs::File>>,
    staging: PathBuf,
    mcap_staged: PathBuf,
    rows: Tables,
}

/// The buffered rows of a batch, one table per event kind.
pub type Tables = BTreeMap<EventKind, TableBuilder>;

/// A finished, synced file in a staging folder, with its commit entry
/// (which names where it goes).
pub struct Staged {
    pub from: PathBuf,
    pub file: CommitFile,
}

impl<'a> BatchWriter<'a> {
    pub fn begin(lake: &'a Lake, run: &str, batch: &str, tasks: Vec<u32>) -> Result<BatchWriter<'a>> {
        let staging = lake.staging_dir(run, batch);
        // Left by a killed writer of this batch (the caller holds the lock,
        // so no one else writes it).
        if staging.exists() {
            fs::remove_dir_all(&staging).at(&staging)?;
        }
        fs::create_dir_all(&staging).at(&staging)?;
        let mcap_staged = staging.join(format!("{batch}.mcap"));
        let mcap = McapLog::create(&mcap_staged)?;
        Ok(BatchWriter {
            lake,
            run: run.to_string(),
            batch: batch.to_string(),
            tasks,
            mcap,
            staging,
            mcap_staged,
            rows: BTreeMap::new(),
        })
    }

    /// Finishes every file in the staging folder, renames them into place,
    /// then writes the commit record: the batch is visible from that rename
    /// on.
    pub fn commit(self) -> Result<Commit> {
        let BatchWriter { lake, run, batch, tasks, mcap, staging, mcap_staged, rows } = self;
        let messages = mcap.messages();
        let w = mcap.finish().map_err(|e| Error::corrupt(&mcap_staged, e))?;
        let f = w.into_inner().map_err(|e| Error::Io { path: mcap_staged.clone(), err: e.into_error() })?;
        f.sync_all().at(&mcap_staged)?;
        drop(f);
        let bytes = fs::read(&mcap_staged).at(&mcap_staged)?;
        let mcap_final = lake.log_dir(&run).join(format!("{batch}.mcap"));
        let mut staged = vec![Staged {
            from: mcap_staged,
            file: CommitFile {
                path: lake.rel(&mcap_final),
                records: messages,
                bytes: bytes.len() as u64,
                blake3: digest(&bytes),
                segments: Vec::new(),
            },
        }];
        staged.extend(stage_tables(lake, &run, &batch, &staging, rows)?);
        let files = publish(lake, staged)?;
        let commit = Commit { batch, tasks, files };
        lake.commit(&run, &commit)?;
        fs::remove_dir(&staging).at(&staging)?;
        Ok(commit)
    }
}

impl EventSink for BatchWriter<'_> {
    fn emit(&mut self, log_time: u64, event: &Event) -> Result<()> {
        debug_assert_eq!(event.run(), self.run, "event of another run in batch {}", self.batch);
        self.mcap.write(log_time, event).map_err(|e| Error::corrupt(&self.mcap_staged, e))?;
        push(&mut self.rows, event, log_time);
        Ok(())
    }
}

fn push(tables: &mut Tables, event: &Event, log_time: u64) {
    let kind = event.kind();
    tables.entry(kind).or_insert_with(|| TableBuilder::new(kind)).push(event, log_time);
}

/// Writes one Parquet file per non-empty table of a batch into `staging`,
/// synced, with its commit entry (whole-file hash and segment hashes).
pub fn stage_tables(lake: &Lake, run: &str, batch: &str, staging: &Path, tables: Tables) -> Result<Vec<Staged>> {
    fs::create_dir_all(staging).at(staging)?;
    let mut out = Vec::new();
    for (kind, table) in tables {
        if table.is_empty() {
            continue;
        }
        let from = staging.join(format!("{}.parquet", kind.table()));
        let (n, bounds) = write_table(&from, table)?;
        let bytes = fs::read(&from).at(&from)?;
        let fin = lake.table_dir(kind.table(), run).join(format!("{batch}.parquet"));
        out.push(Staged {
            from,
            file: CommitFile {
                path: lake.rel(&fin),
                records: n,
                bytes: bytes.len() as u64,
                blake3: digest(&bytes),
                segments: segments_of(&bytes, bounds),
            },
        });
    }
    Ok(out)
}

/// Renames staged files into place; returns their commit entries. Until a
/// commit record names them, readers ignore them. The folder of the log is
/// synced (a log lost to a power cut after its commit could not be
/// rebuilt); those of the Parquet files are not (one sync per table per
/// batch doubled the time of small batches, and `lake check --repair`
/// rebuilds a lost Parquet file from the log).
pub fn publish(lake: &Lake, staged: Vec<Staged>) -> Result<Vec<CommitFile>> {
    let mut dirs = std::collections::BTreeSet::new();
    let mut files = Vec::with_capacity(staged.len());
    for s in staged {
        let to = lake.abs(&s.file.path);
        let dir = to.parent().expect("lake files have a folder").to_path_buf();
        if !dirs.contains(&(dir.clone(), false)) && !dirs.contains(&(dir.clone(), true)) {
            fs::create_dir_all(&dir).at(&dir)?;
        }
        fs::rename(&s.from, &to).at(&to)?;
        dirs.insert((dir, !s.file.is_parquet()));
        files.push(s.file);
    }
    for (d, sync) in dirs {
        if sync {
            sync_dir(&d)?;
        }
    }
    Ok(files)
}

/// Groups events into table rows, as a batch writer would.
pub fn rows_of(events: &[(u64, Event)]) -> Tables {
    let mut tables = Tables::new();
    for (t, e) in events {
        push(&mut tables, e, *t);
    }
    tables
}
