//! A whole run read back: its tasks grouped by the batch file that holds
//! them (`run_tasks`, a file read once), every node of a task replayed in
//! one pass over its tree (`walk`), and `verify` (`replay verify`: every
//! node's state hash and every logged chat message against the replay).

use super::*;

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
pub(super) fn chat_differs(log: &TaskLog, node: u64, base: u32, want: &[ChatMessage]) -> Option<u32> {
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
