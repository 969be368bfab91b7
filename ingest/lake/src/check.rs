//! `magma lake check [--repair]`: validates a lake. Format versions; every
//! committed file present with the size, blake3 and segment hashes its
//! commit recorded; every MCAP and Parquet file readable; MCAP and Parquet
//! agreeing on every count, per batch and table. Problems are collected,
//! not stopped at, so one corrupt file does not hide the rest. Files no
//! commit names are not problems (readers never see them): those of a run
//! a live writer holds are in progress, the rest are stray, left by a kill.
//!
//! `repair` takes each run's writer lock (skipping runs being written),
//! removes its stray files, rebuilds every damaged Parquet file of a batch
//! whose MCAP log is intact from that log (byte-identical to what was
//! committed, when the same build wrote it), and finishes interrupted
//! drops. A damaged log cannot be repaired: it is the source of truth.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use magma_schemas::events::EventKind;

use crate::error::Result;
use crate::lake::{DROP_PREFIX, Holder, LAKE_FILE, Lake, TMP_PREFIX, files_under};
use crate::mcap_log::message_counts;
use crate::parquet_out::count_rows;
use crate::shard::Shard;

/// A committed file that is not what its commit recorded.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Damage {
    pub run: String,
    pub batch: String,
    pub path: String,
    pub parquet: bool,
}

#[derive(Debug, Default, PartialEq, Eq)]
pub struct Checked {
    pub runs: usize,
    pub batches: usize,
    pub files: usize,
    /// Rows per table over the whole lake.
    pub rows: BTreeMap<String, u64>,
    pub problems: Vec<String>,
    /// Committed files that are missing or damaged, in lake order.
    pub damaged: Vec<Damage>,
    /// Files no commit names whose writer is gone: (path, what it is).
    /// Readers ignore them; `repair` (or `gen --resume`) removes them.
    pub stray: Vec<(String, String)>,
    /// Runs a live writer holds: (run, holder, uncommitted files so far).
    pub in_progress: Vec<(String, Holder, usize)>,
    /// Runs whose drop was interrupted (`lake drop-run` finishes them).
    pub half_dropped: Vec<String>,
}

impl Checked {
    /// The command that clears the stray files.
    pub fn stray_hint(&self, lake: &Lake) -> String {
        format!("`magma lake check --lake {} --repair` removes them", lake.root().display())
    }
}

/// Uncommitted files of one run: staging, and files in its log and table
/// folders that no commit names.
fn uncommitted(lake: &Lake, run: &str, committed: &BTreeSet<String>) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for p in files_under(&lake.staging_root(run))? {
        let what = if p.extension().is_some_and(|e| e == "mcap") {
            let n = crate::mcap_log::recover(&p).map(|r| r.events.len()).unwrap_or(0);
            format!("an unfinished batch's log, {n} events recoverable by a linear scan")
        } else {
            "an unfinished batch's file".to_string()
        };
        out.push((lake.rel(&p), what));
    }
    let mut dirs = vec![lake.log_dir(run)];
    dirs.extend(EventKind::ALL.iter().map(|k| lake.table_dir(k.table(), run)));
    for d in dirs {
        for p in files_under(&d)? {
            let rel = lake.rel(&p);
            if !committed.contains(&rel) {
                out.push((rel, "named by no commit (a batch killed while committing)".to_string()));
            }
        }
    }
    for d in [lake.commits_dir(run), lake.run_dir(run)] {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        let mut tmp: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with(TMP_PREFIX)))
            .collect();
        tmp.sort();
        out.extend(tmp.into_iter().map(|p| (lake.rel(&p), "a temporary file of an unfinished write".to_string())));
    }
    Ok(out)
}

pub fn check(lake: &Lake) -> Result<Checked> {
    let mut out = Checked::default();
    let runs = lake.runs()?;
    for run in &runs {
        out.runs += 1;
        if let Err(e) = lake.read_run_config(run) {
            out.problems.push(e.to_string());
        }
        let commits = match lake.commits(run) {
            Ok(c) => c,
            Err(e) => {
                out.problems.push(e.to_string());
                continue;
            }
        };
        let committed: BTreeSet<String> = commits.iter().flat_map(|c| c.files.iter().map(|f| f.path.clone())).collect();
        let pending = uncommitted(lake, run, &committed)?;
        // A file is in progress while a live writer may write it: the whole
        // run's writer any, a shard's those of its batches (and whatever
        // names no batch); the rest is stray, even beside live shards.
        let count = lake.partition(run).ok().flatten().map(|p| p.count);
        let covers = |w: Option<u32>, rel: &str| match (w, count, lake.batch_of(run, rel)) {
            (Some(index), Some(count), Some(batch)) => Shard { index, count }.owns_batch(&batch),
            _ => true,
        };
        let writers = lake.live_writers(run);
        for (w, h) in &writers {
            let n = pending.iter().filter(|(rel, _)| covers(*w, rel)).count();
            out.in_progress.push((run.clone(), h.clone(), n));
        }
        out.stray.extend(pending.into_iter().filter(|(rel, _)| !writers.iter().any(|(w, _)| covers(*w, rel))));
        for c in commits {
            out.batches += 1;
            let mut mcap_counts: Option<BTreeMap<EventKind, u64>> = None;
            let mut parquet_rows: BTreeMap<EventKind, u64> = BTreeMap::new();
            // Named in every problem with a file, so a damaged record is found too.
            let record = lake.commits_dir(run).join(format!("{}.json", c.batch));
            for f in &c.files {
                out.files += 1;
                let p = lake.abs(&f.path);
                if let Err(e) = lake.read_verified(f) {
                    out.problems.push(format!("{e} (named by {})", record.display()));
                    out.damaged.push(Damage {
                        run: run.clone(),
                        batch: c.batch.clone(),
                        path: f.path.clone(),
                        parquet: f.is_parquet(),
                    });
                    continue;
                }
                if f.path.ends_with(".mcap") {
                    match message_counts(&p).and_then(|counts| {
                        crate::mcap_log::read_all(&p).map(|all| (counts, (all.len(), tasks_of(&all))))
                    }) {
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
                    match (f.table(), count_rows(&p)) {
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
            if out.damaged.iter().any(|d| d.run == *run && d.batch == c.batch) {
                continue;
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
    foreign(lake, &runs, &mut out)?;
    Ok(out)
}

/// What lies in the lake's folders besides runs: interrupted drops, run
/// folders without a config, table partitions of no run, unknown entries.
fn foreign(lake: &Lake, runs: &[String], out: &mut Checked) -> Result<()> {
    let known: BTreeSet<&str> = runs.iter().map(String::as_str).collect();
    let runs_dir = lake.root().join("runs");
    let mut dropping = BTreeSet::new();
    if let Ok(entries) = std::fs::read_dir(&runs_dir) {
        let mut names: Vec<String> =
            entries.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        for name in names {
            if let Some(run) = name.strip_prefix(DROP_PREFIX) {
                dropping.insert(run.to_string());
                let holder = crate::lake::Holder::parse_file(&lake.drop_dir(run).join(crate::lake::LOCK_FILE));
                match holder.filter(Holder::alive) {
                    Some(h) => out.in_progress.push((run.to_string(), h, 0)),
                    None => out.half_dropped.push(run.to_string()),
                }
            } else if !known.contains(name.as_str()) {
                let files = files_under(&runs_dir.join(&name))?;
                // A folder holding only a free lock is a run whose first
                // writer stopped before writing its config: nothing in it.
                let only_lock = files.iter().all(|p| lake.is_lock_file(&name, p));
                if !only_lock && lake.active_writer(&name).is_none() {
                    out.stray
                        .extend(files.iter().map(|p| (lake.rel(p), "in a run folder without run.json".to_string())));
                }
            }
        }
    }
    let tables = lake.tables_root();
    if let Ok(entries) = std::fs::read_dir(&tables) {
        let mut dirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        dirs.sort();
        for d in dirs {
            let table = d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if !d.is_dir() || EventKind::from_table(&table).is_none() {
                out.stray
                    .extend(files_under(&d)?.iter().map(|p| (lake.rel(p), "not a table of this lake".to_string())));
                if d.is_file() {
                    out.stray.push((lake.rel(&d), "not a table of this lake".to_string()));
                }
                continue;
            }
            let mut parts: Vec<PathBuf> =
                std::fs::read_dir(&d).into_iter().flatten().filter_map(|e| e.ok().map(|e| e.path())).collect();
            parts.sort();
            for part in parts {
                let name = part.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let run = name.strip_prefix("run=");
                if run.is_some_and(|r| known.contains(r) || dropping.contains(r)) {
                    continue;
                }
                let writing = run.is_some_and(|r| lake.active_writer(r).is_some());
                if writing {
                    continue;
                }
                let why = if run.is_some() { "a table partition of no run" } else { "not a partition of this lake" };
                if part.is_dir() {
                    out.stray.extend(files_under(&part)?.iter().map(|p| (lake.rel(p), why.to_string())));
                } else {
                    out.stray.push((lake.rel(&part), why.to_string()));
                }
            }
        }
    }
    if let Ok(entries) = std::fs::read_dir(lake.root()) {
        let mut names: Vec<String> =
            entries.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        let manifests: BTreeSet<String> = lake.temporary_manifests()?.into_iter().map(|(p, _)| lake.rel(&p)).collect();
        for name in names {
            if manifests.contains(&name) {
                out.stray.push((name, "the temporary manifest of a killed `gen`".to_string()));
            } else if ![LAKE_FILE, "runs", "tables"].contains(&name.as_str()) {
                out.stray.push((name, "not part of the lake (repair leaves it; remove it by hand)".to_string()));
            }
        }
    }
    Ok(())
}

/// What `repair` did.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Repaired {
    /// Stray files removed.
    pub removed: Vec<PathBuf>,
    /// Parquet files rebuilt from their log: (path, byte-identical to what
    /// its commit recorded).
    pub rebuilt: Vec<(String, bool)>,
    /// Damaged files that could not be repaired, with why.
    pub unrepaired: Vec<(String, String)>,
    /// Runs skipped because a writer holds them.
    pub busy: Vec<String>,
    /// Interrupted drops finished.
    pub dropped: Vec<String>,
}

/// Repairs what `check` found that can be repaired; see the module comment.
pub fn repair(lake: &Lake) -> Result<Repaired> {
    let found = check(lake)?;
    let mut out = Repaired::default();
    for run in &found.half_dropped {
        lake.drop_run(run)?;
        out.dropped.push(run.clone());
    }
    for run in lake.runs()? {
        let lock = match lake.lock_writer(&run, "lake check --repair") {
            Ok(l) => l,
            Err(crate::Error::Usage(_)) => {
                out.busy.push(run);
                continue;
            }
            Err(e) => return Err(e),
        };
        out.removed.extend(lake.sweep(&run, &lock)?);
        let damaged: BTreeSet<&str> = found.damaged.iter().filter(|d| d.run == run).map(|d| d.batch.as_str()).collect();
        for c in lake.commits(&run)?.iter().filter(|c| damaged.contains(c.batch.as_str())) {
            let bad: Vec<&Damage> = found.damaged.iter().filter(|d| d.run == run && d.batch == c.batch).collect();
            if let Some(log) = bad.iter().find(|d| !d.parquet) {
                for d in &bad {
                    out.unrepaired.push((d.path.clone(), format!("its batch's log {} is damaged", log.path)));
                }
                continue;
            }
            match crate::rebuild::rebuild_batch(lake, &run, c, &lock) {
                Ok(_) => {
                    let now = lake.commits(&run)?;
                    let after = now.iter().find(|n| n.batch == c.batch);
                    for d in &bad {
                        let identical = after
                            .and_then(|a| a.files.iter().find(|f| f.path == d.path))
                            .is_some_and(|f| c.files.iter().any(|g| g == f));
                        out.rebuilt.push((d.path.clone(), identical));
                    }
                }
                Err(e) => {
                    for d in &bad {
                        out.unrepaired.push((d.path.clone(), e.to_string()));
                    }
                }
            }
        }
    }
    // Table partitions of no run (left by a drop of an older build, or by
    // hand): nothing reads them.
    let known: BTreeSet<String> = lake.runs()?.into_iter().collect();
    for k in EventKind::ALL {
        let d = lake.tables_root().join(k.table());
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        let mut parts: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        parts.sort();
        for part in parts {
            let name = part.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let Some(run) = name.strip_prefix("run=") else { continue };
            if known.contains(run) || lake.drop_dir(run).exists() || lake.active_writer(run).is_some() || !part.is_dir()
            {
                continue;
            }
            let files = files_under(&part)?;
            std::fs::remove_dir_all(&part).map_err(|err| crate::Error::Io { path: part.clone(), err })?;
            out.removed.extend(files);
        }
    }
    for (p, pid) in lake.temporary_manifests()? {
        if !(Holder { pid, what: String::new() }).alive() {
            std::fs::remove_file(&p).map_err(|err| crate::Error::Io { path: p.clone(), err })?;
            out.removed.push(p);
        }
    }
    out.removed.sort();
    Ok(out)
}

/// The tasks whose slots of the deterministic clock a log's events fill.
fn tasks_of(events: &[(u64, magma_schemas::events::Event)]) -> std::collections::BTreeSet<u32> {
    use magma_schemas::events::{LOG_EPOCH_NS, TASK_SLOT_NS};
    events.iter().filter_map(|(t, _)| t.checked_sub(LOG_EPOCH_NS).map(|d| (d / TASK_SLOT_NS) as u32)).collect()
}
