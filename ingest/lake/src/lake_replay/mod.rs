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

mod run;
mod text;

pub use run::{RunTasks, TaskEvents, Verified, Visit, run_tasks, verify, walk};
pub use text::{history_line, state_text_head, state_text_tail};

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
