//! `magma export verify`: every row of an exported SFT dataset traced back
//! to the lake. The dataset is read as the Hub reads it: the card's
//! `data_files` glob, each shard decoded with arrow/parquet (or as zstd JSON
//! lines) by column name. Nothing of the exporter is reused; each row is
//! checked against the lake itself, its log replayed:
//!
//! - `lineage`: the run, task and node exist, the row's stage, scenario and
//!   block are the node's and task's, `child` is a logged transition out of
//!   `node` whose child has the row's `origin`, a label names an
//!   intervention whose candidate it is, `prompt_call` is the first policy
//!   call in that state (NULL if none) and `action_call` the call that
//!   produced the transition;
//! - `prompt`: the messages equal the chat replay rebuilds for the node,
//!   and the chat the `prompt_call` logged, each with what that call left
//!   out to fit the model's window left out (`request.context.shortening`);
//! - `tools`: the task's logged tools;
//! - `completion`: one assistant message, the replayed turn of the logged
//!   action on the edge `node -> child` (a label: its candidate's action);
//! - `replay`: every state from the root to the child (or the node)
//!   replays to its logged hash;
//! - `success`: `rollouts`, `successes` and `succ` equal the edge's row of
//!   the `subtree_success` view (NULL for a label);
//! - `card`: the dataset card's glob names exactly the shards, in the Hub
//!   layout, and its row and shard counts and per (scenario, origin,
//!   source) table equal the rows'.
//!
//! Two passes over the shards keep memory to a chunk of rows: the first
//! reads the light columns (the edges, whose `subtree_success` rows one
//! query fetches, and the card's counts), the second checks the rows chunk
//! by chunk, each chunk's tasks in parallel (a task's log read once per
//! chunk). The result names the first bad row (in shard order) and the
//! first check it failed.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use datafusion::datasource::MemTable;
use magma_lake::Lake;
use magma_lake::lake_replay::{TaskLog, TaskReplay, task_events};
use magma_schemas::canonical_json;
use magma_schemas::chat::{ChatMessage, action_message, render_raw};
use magma_schemas::context::Shortening;
use magma_schemas::events::{CandidateKind, Event, Intervention, ModelCall, RepairStep, Role, TaskStarted, task_of_id};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;
use serde_json::Value;

use crate::LakeSession;
use crate::error::{Error, Result};
use crate::metrics::rows;
use crate::session::sql_literal;

mod dataset;
mod row;

use dataset::*;
use row::*;

/// The per-row checks, in the order a row is checked and reported.
pub const ROW_CHECKS: [&str; 6] = ["lineage", "prompt", "tools", "completion", "replay", "success"];

/// One failed check.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failure {
    /// The row's index over all shards (in shard order), from 0.
    pub row: usize,
    /// The shard (relative to the dataset) and the row's index in it.
    pub shard: String,
    pub shard_row: usize,
    pub node: Option<i64>,
    pub check: &'static str,
    pub detail: String,
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let node = self.node.map_or(String::new(), |n| format!(", node {n}"));
        write!(
            f,
            "row {} ({} row {}{node}) fails {}: {}",
            self.row, self.shard, self.shard_row, self.check, self.detail
        )
    }
}

/// What `export verify` found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Verification {
    pub shards: Vec<String>,
    pub rows: usize,
    /// Rows with at least one failed check.
    pub rows_failed: usize,
    /// Failed rows per check, in `ROW_CHECKS` order.
    pub failed_by_check: Vec<(&'static str, usize)>,
    /// The first failed check of the first bad row.
    pub first: Option<Failure>,
    /// What is wrong with the dataset card, if anything.
    pub card: Option<String>,
}

impl Verification {
    pub fn ok(&self) -> bool {
        self.rows_failed == 0 && self.card.is_none()
    }

    /// The one summary line.
    pub fn summary(&self) -> String {
        let per: Vec<String> = self.failed_by_check.iter().map(|(c, n)| format!("{c} {n}")).collect();
        format!(
            "{} rows verified in {} shard(s), {} failed (failures by check: {}); card {}",
            self.rows,
            self.shards.len(),
            self.rows_failed,
            per.join(", "),
            if self.card.is_none() { "ok" } else { "FAILED" }
        )
    }
}

/// A dataset row as read from its shard, with where it came from.
struct Row {
    index: usize,
    shard: String,
    shard_row: usize,
    v: serde_json::Map<String, Value>,
}

impl Row {
    fn int(&self, k: &str) -> Option<i64> {
        self.v.get(k).and_then(Value::as_i64)
    }
    fn text(&self, k: &str) -> Option<&str> {
        self.v.get(k).and_then(Value::as_str)
    }
    fn fail(&self, check: &'static str, detail: impl Into<String>) -> Failure {
        Failure {
            row: self.index,
            shard: self.shard.clone(),
            shard_row: self.shard_row,
            node: self.int("node"),
            check,
            detail: detail.into(),
        }
    }
}

/// What is wrong with the card, given the shards and the rows.
fn check_card(
    card: Option<&str>,
    globs: &[String],
    shards: &[String],
    all: &[String],
    rows: usize,
    counted: &BTreeMap<(String, String, String), usize>,
) -> Option<String> {
    let Some(card) = card else { return Some("the dataset has no README.md".into()) };
    if globs.is_empty() {
        return Some("the card names no data_files".into());
    }
    let layout: Vec<Option<(u32, u32)>> = shards.iter().map(|s| shard_numbers(s)).collect();
    for (i, (s, l)) in shards.iter().zip(&layout).enumerate() {
        if *l != Some((i as u32, shards.len() as u32)) {
            return Some(format!("shard {s} is not train-{i:05}-of-{:05} (the Hub layout)", shards.len()));
        }
    }
    if let Some(stray) = all.iter().find(|f| f.starts_with("data/train-") && !shards.contains(f)) {
        return Some(format!("{stray} is a shard the card's data_files do not name"));
    }
    let claimed = card.lines().find_map(|l| {
        let (n, rest) = l.split_once(" rows in ")?;
        let k = rest.strip_suffix(" shard(s).")?;
        Some((n.trim().parse::<usize>().ok()?, k.trim().parse::<usize>().ok()?))
    });
    match claimed {
        None => return Some("the card states no \"N rows in K shard(s).\"".into()),
        Some((n, _)) if n != rows => {
            return Some(format!("the card counts {n} rows, the shards hold {rows}"));
        }
        Some((_, k)) if k != shards.len() => {
            return Some(format!("the card counts {k} shard(s), the dataset has {}", shards.len()));
        }
        Some(_) => {}
    }
    let mut table: BTreeMap<(String, String, String), usize> = BTreeMap::new();
    let mut in_table = false;
    for l in card.lines() {
        let cells: Vec<&str> = l.trim().trim_matches('|').split('|').map(str::trim).collect();
        if cells == ["scenario", "origin", "source", "rows"] {
            in_table = true;
            continue;
        }
        if !in_table {
            continue;
        }
        if !l.starts_with('|') {
            break;
        }
        if cells.len() != 4 || cells[0].starts_with("---") {
            continue;
        }
        let Ok(n) = cells[3].parse::<usize>() else { return Some(format!("card row {l:?} has no count")) };
        table.insert((cells[0].into(), cells[1].into(), cells[2].into()), n);
    }
    let keys: BTreeSet<&(String, String, String)> = table.keys().chain(counted.keys()).collect();
    for k in keys {
        let (c, d) = (table.get(k).copied().unwrap_or(0), counted.get(k).copied().unwrap_or(0));
        if c != d {
            return Some(format!("the card counts {c} rows of ({}, {}, {}), the shards hold {d}", k.0, k.1, k.2));
        }
    }
    None
}

/// Verifies the dataset at `dataset` against the session's lake.
pub fn verify_export(session: &LakeSession, dataset: &Path) -> Result<Verification> {
    if !dataset.is_dir() {
        return Err(Error::Usage(format!("no dataset at {}", dataset.display())));
    }
    let card_path = dataset.join("README.md");
    let card = fs::read_to_string(&card_path).ok();
    let all = files_under(dataset)?;
    let mut globs = card.as_deref().map(card_globs).unwrap_or_default();
    let card_globs_given = !globs.is_empty();
    if globs.is_empty() {
        // The Hub's default when a card names no files.
        globs = vec!["data/train-*".into()];
    }
    let shards: Vec<String> = all.iter().filter(|f| globs.iter().any(|g| glob_matches(g, f))).cloned().collect();
    if shards.is_empty() {
        return Err(Error::Usage(format!("{}: no shard matches {}", dataset.display(), globs.join(", "))));
    }
    // Pass 1, light columns only: the edges whose subtree success the
    // rows state (one query for all of them) and the card's counts.
    let mut rows = 0usize;
    let mut edges: BTreeSet<(String, i64, i64)> = BTreeSet::new();
    let mut counted: BTreeMap<(String, String, String), usize> = BTreeMap::new();
    for s in &shards {
        let light = ["run", "node", "child", "scenario", "origin", "source"];
        scan_shard(&dataset.join(s), Some(&light), &mut |chunk| {
            for r in chunk {
                rows += 1;
                let text = |k: &str| r.get(k).and_then(Value::as_str).unwrap_or_default().to_string();
                *counted.entry((text("scenario"), text("origin"), text("source"))).or_default() += 1;
                let int = |k: &str| r.get(k).and_then(Value::as_i64);
                if let (Some(run), Some(node), Some(child)) =
                    (r.get("run").and_then(Value::as_str), int("node"), int("child"))
                {
                    edges.insert((run.to_string(), node, child));
                }
            }
            Ok(())
        })?;
    }
    let success = subtree_success(session, &edges)?;
    drop(edges);

    // Pass 2, chunk by chunk: every check of every row. Rows come in shard
    // order, so the first chunk with a failure holds the first bad row.
    let mut v = Verification { shards: shards.clone(), rows, ..Verification::default() };
    let mut by_check = [0usize; ROW_CHECKS.len()];
    let mut index = 0usize;
    for s in &shards {
        let mut shard_row = 0usize;
        scan_shard(&dataset.join(s), None, &mut |chunk| {
            let rows: Vec<Row> = chunk
                .into_iter()
                .enumerate()
                .map(|(i, v)| Row { index: index + i, shard: s.clone(), shard_row: shard_row + i, v })
                .collect();
            index += rows.len();
            shard_row += rows.len();
            let mut failures = check_rows(session, &rows, &success);
            failures.sort_by_key(|f| (f.row, ROW_CHECKS.iter().position(|c| *c == f.check)));
            let mut last = None;
            for f in &failures {
                let c = ROW_CHECKS.iter().position(|c| *c == f.check).expect("a row check");
                if last != Some((f.row, c)) {
                    by_check[c] += 1;
                }
                if last.is_none_or(|(row, _)| row != f.row) {
                    v.rows_failed += 1;
                }
                last = Some((f.row, c));
            }
            if v.first.is_none() {
                v.first = failures.into_iter().next();
            }
            Ok(())
        })?;
    }
    v.failed_by_check = ROW_CHECKS.iter().copied().zip(by_check).collect();
    v.card = check_card(card.as_deref(), if card_globs_given { &globs } else { &[] }, &shards, &all, rows, &counted);
    Ok(v)
}

/// The failures of a chunk of rows, its tasks checked in parallel.
fn check_rows(session: &LakeSession, rows: &[Row], success: &Success) -> Vec<Failure> {
    // Rows by (run, task); a row that names no run or node fails lineage.
    let mut failures: Vec<Failure> = Vec::new();
    let mut by_task: BTreeMap<(String, u32), Vec<&Row>> = BTreeMap::new();
    for r in rows {
        let (Some(run), Some(node)) = (r.text("run"), r.int("node")) else {
            failures.push(r.fail("lineage", "the row names no run or node"));
            continue;
        };
        if !session.lake().has_run(run) {
            failures.push(r.fail("lineage", format!("the lake has no run {run:?}")));
            continue;
        }
        match u64::try_from(node) {
            Ok(n) => by_task.entry((run.to_string(), task_of_id(n))).or_default().push(r),
            Err(_) => failures.push(r.fail("lineage", format!("{node} is not a node id"))),
        }
    }
    let groups: Vec<((String, u32), Vec<&Row>)> = by_task.into_iter().collect();
    let lake = session.lake();
    let found: Vec<Vec<Failure>> = groups
        .par_iter()
        .map(|((run, t), rs)| match load_task(lake, run, *t) {
            Err(e) => rs.iter().map(|r| r.fail("lineage", e.clone())).collect(),
            Ok(task) => {
                let mut replay = TaskReplay::new(&task.log, run).checking_path();
                rs.iter().flat_map(|r| check_row(r, run, &task, &mut replay, success)).collect()
            }
        })
        .collect();
    failures.extend(found.into_iter().flatten());
    failures
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs_match_as_the_hub_data_files_do() {
        let check = |glob: &str, name: &str, want: bool| assert_eq!(glob_matches(glob, name), want, "{glob} {name}");
        check("data/train-*.parquet", "data/train-00000-of-00002.parquet", true);
        check("data/train-*.parquet", "data/train-00000-of-00002.jsonl.zst", false);
        check("data/train-*.jsonl.zst", "data/train-00001-of-00002.jsonl.zst", true);
        check("data/train-*", "README.md", false);
        check("data/*-of-*.parquet", "data/train-00000-of-00001.parquet", true);
    }

    #[test]
    fn the_card_front_matter_names_its_files() {
        let card = "---\nconfigs:\n- config_name: default\n  data_files:\n  - split: train\n    path: data/train-*.parquet\ntags:\n- x\n---\n\n# t\npath: not/this\n";
        assert_eq!(card_globs(card), vec!["data/train-*.parquet".to_string()]);
        assert_eq!(shard_numbers("data/train-00003-of-00010.parquet"), Some((3, 10)));
        assert_eq!(shard_numbers("data/other.parquet"), None);
    }
}
