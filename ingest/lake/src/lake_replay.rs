//! Replay from the lake: rebuild any node's state by folding the logged
//! actions on its path through the world's one transition function. The
//! node id names its task, the commit records name the task's batch file,
//! and the MCAP chunk index yields only that task's chunks: no scan of the
//! run. Models are never called; logged actions are replayed. Every MCAP
//! file is checked against the blake3 its commit recorded before it is
//! read (a batch file is small next to the replay it feeds).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use magma_replay::{TaskSpec, World};
use magma_schemas::chat::{ChatMessage, root_messages, step_messages};
use magma_schemas::events::{ChatMessageLogged, Event, Node, Role, Transition, task_of_id, task_time_range};
use magma_schemas::{Observation, ObservationEvent};

use crate::error::{Error, Result};
use crate::lake::Lake;
use crate::mcap_log::{read_all, read_time_range};

/// The events of one task, indexed.
pub struct TaskLog {
    pub spec: Arc<TaskSpec>,
    pub nodes: BTreeMap<u64, Node>,
    /// child -> the transition that produced it
    pub transitions: BTreeMap<u64, Transition>,
    /// The instruction each stage's policy read (SimUser's realization:
    /// the stage's start event, or SimUser's logged answer for a stage no
    /// branch started).
    pub instructions: BTreeMap<u32, String>,
    /// node -> the chat messages logged by it, in log order
    pub chat: BTreeMap<u64, Vec<ChatMessageLogged>>,
    /// The log file the events came from, named by errors about them.
    pub path: PathBuf,
}

impl TaskLog {
    /// Indexes the events of `task` (others are ignored); `path` names the
    /// file they came from in errors.
    pub fn from_events(path: &std::path::Path, task: u32, events: Vec<(u64, Event)>) -> Result<TaskLog> {
        let mut spec = None;
        let mut nodes = BTreeMap::new();
        let mut transitions = BTreeMap::new();
        let mut instructions = BTreeMap::new();
        let mut chat: BTreeMap<u64, Vec<ChatMessageLogged>> = BTreeMap::new();
        for (_, e) in events {
            match e {
                Event::TaskStarted(t) if t.task == task => {
                    let s: TaskSpec = serde_json::from_value(t.spec)
                        .map_err(|e| Error::corrupt(path, format!("task {task}: bad spec: {e}")))?;
                    spec = Some(Arc::new(s));
                }
                Event::Node(n) if n.task == task => {
                    nodes.insert(n.node, n);
                }
                Event::Transition(t) if t.task == task => {
                    transitions.insert(t.child, t);
                }
                Event::StageStarted(s) if s.task == task => {
                    instructions.insert(s.stage, s.instruction);
                }
                // A stage no branch started (its predecessor only failed)
                // still has its realization in the chat of the failed
                // branch's last state: it is SimUser's call's answer.
                Event::ModelCall(m) if m.task == task && m.role == Role::Simuser => {
                    let realized =
                        m.parsed.as_ref().and_then(|p| Some((p["stage"].as_u64()?, p["instruction"].as_str()?)));
                    if let Some((stage, text)) = realized {
                        instructions.entry(stage as u32).or_insert_with(|| text.to_string());
                    }
                }
                Event::ChatMessage(m) if m.task == task => chat.entry(m.node).or_default().push(m),
                _ => {}
            }
        }
        let spec = spec.ok_or_else(|| Error::corrupt(path, format!("task {task} has no task_started event")))?;
        Ok(TaskLog { spec, nodes, transitions, instructions, chat, path: path.to_path_buf() })
    }

    /// The observation with its instruction as the policy read it.
    fn as_read(&self, mut obs: Observation) -> Observation {
        if let ObservationEvent::Instruction { stage, text } = &mut obs.event
            && let Some(t) = self.instructions.get(stage)
        {
            *text = t.clone();
        }
        obs
    }

    /// The transitions from the root to `node`, in order.
    pub fn path(&self, node: u64) -> Result<Vec<&Transition>> {
        let mut out = Vec::new();
        let mut cur = node;
        while let Some(t) = self.transitions.get(&cur) {
            out.push(t);
            cur = t.node;
            if out.len() > self.nodes.len() {
                return Err(Error::corrupt(&self.path, format!("node {node}: the logged parents form a cycle")));
            }
        }
        out.reverse();
        Ok(out)
    }
}

/// The MCAP files of every committed batch that holds events of `task`, in
/// batch order: the task's own batch, then any `--extend` batches.
fn batch_files(lake: &Lake, run: &str, task: u32) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for c in lake.commits(run)? {
        if c.tasks.contains(&task) {
            let f = c.files.iter().find(|f| f.path.ends_with(".mcap")).ok_or_else(|| {
                Error::corrupt(lake.commits_dir(run), format!("batch {} names no MCAP file", c.batch))
            })?;
            lake.read_verified(f)?;
            out.push(lake.abs(&f.path));
        }
    }
    if out.is_empty() {
        return Err(Error::Usage(format!("run {run:?} has no committed task {task}")));
    }
    Ok(out)
}

/// Every logged event of one task over all its batches, read through the
/// chunk index, with the first file's path (for error messages).
pub fn task_events(lake: &Lake, run: &str, task: u32) -> Result<(PathBuf, Vec<(u64, Event)>)> {
    let files = batch_files(lake, run, task)?;
    let (start, end) = task_time_range(task);
    let mut events = Vec::new();
    for f in &files {
        events.extend(read_time_range(f, start, end)?);
    }
    Ok((files[0].clone(), events))
}

/// The logged events of one task, read through the chunk index.
pub fn task_log(lake: &Lake, run: &str, task: u32) -> Result<TaskLog> {
    let (path, events) = task_events(lake, run, task)?;
    TaskLog::from_events(&path, task, events)
}

/// A node's state rebuilt from the log.
pub struct NodeState {
    pub node: Node,
    pub world: World,
    pub observation: Observation,
    /// The chat the policy saw in this state.
    pub history: Vec<ChatMessage>,
    pub replayed_hash: String,
    /// With `TaskReplay::checking_path`: the first state on the path from
    /// the root to this one (itself included) whose replayed hash differs
    /// from the logged one.
    pub path_mismatch: Option<u64>,
}

impl NodeState {
    /// What `magma replay state --json` prints and SQL's `replay_state`
    /// returns: the node as logged, the replayed state hash, the
    /// observation, the chat the policy saw, and the privileged state.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "node": self.node,
            "state_hash": self.replayed_hash,
            "observation": self.observation,
            "history": self.history,
            "privileged": self.world.latent(),
        })
    }
}

/// The messages a path appended, as a list shared with the path's prefix:
/// each rebuilt state holds only what its own step appended.
struct Chat {
    messages: Vec<ChatMessage>,
    before: Option<Arc<Chat>>,
}

fn flatten(chat: &Option<Arc<Chat>>) -> Vec<ChatMessage> {
    let mut parts = Vec::new();
    let mut cur = chat.as_deref();
    while let Some(c) = cur {
        parts.push(&c.messages);
        cur = c.before.as_deref();
    }
    parts.into_iter().rev().flatten().cloned().collect()
}

/// One state a `TaskReplay` rebuilt, kept for its descendants.
struct Reached {
    world: World,
    /// Actions from the root.
    depth: u32,
    /// The observation and chat, when the replay rebuilds the chat.
    observation: Option<Observation>,
    chat: Option<Arc<Chat>>,
    path_mismatch: Option<u64>,
}

/// Replays many nodes of one task. Every state rebuilt on the way is kept
/// (a checkpoint at every state, `CHECKPOINT_EVERY` = 1), so each node
/// restores the deepest state already rebuilt on its path and folds only
/// the actions below it: the nodes of a tree cost about one transition
/// each, not their depth.
pub struct TaskReplay<'a> {
    log: &'a TaskLog,
    run: String,
    tools: Vec<magma_schemas::ToolSpec>,
    reached: BTreeMap<u64, Reached>,
    chat: bool,
    check_path: bool,
}

impl<'a> TaskReplay<'a> {
    /// A replay of `log`, a task of `run`, that rebuilds observations and chats.
    pub fn new(log: &'a TaskLog, run: &str) -> TaskReplay<'a> {
        let tools = log.spec.surface_tools();
        TaskReplay { log, run: run.to_string(), tools, reached: BTreeMap::new(), chat: true, check_path: false }
    }

    /// Worlds only (`hash`): no observation or chat is rebuilt.
    pub fn worlds_only(mut self) -> TaskReplay<'a> {
        self.chat = false;
        self
    }

    /// Compares the replayed hash of every state on the way with the logged
    /// one (`NodeState::path_mismatch`).
    pub fn checking_path(mut self) -> TaskReplay<'a> {
        self.check_path = true;
        self
    }

    pub fn log(&self) -> &TaskLog {
        self.log
    }

    fn logged(&self, node: u64) -> Result<&'a Node> {
        self.log.nodes.get(&node).ok_or_else(|| Error::Usage(format!("run {:?} has no node {node}", self.run)))
    }

    fn mismatch(&self, id: u64, world: &World, before: Option<u64>) -> Option<u64> {
        if before.is_some() || !self.check_path {
            return before;
        }
        (self.log.nodes.get(&id).map(|n| n.state_hash.as_str()) != Some(world.hash().hex().as_str())).then_some(id)
    }

    /// Rebuilds `node` and every state above it not rebuilt yet.
    fn reach(&mut self, node: u64) -> Result<&Reached> {
        self.logged(node)?;
        // Up from the node to the deepest state already rebuilt, or the root.
        let mut chain = Vec::new();
        let mut cur = node;
        while !self.reached.contains_key(&cur) {
            match self.log.transitions.get(&cur) {
                Some(t) => {
                    chain.push(t);
                    cur = t.node;
                    if chain.len() > self.log.nodes.len() {
                        return Err(Error::corrupt(
                            &self.log.path,
                            format!("node {node}: the logged parents form a cycle"),
                        ));
                    }
                }
                None => {
                    let world = World::new(self.log.spec.clone());
                    let (observation, chat) = if self.chat {
                        let obs = self.log.as_read(world.instruction_observation());
                        let messages = root_messages(&self.tools, &obs);
                        (Some(obs), Some(Arc::new(Chat { messages, before: None })))
                    } else {
                        (None, None)
                    };
                    let path_mismatch = self.mismatch(cur, &world, None);
                    self.reached.insert(cur, Reached { world, depth: 0, observation, chat, path_mismatch });
                    break;
                }
            }
        }
        for t in chain.into_iter().rev() {
            let at = &self.reached[&t.node];
            let mut world = at.world.clone();
            let outcome = world.step(&t.action);
            let (observation, chat) = if self.chat {
                let obs = self.log.as_read(world.observation_after(&outcome));
                let messages = step_messages(&t.action, &t.raw, at.depth, &obs, outcome.closed.is_some());
                (Some(obs), Some(Arc::new(Chat { messages, before: at.chat.clone() })))
            } else {
                (None, None)
            };
            let depth = at.depth + 1;
            let path_mismatch = self.mismatch(t.child, &world, at.path_mismatch);
            self.reached.insert(t.child, Reached { world, depth, observation, chat, path_mismatch });
        }
        Ok(&self.reached[&node])
    }

    /// The replayed state hash of `node`.
    pub fn hash(&mut self, node: u64) -> Result<String> {
        Ok(self.reach(node)?.world.hash().hex())
    }

    /// `node`'s state: world, observation, chat and hash.
    pub fn state(&mut self, node: u64) -> Result<NodeState> {
        if !self.chat {
            return Err(Error::Internal("a worlds-only replay rebuilds no chat".into()));
        }
        let n = self.logged(node)?.clone();
        let r = self.reach(node)?;
        Ok(NodeState {
            node: n,
            world: r.world.clone(),
            observation: r.observation.clone().expect("a replay with chats keeps observations"),
            history: flatten(&r.chat),
            replayed_hash: r.world.hash().hex(),
            path_mismatch: r.path_mismatch,
        })
    }
}

impl NodeState {
    /// The text `magma replay state` prints: `state_text_head`, a
    /// `history_line` per message of the chat, `state_text_tail`.
    pub fn text(&self) -> String {
        let mut s = state_text_head(&self.node, &self.replayed_hash, &self.observation, self.history.len());
        for m in &self.history {
            s.push_str(&history_line(m));
        }
        s.push_str(&state_text_tail(&self.world.latent()));
        s
    }
}

/// `serde_json::to_string` of a value that always serializes (plain data).
fn json_line<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|e| format!("<unserializable: {e}>"))
}

/// The replayed state's text up to its history: the node, the replayed
/// hash (against the logged one), the observation, and the history's
/// heading. `NodeState::text` and `magma report` (which stores the history
/// lines once per node, not once per descendant) compose it the same way.
pub fn state_text_head(node: &Node, replayed_hash: &str, observation: &Observation, history_len: usize) -> String {
    let verdict = if replayed_hash == node.state_hash {
        "matches the log".to_string()
    } else {
        format!("differs from the logged {}", node.state_hash)
    };
    format!(
        "node {} (task {}, stage {}, depth {}, origin {})\nstate hash {replayed_hash} ({verdict})\n\nobservation:\n  {}\n\nhistory the policy saw ({history_len} messages):\n",
        node.node,
        node.task,
        node.stage,
        node.depth,
        node.origin.name(),
        json_line(observation),
    )
}

/// One message of the history in the replayed state's text: its role, its
/// first line, and its tool calls.
pub fn history_line(m: &ChatMessage) -> String {
    let calls: Vec<String> =
        m.tool_calls.iter().map(|c| format!("{}({})", c.function.name, c.function.arguments)).collect();
    let first = m.content.lines().next().unwrap_or("");
    let calls = if calls.is_empty() { String::new() } else { format!(" -> {}", calls.join(", ")) };
    format!("  [{}] {first}{calls}\n", m.role)
}

/// The replayed state's text after its history: the privileged state
/// (`World::latent`).
pub fn state_text_tail(latent: &serde_json::Value) -> String {
    format!("\nPRIVILEGED (never shown to the policy):\n  {}\n", json_line(latent))
}

/// Rebuilds node `node` of `run`.
pub fn node_state(lake: &Lake, run: &str, node: u64) -> Result<NodeState> {
    lake.require_run(run)?;
    let log = task_log(lake, run, task_of_id(node))?;
    TaskReplay::new(&log, run).state(node)
}

/// `f` over many nodes: `(run, node)` pairs grouped by task, each task's
/// log read once and its nodes replayed by one `TaskReplay` (made by
/// `replay` from the log), tasks in parallel on rayon's pool. The results
/// come back in the order of `nodes`; on failure, the error of the first
/// node (in that order) that failed.
pub fn replay_each<T, R, F>(lake: &Lake, nodes: &[(&str, u64)], replay: R, f: F) -> Result<Vec<T>>
where
    T: Send,
    R: for<'l> Fn(TaskReplay<'l>) -> TaskReplay<'l> + Sync,
    F: for<'l> Fn(&mut TaskReplay<'l>, u64) -> Result<T> + Sync,
{
    use rayon::prelude::*;
    let mut by_task: BTreeMap<(&str, u32), Vec<usize>> = BTreeMap::new();
    for (i, &(run, node)) in nodes.iter().enumerate() {
        by_task.entry((run, task_of_id(node))).or_default().push(i);
    }
    let runs: std::collections::BTreeSet<&str> = nodes.iter().map(|&(r, _)| r).collect();
    for run in runs {
        lake.require_run(run)?;
    }
    let groups: Vec<((&str, u32), Vec<usize>)> = by_task.into_iter().collect();
    let done: Vec<Vec<(usize, Result<T>)>> = groups
        .into_par_iter()
        .map(|((run, task), rows)| {
            let log = match task_log(lake, run, task) {
                Ok(l) => l,
                // A task with no committed batch has none of its nodes.
                Err(Error::Usage(_)) => {
                    let i = rows[0];
                    return vec![(i, Err(Error::Usage(format!("run {run:?} has no node {}", nodes[i].1))))];
                }
                Err(e) => return vec![(rows[0], Err(e))],
            };
            let mut r = replay(TaskReplay::new(&log, run));
            let mut out = Vec::with_capacity(rows.len());
            for i in rows {
                let res = f(&mut r, nodes[i].1);
                let failed = res.is_err();
                out.push((i, res));
                if failed {
                    break;
                }
            }
            out
        })
        .collect();
    let mut slots: Vec<Option<T>> = (0..nodes.len()).map(|_| None).collect();
    let mut first_error: Option<(usize, Error)> = None;
    for (i, res) in done.into_iter().flatten() {
        match res {
            Ok(v) => slots[i] = Some(v),
            Err(e) if first_error.as_ref().is_none_or(|(j, _)| i < *j) => first_error = Some((i, e)),
            Err(_) => {}
        }
    }
    if let Some((_, e)) = first_error {
        return Err(e);
    }
    Ok(slots.into_iter().map(|v| v.expect("every node replayed")).collect())
}

/// One node reached by `walk`.
pub struct Visit<'a> {
    pub node: &'a Node,
    /// The state replayed to the node.
    pub world: &'a World,
    /// What the policy observes there (the instruction as it read it).
    pub observation: &'a Observation,
    /// The chat messages the step into the node appended (at the root:
    /// the system message and the first instruction), as replay builds them.
    pub messages: &'a [ChatMessage],
    /// The chat's length before `messages`.
    pub base: u32,
}

/// Replays every node of a task in one walk of its tree: each transition
/// is folded once, from a clone of its parent's world (a checkpoint at
/// every branch point), so a task of n nodes costs n transitions, not the
/// sum of their depths. `visit` sees every node once, parents before
/// children; an error it returns stops the walk.
pub fn walk<E>(
    log: &TaskLog,
    mut visit: impl FnMut(Visit<'_>) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let mut children: BTreeMap<u64, Vec<&Transition>> = BTreeMap::new();
    for t in log.transitions.values() {
        children.entry(t.node).or_default().push(t);
    }
    let tools = log.spec.surface_tools();
    for root in log.nodes.values().filter(|n| n.parent.is_none()) {
        let world = World::new(log.spec.clone());
        let observation = log.as_read(world.instruction_observation());
        let chat = root_messages(&tools, &observation);
        visit(Visit { node: root, world: &world, observation: &observation, messages: &chat, base: 0 })?;
        // (node, its state, the length of its chat)
        let mut stack = vec![(root, world, chat.len() as u32)];
        while let Some((node, world, len)) = stack.pop() {
            for t in children.get(&node.node).map(Vec::as_slice).unwrap_or(&[]) {
                let Some(child) = log.nodes.get(&t.child) else { continue };
                let mut next = world.clone();
                let outcome = next.step(&t.action);
                let observation = log.as_read(next.observation_after(&outcome));
                let new = step_messages(&t.action, &t.raw, node.depth, &observation, outcome.closed.is_some());
                visit(Visit { node: child, world: &next, observation: &observation, messages: &new, base: len })?;
                stack.push((child, next, len + new.len() as u32));
            }
        }
    }
    Ok(())
}

/// A run's committed tasks grouped by the first batch that holds each, so
/// that a batch file is read once for all its tasks; `files` names every
/// batch of a task (its own, then any `--extend` batches).
pub struct RunTasks {
    pub batches: Vec<(PathBuf, Vec<u32>)>,
    pub files: BTreeMap<u32, Vec<PathBuf>>,
}

/// The committed tasks of `run`, by batch.
pub fn run_tasks(lake: &Lake, run: &str) -> Result<RunTasks> {
    lake.require_run(run)?;
    let mut files: BTreeMap<u32, Vec<PathBuf>> = BTreeMap::new();
    let mut batches: Vec<(PathBuf, Vec<u32>)> = Vec::new();
    for c in lake.commits(run)? {
        let Some(f) = c.files.iter().find(|f| f.path.ends_with(".mcap")) else { continue };
        lake.read_verified(f)?;
        let path = lake.abs(&f.path);
        let mut first = Vec::new();
        for &task in &c.tasks {
            let seen = files.contains_key(&task);
            files.entry(task).or_default().push(path.clone());
            if !seen {
                first.push(task);
            }
        }
        if !first.is_empty() {
            batches.push((path, first));
        }
    }
    Ok(RunTasks { batches, files })
}

/// One task's events of a batch, each with its log sequence number.
pub type TaskEvents = (u32, Vec<(u64, Event)>);

impl RunTasks {
    /// The events of each task of batch `i`, in task order, over all the
    /// batches that hold it; the batch file is read once.
    pub fn read_batch(&self, i: usize) -> Result<Vec<TaskEvents>> {
        let (path, tasks) = &self.batches[i];
        let events = read_all(path)?;
        let mut out = Vec::with_capacity(tasks.len());
        for &task in tasks {
            let (start, end) = task_time_range(task);
            let mut evs: Vec<(u64, Event)> = events.iter().filter(|(t, _)| *t >= start && *t < end).cloned().collect();
            for other in self.files[&task].iter().skip(1) {
                evs.extend(read_time_range(other, start, end)?);
            }
            out.push((task, evs));
        }
        Ok(out)
    }
}

/// Outcome of `replay verify`.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Verified {
    pub tasks: u64,
    pub nodes: u64,
    /// The first node whose replayed hash differs: (node, logged, replayed).
    pub mismatch: Option<(u64, String, String)>,
    /// Chat messages compared with the replayed chat.
    pub messages: u64,
    /// The first node whose logged chat differs from the replayed one:
    /// (node, the position in the chat of the first difference).
    pub chat_mismatch: Option<(u64, u32)>,
}

/// The first position at which the chat logged by `node` differs from
/// `want`, the messages replay appends after the first `base`.
fn chat_differs(log: &TaskLog, node: u64, base: u32, want: &[ChatMessage]) -> Option<u32> {
    let got = log.chat.get(&node).map(Vec::as_slice).unwrap_or(&[]);
    (0..got.len().max(want.len())).find_map(|i| {
        let same =
            matches!((got.get(i), want.get(i)), (Some(g), Some(w)) if g.position == base + i as u32 && g.chat == *w);
        (!same).then_some(base + i as u32)
    })
}

/// Replays every node of `run` (each tree walked once, cloning at branch
/// points, over all the batches a task's events are in) and stops at the
/// first hash that differs from the log.
pub fn verify(lake: &Lake, run: &str) -> Result<Verified> {
    let tasks = run_tasks(lake, run)?;
    let mut out = Verified::default();
    for i in 0..tasks.batches.len() {
        let path = tasks.batches[i].0.clone();
        for (task, events) in tasks.read_batch(i)? {
            let log = TaskLog::from_events(&path, task, events)?;
            out.tasks += 1;
            // The first difference stops the walk (as an `Err` of the visit).
            let found = walk(&log, |v| {
                out.nodes += 1;
                let got = v.world.hash().hex();
                if v.node.state_hash != got {
                    out.mismatch = Some((v.node.node, v.node.state_hash.clone(), got));
                    return Err(());
                }
                if let Some(p) = chat_differs(&log, v.node.node, v.base, v.messages) {
                    out.chat_mismatch = Some((v.node.node, p));
                    return Err(());
                }
                out.messages += v.messages.len() as u64;
                Ok(())
            });
            if found.is_err() {
                return Ok(out);
            }
        }
    }
    Ok(out)
}
