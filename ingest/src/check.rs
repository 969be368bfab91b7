//! `magma lake check`: validates a lake. Format versions; every committed
//! file present with the size and digest its commit recorded; every MCAP and
//! Parquet file readable; and MCAP and Parquet agreeing on every count, per
//! batch and table. Problems are collected, not stopped at, so one corrupt
//! file does not hide the rest.

use std::collections::BTreeMap;

use magma_schemas::events::EventKind;

use crate::error::Result;
use crate::lake::{Lake, file_digest};
use crate::mcap_log::message_counts;
use crate::parquet_out::count_rows;

#[derive(Debug, Default, PartialEq, Eq)]
pub struct Checked {
    pub runs: usize,
    pub batches: usize,
    pub files: usize,
    /// Rows per table over the whole lake.
    pub rows: BTreeMap<String, u64>,
    pub problems: Vec<String>,
    /// Unfinished batch files of killed runs: (path, events a linear scan
    /// recovers). Not problems: `gen --resume` sweeps and re-runs them.
    pub uncommitted: Vec<(String, usize)>,
}

pub fn check(lake: &Lake) -> Result<Checked> {
    let mut out = Checked::default();
    for run in lake.runs()? {
        out.runs += 1;
        if let Err(e) = lake.read_run_config(&run) {
            out.problems.push(e.to_string());
        }
        let log_dir = lake.log_dir(&run);
        if let Ok(entries) = std::fs::read_dir(&log_dir) {
            let mut tmp: Vec<std::path::PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with(crate::lake::TMP_PREFIX)))
                .collect();
            tmp.sort();
            for p in tmp {
                let n = crate::mcap_log::recover(&p).map(|r| r.events.len()).unwrap_or(0);
                out.uncommitted.push((lake.rel(&p), n));
            }
        }
        let commits = match lake.commits(&run) {
            Ok(c) => c,
            Err(e) => {
                out.problems.push(e.to_string());
                continue;
            }
        };
        for c in commits {
            out.batches += 1;
            let mut mcap_counts: Option<BTreeMap<EventKind, u64>> = None;
            let mut parquet_rows: BTreeMap<EventKind, u64> = BTreeMap::new();
            // Named in every problem with a file, so a damaged record is found too.
            let record = lake.commits_dir(&run).join(format!("{}.json", c.batch));
            for f in &c.files {
                out.files += 1;
                let p = lake.abs(&f.path);
                match file_digest(&p) {
                    Err(e) => {
                        out.problems.push(format!("{e} (named by {})", record.display()));
                        continue;
                    }
                    Ok((bytes, digest)) if bytes != f.bytes || digest != f.blake3 => {
                        out.problems.push(format!(
                            "{}: contents differ from the commit record {} (size {bytes}, recorded {})",
                            p.display(),
                            record.display(),
                            f.bytes
                        ));
                        continue;
                    }
                    Ok(_) => {}
                }
                if f.path.ends_with(".mcap") {
                    match message_counts(&p)
                        .and_then(|counts| crate::mcap_log::read_all(&p).map(|all| (counts, (all.len(), tasks_of(&all)))))
                    {
                        Ok((counts, (n, seen))) => {
                            // The tasks the record lists are the ones the log holds
                            // (a damaged record otherwise misled replay silently).
                            let listed: std::collections::BTreeSet<u32> = c.tasks.iter().copied().collect();
                            if seen != listed {
                                out.problems.push(format!(
                                    "{}: lists tasks {listed:?}, its log {} holds {seen:?}",
                                    record.display(),
                                    f.path
                                ));
                            }
                            let total: u64 = counts.values().sum();
                            if total != n as u64 || total != f.records {
                                out.problems.push(format!(
                                    "{}: {n} messages read, {total} in its statistics, {} in its commit record {}",
                                    p.display(),
                                    f.records,
                                    record.display()
                                ));
                            }
                            mcap_counts = Some(counts);
                        }
                        Err(e) => out.problems.push(e.to_string()),
                    }
                } else {
                    let table = f.path.split('/').nth(1).unwrap_or("");
                    match (EventKind::from_table(table), count_rows(&p)) {
                        (Some(k), Ok(n)) => {
                            if n != f.records {
                                out.problems.push(format!(
                                    "{}: {n} rows, {} in its commit record {}",
                                    p.display(),
                                    f.records,
                                    record.display()
                                ));
                            }
                            parquet_rows.insert(k, n);
                            *out.rows.entry(table.to_string()).or_default() += n;
                        }
                        (None, _) => out.problems.push(format!("{}: not a table of this lake", p.display())),
                        (_, Err(e)) => out.problems.push(e.to_string()),
                    }
                }
            }
            if let Some(counts) = mcap_counts {
                for k in EventKind::ALL {
                    let m = counts.get(&k).copied().unwrap_or(0);
                    let p = parquet_rows.get(&k).copied().unwrap_or(0);
                    if m != p {
                        out.problems.push(format!(
                            "run {run} batch {}: {m} {} messages in MCAP, {p} rows in {}",
                            c.batch,
                            k.name(),
                            k.table()
                        ));
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The tasks whose slots of the deterministic clock a log's events fill.
fn tasks_of(events: &[(u64, magma_schemas::events::Event)]) -> std::collections::BTreeSet<u32> {
    use magma_schemas::events::{LOG_EPOCH_NS, TASK_SLOT_NS};
    events.iter().filter_map(|(t, _)| t.checked_sub(LOG_EPOCH_NS).map(|d| (d / TASK_SLOT_NS) as u32)).collect()
}
