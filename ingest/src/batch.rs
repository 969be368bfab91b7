//! Batches: the unit of writing and of commit. A batch covers a fixed set of
//! tasks (or the run header); its events stream into a temporary MCAP file
//! while the tasks run, its Parquet rows are buffered, and `commit` makes it
//! visible atomically. Each rayon worker owns its batch outright: no lock on
//! the hot path.

use std::collections::BTreeMap;
use std::fs;
use std::io::BufWriter;
use std::path::PathBuf;

use magma_schemas::events::{Event, EventKind};

use crate::error::{Error, IoContext, Result};
use crate::lake::{Commit, CommitFile, Lake, TMP_PREFIX, file_digest};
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
    mcap_tmp: PathBuf,
    mcap_final: PathBuf,
    rows: Tables,
}

/// The buffered rows of a batch, one table per event kind.
pub type Tables = BTreeMap<EventKind, TableBuilder>;

impl<'a> BatchWriter<'a> {
    pub fn begin(lake: &'a Lake, run: &str, batch: &str, tasks: Vec<u32>) -> Result<BatchWriter<'a>> {
        let dir = lake.log_dir(run);
        fs::create_dir_all(&dir).at(&dir)?;
        let mcap_final = dir.join(format!("{batch}.mcap"));
        let mcap_tmp = dir.join(format!("{TMP_PREFIX}{batch}.mcap"));
        let mcap = McapLog::create(&mcap_tmp)?;
        Ok(BatchWriter {
            lake,
            run: run.to_string(),
            batch: batch.to_string(),
            tasks,
            mcap,
            mcap_tmp,
            mcap_final,
            rows: BTreeMap::new(),
        })
    }

    /// Finishes every file, renames them into place, then writes the commit
    /// record: the batch is visible from that rename on.
    pub fn commit(self) -> Result<Commit> {
        let BatchWriter { lake, run, batch, tasks, mcap, mcap_tmp, mcap_final, rows } = self;
        let messages = mcap.messages();
        let w = mcap.finish().map_err(|e| Error::corrupt(&mcap_tmp, e))?;
        let f = w.into_inner().map_err(|e| Error::Io { path: mcap_tmp.clone(), err: e.into_error() })?;
        f.sync_all().at(&mcap_tmp)?;
        drop(f);
        fs::rename(&mcap_tmp, &mcap_final).at(&mcap_final)?;
        let (bytes, digest) = file_digest(&mcap_final)?;
        let mut files = vec![CommitFile { path: lake.rel(&mcap_final), records: messages, bytes, blake3: digest }];
        files.extend(write_tables(lake, &run, &batch, rows)?);
        let commit = Commit { batch, tasks, files };
        lake.commit(&run, &commit)?;
        Ok(commit)
    }
}

impl EventSink for BatchWriter<'_> {
    fn emit(&mut self, log_time: u64, event: &Event) -> Result<()> {
        debug_assert_eq!(event.run(), self.run, "event of another run in batch {}", self.batch);
        self.mcap.write(log_time, event).map_err(|e| Error::corrupt(&self.mcap_tmp, e))?;
        push(&mut self.rows, event, log_time);
        Ok(())
    }
}

fn push(tables: &mut Tables, event: &Event, log_time: u64) {
    let kind = event.kind();
    tables.entry(kind).or_insert_with(|| TableBuilder::new(kind)).push(event, log_time);
}

/// Writes one Parquet file per non-empty table of a batch, through a
/// temporary name; returns their commit entries.
pub fn write_tables(lake: &Lake, run: &str, batch: &str, tables: Tables) -> Result<Vec<CommitFile>> {
    let mut files = Vec::new();
    for (kind, table) in tables {
        if table.is_empty() {
            continue;
        }
        let dir = lake.table_dir(kind.table(), run);
        fs::create_dir_all(&dir).at(&dir)?;
        let fin = dir.join(format!("{batch}.parquet"));
        let tmp = dir.join(format!("{TMP_PREFIX}{batch}.parquet"));
        let n = write_table(&tmp, table)?;
        fs::rename(&tmp, &fin).at(&fin)?;
        let (bytes, digest) = file_digest(&fin)?;
        files.push(CommitFile { path: lake.rel(&fin), records: n, bytes, blake3: digest });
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
