//! One exported row checked against the lake: its lineage, the prompt (the
//! logged chat with its logged shortening, and the chat replay rebuilds), the
//! tools, the completion, the state's replayed hash and its subtree success.

use super::*;

/// A message with its tool-call arguments in canonical form, so that key
/// order is not a difference.
pub(super) fn canonical_message(mut m: ChatMessage) -> ChatMessage {
    for c in &mut m.tool_calls {
        if let Ok(v) = serde_json::from_str::<Value>(&c.function.arguments) {
            c.function.arguments = canonical_json(&v);
        }
    }
    m
}

pub(super) fn messages_of(v: Option<&Value>, what: &str) -> std::result::Result<Vec<ChatMessage>, String> {
    let v = v.ok_or_else(|| format!("the row has no `{what}`"))?;
    let list: Vec<ChatMessage> =
        serde_json::from_value(v.clone()).map_err(|e| format!("`{what}` is not a list of chat messages: {e}"))?;
    Ok(list.into_iter().map(canonical_message).collect())
}

/// Where two chats first differ, in words.
pub(super) fn chat_difference(got: &[ChatMessage], want: &[ChatMessage]) -> Option<String> {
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
pub(super) struct Task {
    pub(super) log: TaskLog,
    pub(super) started: TaskStarted,
    pub(super) calls: BTreeMap<u64, ModelCall>,
    pub(super) interventions: BTreeMap<u64, Intervention>,
    /// (intervention, position) -> a later step of an autotraj repair
    pub(super) repairs: BTreeMap<(u64, u32), RepairStep>,
    /// chat message id -> message
    pub(super) messages: BTreeMap<u64, ChatMessage>,
}

pub(super) fn load_task(lake: &Lake, run: &str, task: u32) -> std::result::Result<Task, String> {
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
pub(super) type Success = BTreeMap<(String, i64, i64), (Option<i64>, Option<i64>, Option<f64>)>;

pub(super) fn subtree_success(session: &LakeSession, edges: &BTreeSet<(String, i64, i64)>) -> Result<Success> {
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
pub(super) fn shown<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "NULL".to_string(), |v| v.to_string())
}

/// The checks of one row against its task; the failures in `ROW_CHECKS` order.
pub(super) fn check_row(row: &Row, run: &str, task: &Task, replay: &mut TaskReplay, success: &Success) -> Vec<Failure> {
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
