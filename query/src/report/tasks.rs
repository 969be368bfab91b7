//! The report's per-task data: the task list (from SQL over the views and
//! tables) and one file per task with its rollout tree, read from the log
//! (`lake_replay`), every node replayed once in one walk of the tree, and
//! each edge's subtree success and selection from the views.

// Its hash maps are only looked up, never iterated: no order reaches the page.
#![allow(clippy::disallowed_types)]

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use magma_lake::lake_replay::{TaskLog, Visit, history_line, state_text_head, state_text_tail, walk};
use magma_schemas::Action;
use magma_schemas::events::{Event, ModelCall, Transition};
use serde_json::{Value, json};

use super::columns::{floats, ints, strings};
use super::run_filter;
use crate::LakeSession;
use crate::error::{Error, Result};

/// An edge's subtree success (the `subtree_success` row of its pooled
/// action).
#[derive(Clone, Copy, Debug)]
struct EdgeStats {
    succ: Option<f64>,
    rollouts: i64,
    successes: i64,
}

/// What the views say about each edge and state of the chosen runs, by
/// (run index, id).
#[derive(Default)]
pub struct Lookups {
    edges: HashMap<(usize, u64), EdgeStats>,
    /// child -> `selected.source` of the selection it is
    selected: HashMap<(usize, u64), String>,
    /// (run, task) -> unexecuted labels: (node, origin, action, intervention)
    labels: HashMap<(usize, u32), Vec<Value>>,
}

fn id(v: Option<i64>) -> u64 {
    v.unwrap_or(0) as u64
}

/// Reads the per-edge subtree success and the selections of `runs`.
pub fn lookups(session: &LakeSession, runs: &[String]) -> Result<Lookups> {
    let filter = run_filter("run", runs);
    let index: HashMap<&str, usize> = runs.iter().enumerate().map(|(i, r)| (r.as_str(), i)).collect();
    let mut out = Lookups::default();
    // A `subtree_success` row stands for every transition of its pooled
    // action (same parent, same `action_digest`); its `child` is the
    // smallest of them. Each transition finds its row through that
    // representative, so the pooling is the view's, not redone here.
    let edges = format!(
        "SELECT t.run, t.child, s.succ, s.rollouts, s.successes
         FROM subtree_success s
         JOIN transitions rep ON rep.run = s.run AND rep.child = s.child
         JOIN transitions t ON t.run = rep.run AND t.node = rep.node AND t.action_digest = rep.action_digest
         {}",
        run_filter("s.run", runs)
    );
    let selected =
        format!("SELECT run, task, node, child, origin, source, intervention, label_action FROM selected {filter}");
    let mut results = session.query_all(&[edges, selected]).into_iter();
    let (_, batches) = results.next().expect("two results")?;
    for b in &batches {
        let (run, child, succ, rollouts, successes) =
            (strings(b, "run")?, ints(b, "child")?, floats(b, "succ")?, ints(b, "rollouts")?, ints(b, "successes")?);
        for i in 0..b.num_rows() {
            let Some(&r) = run[i].as_deref().and_then(|r| index.get(r)) else { continue };
            let stats =
                EdgeStats { succ: succ[i], rollouts: rollouts[i].unwrap_or(0), successes: successes[i].unwrap_or(0) };
            out.edges.insert((r, id(child[i])), stats);
        }
    }
    let (_, batches) = results.next().expect("two results")?;
    for b in &batches {
        let (run, task, node, child, origin, source, intervention, action) = (
            strings(b, "run")?,
            ints(b, "task")?,
            ints(b, "node")?,
            ints(b, "child")?,
            strings(b, "origin")?,
            strings(b, "source")?,
            ints(b, "intervention")?,
            strings(b, "label_action")?,
        );
        for i in 0..b.num_rows() {
            let Some(&r) = run[i].as_deref().and_then(|r| index.get(r)) else { continue };
            let source = source[i].clone().unwrap_or_default();
            match child[i] {
                Some(c) => {
                    out.selected.insert((r, c as u64), source);
                }
                None => {
                    // An unexecuted candidate kept as a label: no child to mark.
                    let action = action[i]
                        .as_deref()
                        .and_then(|a| serde_json::from_str::<Action>(a).ok())
                        .map_or_else(|| action[i].clone().unwrap_or_default(), |a| a.render());
                    out.labels.entry((r, task[i].unwrap_or(0) as u32)).or_default().push(json!({
                        "node": id(node[i]).to_string(),
                        "origin": origin[i],
                        "action": action,
                        "intervention": intervention[i].map(|v| v.to_string()),
                    }));
                }
            }
        }
    }
    Ok(out)
}

/// The task list of `runs`, columnar (one array per field, a row per task).
pub fn task_index(session: &LakeSession, runs: &[String]) -> Result<Value> {
    let index: HashMap<&str, usize> = runs.iter().enumerate().map(|(i, r)| (r.as_str(), i)).collect();
    let (filter, tf) = (run_filter("run", runs), run_filter("t.run", runs));
    let sql = format!(
        "SELECT t.run, t.task, t.scenario, t.block, t.seed, t.stages,
                COALESCE(p.reached, 0) AS reached, COALESCE(p.completed, 0) AS completed,
                COALESCE(n.nodes, 0) AS nodes, COALESCE(i.interventions, 0) AS interventions,
                COALESCE(s.positives, 0) AS positives, COALESCE(s.labels, 0) AS labels
         FROM tasks t
         LEFT JOIN (SELECT run, task, SUM(CASE WHEN reached THEN 1 ELSE 0 END) AS reached,
                           SUM(CASE WHEN completed THEN 1 ELSE 0 END) AS completed
                    FROM stage_progress {filter} GROUP BY run, task) p ON p.run = t.run AND p.task = t.task
         LEFT JOIN (SELECT run, task, COUNT(*) AS nodes FROM nodes {filter} GROUP BY run, task) n
                ON n.run = t.run AND n.task = t.task
         LEFT JOIN (SELECT run, task, COUNT(*) AS interventions FROM interventions {filter} GROUP BY run, task) i
                ON i.run = t.run AND i.task = t.task
         LEFT JOIN (SELECT run, task, COUNT(*) AS positives,
                           SUM(CASE WHEN source = 'label' THEN 1 ELSE 0 END) AS labels
                    FROM selected {filter} GROUP BY run, task) s ON s.run = t.run AND s.task = t.task
         {tf}"
    );
    let (_, batches) = session.query(&sql, false)?;
    // (run index, task) -> the row's fields, sorted.
    let mut rows: BTreeMap<(usize, u32), [Value; 10]> = BTreeMap::new();
    for b in &batches {
        let run = strings(b, "run")?;
        let task = ints(b, "task")?;
        let scenario = strings(b, "scenario")?;
        let block = strings(b, "block")?;
        let seed = ints(b, "seed")?;
        let (stages, reached, completed) = (ints(b, "stages")?, ints(b, "reached")?, ints(b, "completed")?);
        let (nodes, interventions) = (ints(b, "nodes")?, ints(b, "interventions")?);
        let (positives, labels) = (ints(b, "positives")?, ints(b, "labels")?);
        for i in 0..b.num_rows() {
            let Some(&r) = run[i].as_deref().and_then(|r| index.get(r)) else { continue };
            rows.insert(
                (r, task[i].unwrap_or(0) as u32),
                [
                    json!(scenario[i]),
                    json!(block[i]),
                    // The table stores the u64 seed's bits as BIGINT.
                    json!(seed[i].map(|s| (s as u64).to_string())),
                    json!(stages[i]),
                    json!(reached[i]),
                    json!(completed[i]),
                    json!(nodes[i]),
                    json!(interventions[i]),
                    json!(positives[i]),
                    json!(labels[i]),
                ],
            );
        }
    }
    const FIELDS: [&str; 10] = [
        "scenario",
        "block",
        "seed",
        "stages",
        "reached",
        "completed",
        "nodes",
        "interventions",
        "positives",
        "labels",
    ];
    let mut columns: Vec<Vec<Value>> = vec![Vec::with_capacity(rows.len()); FIELDS.len()];
    let mut run_col = Vec::with_capacity(rows.len());
    let mut task_col = Vec::with_capacity(rows.len());
    for ((r, t), fields) in rows {
        run_col.push(json!(r));
        task_col.push(json!(t));
        for (c, v) in columns.iter_mut().zip(fields) {
            c.push(v);
        }
    }
    let mut cols = serde_json::Map::new();
    cols.insert("run".into(), Value::Array(run_col));
    cols.insert("task".into(), Value::Array(task_col));
    for (name, c) in FIELDS.iter().zip(columns) {
        cols.insert(name.to_string(), Value::Array(c));
    }
    Ok(json!({ "runs": runs, "columns": cols }))
}

fn edge_json(t: &Transition) -> Value {
    json!({
        "step": t.step,
        "raw": t.raw,
        "action": t.action.render(),
        "feedback": t.feedback,
        "valid": t.valid,
        "failure_class": t.failure_class,
        "closed": t.stage_closed,
        "stage_success": t.stage_success,
        "stage_failure": t.stage_failure,
        "call": t.model_call.map(|c| c.to_string()),
    })
}

/// How much of a model's raw response a node's panel shows.
const RESPONSE_SHOWN_MAX: usize = 8_000;

/// A model call as a node's panel shows it; `raw` is the output of the
/// transition it chose, which the panel shows already (a stand-in's
/// response is exactly that), so an equal response is not stored twice.
fn call_json(c: &ModelCall, raw: Option<&str>) -> Value {
    let mut response = if raw == Some(c.response.as_str()) { String::new() } else { c.response.clone() };
    if response.len() > RESPONSE_SHOWN_MAX {
        let mut end = RESPONSE_SHOWN_MAX;
        while !response.is_char_boundary(end) {
            end -= 1;
        }
        response.truncate(end);
        response.push_str(" [... cut by the report]");
    }
    json!({
        "id": c.call.to_string(),
        "node": c.node.to_string(),
        "role": c.role.name(),
        "model": c.model,
        "messages": c.messages.len(),
        "latency_ms": c.latency_ms,
        "prompt_tokens": c.prompt_tokens,
        "completion_tokens": c.completion_tokens,
        "response": response,
        "parse_error": c.parse_error,
    })
}

/// The replayed state's text of a node, in three parts: `head` (up to the
/// history), the history lines the step into the node added, and `tail`
/// (the privileged state), `None` when it is the parent's.
struct StateParts {
    head: String,
    lines: Vec<String>,
    tail: String,
    hash_matches: bool,
}

/// One task's data for the report (the value its file registers) and its
/// node count.
pub fn task_json(
    run: usize,
    path: &Path,
    task: u32,
    events: Vec<(u64, Event)>,
    look: &Lookups,
) -> Result<(Value, u64)> {
    let mut header = Value::Null;
    let mut stages = Vec::new();
    let mut calls = Vec::new();
    let mut interventions = Vec::new();
    let mut leaves: BTreeMap<u64, Value> = BTreeMap::new();
    for (_, e) in &events {
        match e {
            Event::TaskStarted(t) if t.task == task => {
                let tools: Vec<Value> = t
                    .tools
                    .as_array()
                    .map(|a| a.iter().map(|x| x["function"]["name"].clone()).collect())
                    .unwrap_or_default();
                header = json!({ "scenario": t.scenario, "block": t.block, "seed": t.seed.to_string(),
                                 "stages": t.stages, "tools": tools });
            }
            Event::StageStarted(s) if s.task == task => stages.push(json!({
                "stage": s.stage,
                "node": s.node.to_string(),
                "instruction": s.instruction,
                "steps_min": s.steps_min,
                "steps_budget": s.steps_budget,
                "perturbations": s.perturbations,
            })),
            Event::ModelCall(c) if c.task == task => calls.push(c),
            Event::Intervention(i) if i.task == task => interventions.push(json!({
                "id": i.intervention.to_string(),
                "leaf": i.leaf.to_string(),
                "stage": i.stage,
                "failure_class": i.failure_class,
                "diagnosed_step": i.diagnosed_step,
                "diagnosis": i.diagnosis,
                "candidates": i.candidates.iter().map(|c| json!({
                    "kind": c.kind,
                    "node": c.node.to_string(),
                    "action": c.action.render(),
                    "child": c.child.map(|c| c.to_string()),
                })).collect::<Vec<_>>(),
                "calls": i.model_calls.iter().map(u64::to_string).collect::<Vec<_>>(),
            })),
            Event::Rollout(r) if r.task == task => {
                leaves.entry(r.leaf).or_insert_with(|| json!([r.success, r.failure_class, r.stage]));
            }
            _ => {}
        }
    }
    let calls: Vec<ModelCall> = calls.into_iter().cloned().collect();
    let log = TaskLog::from_events(path, task, events)?;
    let raw_of: HashMap<u64, &str> =
        log.transitions.values().filter_map(|t| Some((t.model_call?, t.raw.as_str()))).collect();
    let calls: Vec<Value> = calls.iter().map(|c| call_json(c, raw_of.get(&c.call).copied())).collect();

    // Every node replayed once; the text of each made of the same parts
    // `magma replay state` prints.
    let mut parts: HashMap<u64, StateParts> = HashMap::with_capacity(log.nodes.len());
    walk(&log, |v: Visit<'_>| {
        let replayed = v.world.hash().hex();
        let len = v.base as usize + v.messages.len();
        let head = state_text_head(v.node, &replayed, v.observation, len);
        let lines = v.messages.iter().map(history_line).collect();
        let tail = state_text_tail(&v.world.latent());
        parts.insert(v.node.node, StateParts { head, lines, tail, hash_matches: replayed == v.node.state_hash });
        Ok::<(), Error>(())
    })?;

    let position: HashMap<u64, usize> = log.nodes.keys().enumerate().map(|(i, n)| (*n, i)).collect();
    let mut nodes = Vec::with_capacity(log.nodes.len());
    let mut mismatches = 0u64;
    for n in log.nodes.values() {
        let edge = log.transitions.get(&n.node);
        let stats = look.edges.get(&(run, n.node));
        let state = parts.get(&n.node);
        let parent_tail = n.parent.and_then(|p| parts.get(&p)).map(|p| p.tail.as_str());
        mismatches += u64::from(state.is_some_and(|s| !s.hash_matches));
        let messages: Vec<Value> = log
            .chat
            .get(&n.node)
            .map(|ms| ms.iter().map(|m| json!({ "position": m.position, "message": m.chat })).collect())
            .unwrap_or_default();
        nodes.push(json!({
            "id": n.node.to_string(),
            "parent": n.parent.and_then(|p| position.get(&p)),
            "stage": n.stage,
            "depth": n.depth,
            "origin": n.origin.name(),
            "hash": n.state_hash,
            "edge": edge.map(edge_json),
            "succ": stats.and_then(|s| s.succ),
            "rollouts": stats.map(|s| s.rollouts),
            "successes": stats.map(|s| s.successes),
            "selected": look.selected.get(&(run, n.node)),
            "leaf": leaves.get(&n.node),
            "messages": messages,
            "state": state.map(|s| json!([
                s.head,
                s.lines.concat(),
                if parent_tail == Some(s.tail.as_str()) { Value::Null } else { Value::String(s.tail.clone()) },
            ])),
        }));
    }
    let count = nodes.len() as u64;
    let mut v = json!({
        "run": run,
        "task": task,
        "stage_list": stages,
        "nodes": nodes,
        "calls": calls,
        "interventions": interventions,
        "labels": look.labels.get(&(run, task)).cloned().unwrap_or_default(),
        "replay_mismatches": mismatches,
    });
    if let (Value::Object(m), Value::Object(h)) = (&mut v, header) {
        m.extend(h);
    }
    Ok((v, count))
}
