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

fn io(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io { path: p.to_path_buf(), message: e.to_string() }
}

/// The `path:` globs of the card's front matter (the Hub's `data_files`).
fn card_globs(card: &str) -> Vec<String> {
    let Some(rest) = card.strip_prefix("---\n") else { return vec![] };
    let front = rest.split("\n---").next().unwrap_or("");
    front
        .lines()
        .filter_map(|l| l.trim().trim_start_matches("- ").strip_prefix("path:"))
        .map(|p| p.trim().trim_matches('"').to_string())
        .collect()
}

/// `name` against a glob with `*` wildcards (the Hub's `data_files`).
fn glob_matches(glob: &str, name: &str) -> bool {
    let parts: Vec<&str> = glob.split('*').collect();
    if parts.len() == 1 {
        return glob == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || name.len() < first.len() + last.len() || !name.ends_with(last) {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for p in &parts[1..parts.len() - 1] {
        match rest.find(p) {
            Some(i) => rest = &rest[i + p.len()..],
            None => return false,
        }
    }
    true
}

/// Every file under `dir`, relative to it, sorted.
fn files_under(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).map_err(|e| io(&d, e))? {
            let p = e.map_err(|e| io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if let Ok(rel) = p.strip_prefix(dir) {
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Rows per chunk of a shard: the unit the rows are checked in, so memory
/// holds a chunk's rows (prompts included), not the dataset's.
const CHUNK_ROWS: usize = 2048;

fn objects(path: &Path, values: Vec<Value>, first: usize) -> Result<Vec<serde_json::Map<String, Value>>> {
    values
        .into_iter()
        .enumerate()
        .map(|(i, v)| match v {
            Value::Object(m) => Ok(m),
            _ => Err(io(path, format!("row {} is not an object", first + i))),
        })
        .collect()
}

/// The rows of one shard as JSON objects (column names as keys), in chunks
/// of `CHUNK_ROWS`, handed to `f` in order; only `columns` when given.
fn scan_shard(
    path: &Path,
    columns: Option<&[&str]>,
    f: &mut dyn FnMut(Vec<serde_json::Map<String, Value>>) -> Result<()>,
) -> Result<()> {
    let name = path.to_string_lossy();
    if name.ends_with(".parquet") {
        let file = fs::File::open(path).map_err(|e| io(path, e))?;
        let mut b = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| io(path, e))?;
        if let Some(cols) = columns {
            let roots: Vec<usize> = b
                .schema()
                .fields()
                .iter()
                .enumerate()
                .filter(|(_, f)| cols.contains(&f.name().as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = parquet::arrow::ProjectionMask::roots(b.parquet_schema(), roots);
            b = b.with_projection(mask);
        }
        let mut done = 0;
        for batch in b.with_batch_size(CHUNK_ROWS).build().map_err(|e| io(path, e))? {
            let batch = batch.map_err(|e| io(path, e))?;
            let mut buf = Vec::new();
            let mut w = arrow::json::WriterBuilder::new()
                .with_explicit_nulls(true)
                .build::<_, arrow::json::writer::JsonArray>(&mut buf);
            w.write(&batch).map_err(|e| io(path, e))?;
            w.finish().map_err(|e| io(path, e))?;
            let values: Vec<Value> =
                if buf.is_empty() { vec![] } else { serde_json::from_slice(&buf).map_err(|e| io(path, e))? };
            let n = values.len();
            f(objects(path, values, done)?)?;
            done += n;
        }
        Ok(())
    } else if name.ends_with(".jsonl.zst") || name.ends_with(".jsonl") {
        use std::io::BufRead;
        let file = fs::File::open(path).map_err(|e| io(path, e))?;
        let reader: Box<dyn BufRead> = if name.ends_with(".zst") {
            Box::new(std::io::BufReader::new(zstd::Decoder::new(file).map_err(|e| io(path, e))?))
        } else {
            Box::new(std::io::BufReader::new(file))
        };
        let (mut chunk, mut done) = (Vec::new(), 0);
        for (i, line) in reader.lines().enumerate() {
            let line = line.map_err(|e| io(path, e))?;
            if line.trim().is_empty() {
                continue;
            }
            let mut v: Value = serde_json::from_str(&line).map_err(|e| io(path, format!("line {}: {e}", i + 1)))?;
            if let (Some(cols), Value::Object(m)) = (columns, &mut v) {
                m.retain(|k, _| cols.contains(&k.as_str()));
            }
            chunk.push(v);
            if chunk.len() == CHUNK_ROWS {
                let n = chunk.len();
                f(objects(path, std::mem::take(&mut chunk), done)?)?;
                done += n;
            }
        }
        if !chunk.is_empty() {
            f(objects(path, chunk, done)?)?;
        }
        Ok(())
    } else {
        Err(Error::Usage(format!("{}: not a Parquet or JSON lines shard", path.display())))
    }
}

/// `train-00001-of-00004.parquet` -> (1, 4).
fn shard_numbers(name: &str) -> Option<(u32, u32)> {
    let stem = name.strip_prefix("data/train-")?;
    let (i, rest) = stem.split_once("-of-")?;
    let n = rest.split('.').next()?;
    Some((i.parse().ok()?, n.parse().ok()?))
}

/// A message with its tool-call arguments in canonical form, so that key
/// order is not a difference.
fn canonical_message(mut m: ChatMessage) -> ChatMessage {
    for c in &mut m.tool_calls {
        if let Ok(v) = serde_json::from_str::<Value>(&c.function.arguments) {
            c.function.arguments = canonical_json(&v);
        }
    }
    m
}

fn messages_of(v: Option<&Value>, what: &str) -> std::result::Result<Vec<ChatMessage>, String> {
    let v = v.ok_or_else(|| format!("the row has no `{what}`"))?;
    let list: Vec<ChatMessage> =
        serde_json::from_value(v.clone()).map_err(|e| format!("`{what}` is not a list of chat messages: {e}"))?;
    Ok(list.into_iter().map(canonical_message).collect())
}

/// Where two chats first differ, in words.
fn chat_difference(got: &[ChatMessage], want: &[ChatMessage]) -> Option<String> {
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let field = if g.role != w.role {
            "role"
        } else if g.content != w.content {
            "content"
        } else if g.tool_calls != w.tool_calls {
            "tool_calls"
        } else if g.tool_call_id != w.tool_call_id {
            "tool_call_id"
        } else {
            continue;
        };
        return Some(format!("message {i} ({}): {field} differs", w.role));
    }
    (got.len() != want.len()).then(|| format!("{} messages, the lake's chat has {}", got.len(), want.len()))
}

/// One task's log, indexed for the checks.
struct Task {
    log: TaskLog,
    started: TaskStarted,
    calls: BTreeMap<u64, ModelCall>,
    interventions: BTreeMap<u64, Intervention>,
    /// (intervention, position) -> a later step of an autotraj repair
    repairs: BTreeMap<(u64, u32), RepairStep>,
    /// chat message id -> message
    messages: BTreeMap<u64, ChatMessage>,
}

fn load_task(lake: &Lake, run: &str, task: u32) -> std::result::Result<Task, String> {
    let (path, events) = task_events(lake, run, task).map_err(|e| e.to_string())?;
    let mut started = None;
    let (mut calls, mut interventions, mut messages) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
    let mut repairs = BTreeMap::new();
    for (_, e) in &events {
        match e {
            Event::TaskStarted(t) if t.task == task => started = Some(t.clone()),
            Event::ModelCall(m) if m.task == task => {
                calls.insert(m.call, m.clone());
            }
            Event::Intervention(i) if i.task == task => {
                interventions.insert(i.intervention, i.clone());
            }
            Event::RepairStep(r) if r.task == task => {
                repairs.insert((r.intervention, r.position), r.clone());
            }
            Event::ChatMessage(m) if m.task == task => {
                messages.insert(m.message, m.chat.clone());
            }
            _ => {}
        }
    }
    let started = started.ok_or_else(|| format!("task {task} has no task_started event"))?;
    let log = TaskLog::from_events(&path, task, events).map_err(|e| e.to_string())?;
    Ok(Task { log, started, calls, interventions, repairs, messages })
}

/// (rollouts, successes, succ) of each edge (run, node, child) the rows name.
type Success = BTreeMap<(String, i64, i64), (Option<i64>, Option<i64>, Option<f64>)>;

fn subtree_success(session: &LakeSession, edges: &BTreeSet<(String, i64, i64)>) -> Result<Success> {
    if edges.is_empty() {
        return Ok(BTreeMap::new());
    }
    let schema = Arc::new(Schema::new(vec![
        Field::new("run", DataType::Utf8, false),
        Field::new("node", DataType::Int64, false),
        Field::new("child", DataType::Int64, false),
    ]));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(StringArray::from_iter_values(edges.iter().map(|e| e.0.as_str()))),
            Arc::new(Int64Array::from_iter_values(edges.iter().map(|e| e.1))),
            Arc::new(Int64Array::from_iter_values(edges.iter().map(|e| e.2))),
        ],
    )
    .map_err(|e| Error::Internal(format!("the rows' edges: {e}")))?;
    // A session-local table of the rows' edges, joined to the view, so the
    // view is computed for the runs the dataset names only.
    let name = "export_verify_edges";
    session.context().register_table(name, Arc::new(MemTable::try_new(schema, vec![vec![batch]])?))?;
    let runs: BTreeSet<&str> = edges.iter().map(|e| e.0.as_str()).collect();
    let runs: Vec<String> = runs.into_iter().map(sql_literal).collect();
    let found = rows(
        session,
        &format!(
            "SELECT s.run, s.node, s.child, s.rollouts, s.successes, s.succ FROM subtree_success s
             JOIN {name} e ON e.run = s.run AND e.node = s.node AND e.child = s.child
             WHERE s.run IN ({})",
            runs.join(", ")
        ),
    );
    session.context().deregister_table(name)?;
    let mut out = BTreeMap::new();
    for r in found? {
        let key = |k: &str| r.get(k).and_then(Value::as_i64);
        let (Some(run), Some(node), Some(child)) = (r.get("run").and_then(Value::as_str), key("node"), key("child"))
        else {
            continue;
        };
        out.insert(
            (run.to_string(), node, child),
            (key("rollouts"), key("successes"), r.get("succ").and_then(Value::as_f64)),
        );
    }
    Ok(out)
}

/// A cell as the report shows it: its value, or NULL.
fn shown<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "NULL".to_string(), |v| v.to_string())
}

/// The checks of one row against its task; the failures in `ROW_CHECKS` order.
fn check_row(row: &Row, run: &str, task: &Task, replay: &mut TaskReplay, success: &Success) -> Vec<Failure> {
    let mut out = Vec::new();
    let mut lineage = |detail: String| out.push(row.fail("lineage", detail));
    let Some(node_id) = row.int("node") else {
        lineage("the row has no `node`".into());
        return out;
    };
    let log = &task.log;
    let Some(node) = u64::try_from(node_id).ok().and_then(|n| log.nodes.get(&n)) else {
        lineage(format!("run {run:?} has no node {node_id}"));
        return out;
    };
    if row.int("task") != Some(node.task as i64) {
        lineage(format!("task {}, but node {node_id} is of task {}", shown(row.int("task")), node.task));
    }
    if row.int("stage") != Some(node.stage as i64) {
        lineage(format!("stage {}, but node {node_id} is in stage {}", shown(row.int("stage")), node.stage));
    }
    for (k, want) in [("scenario", &task.started.scenario), ("block", &task.started.block)] {
        if row.text(k) != Some(want.as_str()) {
            lineage(format!("{k} {}, but task {} is {want}", shown(row.text(k)), node.task));
        }
    }
    let source = row.text("source").unwrap_or_default();
    let origin = row.text("origin").unwrap_or_default();
    let child = row.int("child");
    let edge = match child {
        Some(c) => match u64::try_from(c).ok().and_then(|c| log.transitions.get(&c)) {
            Some(t) if t.node == node.node => {
                let o = log.nodes.get(&t.child).map(|n| n.origin.name());
                if o != Some(origin) {
                    lineage(format!("origin {origin:?}, but child {c} is a {}", o.unwrap_or("missing node")));
                }
                if row.int("action_call") != t.model_call.map(|c| c as i64) {
                    lineage(format!(
                        "action_call {}, but the transition to {c} was produced by call {}",
                        shown(row.int("action_call")),
                        shown(t.model_call)
                    ));
                }
                Some(t)
            }
            _ => {
                lineage(format!("run {run:?} has no transition {node_id} -> {c}"));
                None
            }
        },
        None => {
            if row.int("action_call").is_some() {
                lineage(format!("action_call {} on a row with no child", shown(row.int("action_call"))));
            }
            None
        }
    };
    if !matches!(source, "validated" | "label") {
        lineage(format!("source {source:?} is neither validated nor label"));
    }
    if source == "validated" && child.is_none() {
        lineage("a validated row without a child".into());
    }
    // A label names its intervention; an unexecuted one is its candidate,
    // or a later step of its repair (whose prompt goes on from the node's
    // with the repaired turns before it).
    let mut label_action = None;
    let mut repair: Option<&RepairStep> = None;
    let position = row.int("repair_position");
    match row.int("intervention") {
        Some(i) => match u64::try_from(i).ok().and_then(|i| task.interventions.get(&i)) {
            None => lineage(format!("run {run:?} has no intervention {i}")),
            Some(iv) if child.is_none() && (origin == "repair" || position.is_some()) => {
                let step = position
                    .and_then(|p| u32::try_from(p).ok())
                    .and_then(|p| task.repairs.get(&(iv.intervention, p)))
                    .filter(|r| r.node == node.node);
                match step {
                    Some(r) if origin == "repair" => {
                        label_action = Some(&r.action);
                        repair = Some(r);
                    }
                    Some(_) => lineage(format!("origin {origin:?} on a repair step")),
                    None => {
                        lineage(format!("intervention {i} has no repair step {} from node {node_id}", shown(position)))
                    }
                }
            }
            Some(iv) if child.is_none() => {
                let kind = match origin {
                    "coach_correction" => Some(CandidateKind::Correction),
                    "coach_recovery" => Some(CandidateKind::Recovery),
                    _ => None,
                };
                match iv.candidates.iter().find(|c| Some(c.kind) == kind && c.node == node.node && c.child.is_none()) {
                    Some(c) => label_action = Some(&c.action),
                    None => lineage(format!("intervention {i} has no unexecuted {origin} candidate at node {node_id}")),
                }
            }
            Some(iv) if iv.stage != node.stage => {
                lineage(format!("intervention {i} is of stage {}, the row of stage {}", iv.stage, node.stage))
            }
            Some(_) => {}
        },
        None if child.is_none() => lineage("a row with neither a child nor an intervention".into()),
        None => {}
    }
    // The prompt's call: the first policy (or expert) call in the state
    // that names a chat; none where the state was never sampled.
    let first_call = task
        .calls
        .values()
        .find(|m| m.node == node.node && matches!(m.role, Role::Policy | Role::Expert) && !m.messages.is_empty());
    // What that call left out to fit the model's window: the prompt is the
    // chat as sent.
    let mut unsent = None;
    let shortening = first_call.map(|m| Shortening::of_request(&m.request)).transpose().unwrap_or_else(|e| {
        unsent = Some(format!("call {}: {e}", shown(first_call.map(|m| m.call))));
        None
    });
    let shortening = shortening.unwrap_or_default();
    let sent = |chat: Vec<ChatMessage>| shortening.apply(&chat).map_err(|e| format!("the logged shortening: {e}"));
    let logged_prompt = match (row.int("prompt_call"), first_call) {
        (Some(c), Some(m)) if c == m.call as i64 => {
            let chat: Option<Vec<ChatMessage>> =
                m.messages.iter().map(|id| task.messages.get(id).cloned().map(canonical_message)).collect();
            if chat.is_none() {
                lineage(format!("call {c} names a chat message the lake does not hold"));
            }
            chat.map(sent).transpose().unwrap_or_else(|e| {
                unsent = Some(e);
                None
            })
        }
        (got, m) => {
            if got.is_some() || m.is_some() {
                lineage(format!(
                    "prompt_call {}, but the first policy call in state {node_id} is {}",
                    shown(got),
                    shown(m.map(|m| m.call))
                ));
            }
            None
        }
    };

    if let Some(e) = unsent {
        out.push(row.fail("prompt", e));
        return out;
    }

    // The prompt: the chat replay rebuilds for the node.
    let state = match replay.state(node.node) {
        Ok(s) => s,
        Err(e) => {
            out.push(row.fail("replay", e.to_string()));
            return out;
        }
    };
    let mut history: Vec<ChatMessage> = state.history.iter().cloned().map(canonical_message).collect();
    if row.int("prompt_call").is_some() {
        history = match sent(history) {
            Ok(h) => h,
            Err(e) => {
                out.push(row.fail("prompt", format!("{e} (the chat replayed at node {node_id})")));
                return out;
            }
        };
    }
    let logged_prompt = logged_prompt.map(|mut l| {
        l.extend(repair.iter().flat_map(|r| r.prompt.iter().cloned().map(canonical_message)));
        l
    });
    history.extend(repair.iter().flat_map(|r| r.prompt.iter().cloned().map(canonical_message)));
    match messages_of(row.v.get("prompt"), "prompt") {
        Err(e) => out.push(row.fail("prompt", e)),
        Ok(prompt) => {
            if let Some(d) = chat_difference(&prompt, &history) {
                out.push(row.fail("prompt", format!("{d} from the chat replayed at node {node_id}")));
            } else if let Some(d) = logged_prompt.as_ref().and_then(|l| chat_difference(&prompt, l)) {
                out.push(
                    row.fail("prompt", format!("{d} from the chat call {} logged", shown(row.int("prompt_call")))),
                );
            }
        }
    }

    let tools: Option<Value> = row.text("tools").and_then(|t| serde_json::from_str(t).ok());
    if tools.as_ref() != Some(&task.started.tools) {
        out.push(row.fail("tools", format!("not the tools task {} logged", node.task)));
    }

    // The completion: the assistant turn replay appends on the edge, or
    // the label's action as the policy's turn.
    let want = match (edge, label_action) {
        (Some(t), _) => match replay.state(t.child) {
            Ok(s) => s.history.get(state.history.len()).cloned().map(canonical_message),
            Err(e) => {
                out.push(row.fail("replay", e.to_string()));
                return out;
            }
        },
        (None, Some(a)) => {
            let depth = node.depth + repair.map_or(0, |r| r.position);
            Some(action_message(a, &render_raw(a), &format!("call_{depth}")))
        }
        (None, None) => None,
    };
    match (messages_of(row.v.get("completion"), "completion"), want) {
        (Err(e), _) => out.push(row.fail("completion", e)),
        (Ok(got), Some(want)) => {
            if let Some(d) = chat_difference(&got, std::slice::from_ref(&want)) {
                out.push(row.fail("completion", format!("{d} from the logged action")));
            }
        }
        (Ok(_), None) => {}
    }

    // Every state on the path replays to its logged hash.
    let end = edge.map_or(node.node, |t| t.child);
    match replay.state(end).map(|s| s.path_mismatch) {
        Ok(Some(bad)) => {
            out.push(row.fail("replay", format!("node {bad} on the path does not replay to its logged hash")))
        }
        Ok(None) => {}
        Err(e) => out.push(row.fail("replay", e.to_string())),
    }

    let got = (row.int("rollouts"), row.int("successes"), row.v.get("succ").and_then(Value::as_f64));
    let want = match child {
        Some(c) if source == "validated" => match success.get(&(run.to_string(), node_id, c)) {
            Some(s) => Some(*s),
            None => {
                out.push(row.fail("success", format!("subtree_success has no row for {node_id} -> {c}")));
                return out;
            }
        },
        _ => None,
    };
    let want = want.unwrap_or((None, None, None));
    if got.0 != want.0 || got.1 != want.1 || got.2.map(f64::to_bits) != want.2.map(f64::to_bits) {
        out.push(row.fail(
            "success",
            format!(
                "rollouts {}, successes {}, succ {}; subtree_success says {}, {}, {}",
                shown(got.0),
                shown(got.1),
                shown(got.2),
                shown(want.0),
                shown(want.1),
                shown(want.2)
            ),
        ));
    }
    out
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
