//! `magma gen --extend`: re-execution from the lake (the users'
//! "replay-to-state for re-execution"). Each named node's state is rebuilt
//! by folding the logged actions of its path (as `replay state` does; the
//! hash of every state on the path is checked against the log), then
//! expanded with the run's policy and coach (from `run.json`) as `magma-gen`
//! expands a parent (`magma_gen::extend_node`): `B` policy samples continued
//! to the stage's close, the coach on failed branches, candidates
//! re-executed (kept as labels for `no-reexec` and `autotraj` runs, whose
//! candidates are never executed). New rollouts run from the stage start
//! through the named node, so subtree success over the tree covers them.
//! The coach reads a failed branch's whole stage, so a correction may hang
//! under a logged node of the stage before the named one (the parent of the
//! diagnosed step); every other new node descends from a named node.
//!
//! The new events go to one new committed batch of the same run,
//! `extend-<digest>` (blake3 of the sorted node ids and `B`), whose commit
//! lists the tasks it touches. Ids and the clock continue each task's
//! sequences after everything logged (`record::Used`), so they never collide
//! with the task's earlier batches, and stay inside the task's clock slot.
//! The named node's first samples are seeded from (run seed, node, the
//! batch digest) instead of (run seed, node), so they are new samples, not
//! the logged ones; every later draw is seeded from the new node ids as in
//! any run. Extending again with the same nodes and `B` finds the batch
//! committed and adds nothing. `--from-sql` names its batch by the query's
//! text instead (`Source::Query`): the branches it adds may match the query
//! too, so the same query again must not chase them.
//!
//! Everything is checked before anything is written: an unknown run, an
//! unknown node or a node whose task is finished is a usage error.

use std::collections::{BTreeMap, BTreeSet};

use magma_replay::World;
use magma_replay::rng::derive_seed;
use magma_schemas::canonical_json;
use magma_schemas::events::{Event, task_of_id};
use serde_json::{Value, json};

use crate::collect::{NodeRef, TaskRun};
use crate::collector::Collector;
use crate::error::{Error, Result};
use crate::magma_gen::{BRANCHING_MAX, LoggedStep, extend_node, tried_key};
use magma_lake::batch::BatchWriter;
use magma_lake::lake::Lake;
use magma_lake::lake_replay::{TaskLog, task_events};
use magma_lake::record::{Recorder, Used};
use magma_models::models::{parse_coach, parse_policy};

/// What one `gen --extend` did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Extended {
    pub batch: String,
    /// The same extension was already committed: nothing was written.
    pub already: bool,
    pub nodes: u64,
    pub transitions: u64,
    pub branches: u64,
    pub interventions: u64,
}

/// One task's logged events, indexed for extension: what replay reads
/// (`TaskLog`), plus how much of the task's sequences they use and which
/// nodes start a stage.
struct Logged {
    log: TaskLog,
    used: Used,
    stage_starts: BTreeSet<u64>,
}

fn logged(lake: &Lake, run: &str, task: u32) -> Result<Logged> {
    let (path, events) = task_events(lake, run, task)?;
    let used = Used::of(task, &events);
    let stage_starts = events
        .iter()
        .filter_map(|(_, e)| match e {
            Event::StageStarted(s) => Some(s.node),
            _ => None,
        })
        .collect();
    Ok(Logged { log: TaskLog::from_events(&path, task, events)?, used, stage_starts })
}

/// Appends the chat messages `node`'s state appended, as logged, to `at`.
fn logged_messages(log: &TaskLog, node: u64, at: &mut NodeRef) -> Result<()> {
    for m in log.chat.get(&node).into_iter().flatten() {
        if m.position as usize != at.messages.len() {
            return Err(Error::corrupt(
                &log.path,
                format!(
                    "node {node}: logged chat message {} is at position {}, not {}",
                    m.message,
                    m.position,
                    at.messages.len()
                ),
            ));
        }
        at.messages.push(m.chat.clone());
        at.message_ids.push(m.message);
    }
    Ok(())
}

/// The states from the task's root to `node` rebuilt by replay (hashes
/// checked), with the chat the policy saw as logged, as the steps of
/// `node`'s stage and the node itself.
fn path_to(log: &TaskLog, node: u64) -> Result<(Vec<LoggedStep>, NodeRef)> {
    let chain = log.path(node)?;
    let root = chain.first().map_or(node, |t| t.node);
    let world = World::new(log.spec.clone());
    let mut at = NodeRef { id: root, world, depth: 0, messages: vec![], message_ids: vec![] };
    logged_messages(log, root, &mut at)?;
    let mut steps: Vec<LoggedStep> = Vec::new();
    for t in chain {
        let mut world = at.world.clone();
        let outcome = world.step(&t.action);
        let hash = world.hash().hex();
        if log.nodes.get(&t.child).map(|n| &n.state_hash) != Some(&hash) {
            return Err(Error::corrupt(
                &log.path,
                format!("node {}: the replayed state differs from the logged one", t.child),
            ));
        }
        let mut child = NodeRef {
            id: t.child,
            world,
            depth: at.depth + 1,
            messages: at.messages.clone(),
            message_ids: at.message_ids.clone(),
        };
        logged_messages(log, t.child, &mut child)?;
        if outcome.closed.is_some() {
            steps.clear();
        } else {
            steps.push(LoggedStep { parent: at.clone(), action: t.action.clone(), outcome, child: child.clone() });
        }
        at = child;
    }
    Ok((steps, at))
}

/// Where an extension's nodes come from. The batch is named by it, so the
/// same source and `B` again add nothing.
pub enum Source<'a> {
    /// Node ids given one by one (`--from-node`): named by the sorted ids.
    Nodes(&'a [u64]),
    /// The nodes a query returns (`--from-sql`): named by the query's text,
    /// since a query's answer may grow with the branches it adds. `nodes`
    /// runs it, and only when that extension is not committed yet.
    Query { sql: &'a str, nodes: &'a dyn Fn() -> Result<Vec<u64>> },
}

/// The batch an extension writes: a function of its arguments alone.
pub fn extension_batch(nodes: &[u64], branching: u32) -> (String, u64) {
    batch_named(&json!({ "from_nodes": nodes, "branching": branching }))
}

/// The batch of the extension by the nodes query `sql` returns.
pub fn query_extension_batch(sql: &str, branching: u32) -> (String, u64) {
    batch_named(&json!({ "from_sql": sql, "branching": branching }))
}

fn batch_named(args: &Value) -> (String, u64) {
    let digest = blake3::hash(canonical_json(args).as_bytes());
    let b = digest.as_bytes();
    let marker = u64::from_le_bytes(b[..8].try_into().expect("8 bytes"));
    (format!("extend-{}", &digest.to_hex()[..16]), marker)
}

fn config_str<'a>(lake: &Lake, config: &'a Value, key: &str, run: &str) -> Result<&'a str> {
    config[key].as_str().ok_or_else(|| Error::corrupt(lake.run_dir(run).join("run.json"), format!("no {key:?}")))
}

/// `gen --extend`: expands `from` (node ids of `run`) with `branching`
/// samples (default: the run's) and commits the new branches as one batch.
pub fn extend(lake: &Lake, run: &str, from: &[u64], branching: Option<u32>) -> Result<Extended> {
    extend_from(lake, run, Source::Nodes(from), branching)
}

/// `extend` of the nodes `source` names.
pub fn extend_from(lake: &Lake, run: &str, source: Source, branching: Option<u32>) -> Result<Extended> {
    let config = lake.read_run_config(run)?;
    let collector: Collector = config_str(lake, &config, "collector", run)?
        .parse()
        .map_err(|e| Error::corrupt(lake.run_dir(run).join("run.json"), e))?;
    let policy = parse_policy(config_str(lake, &config, "policy", run)?)?;
    let coach = parse_coach(config_str(lake, &config, "coach", run)?)?;
    let seed =
        config["seed"].as_u64().ok_or_else(|| Error::corrupt(lake.run_dir(run).join("run.json"), "no \"seed\""))?;
    let b = branching.or(config["branching"].as_u64().map(|b| b as u32)).unwrap_or(1);
    if b == 0 || b > BRANCHING_MAX {
        return Err(Error::Usage(format!("--branching must be 1..={BRANCHING_MAX}, got {b}")));
    }
    let sorted = |from: &[u64]| from.iter().copied().collect::<BTreeSet<u64>>().into_iter().collect::<Vec<u64>>();
    let (batch, marker) = match &source {
        Source::Nodes([]) => {
            return Err(Error::Usage("--extend needs at least one --from-node ID".into()));
        }
        Source::Nodes(from) => extension_batch(&sorted(from), b),
        Source::Query { sql, .. } => query_extension_batch(sql, b),
    };
    let mut out = Extended { batch: batch.clone(), ..Extended::default() };
    let lock = lake.lock_writer(run, "gen --extend")?;
    if lake.commits(run)?.iter().any(|c| c.batch == batch) {
        out.already = true;
        return Ok(out);
    }
    let nodes = match source {
        Source::Nodes(from) => sorted(from),
        Source::Query { nodes, .. } => sorted(&nodes()?),
    };
    if nodes.is_empty() {
        return Err(Error::Usage("the query returned no nodes: nothing to extend".into()));
    }
    // Check every node before writing anything.
    let mut by_task: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
    for &n in &nodes {
        by_task.entry(task_of_id(n)).or_default().push(n);
    }
    let mut logs = BTreeMap::new();
    for (&task, ns) in &by_task {
        let log = match logged(lake, run, task) {
            Ok(l) => l,
            Err(Error::Usage(_)) => return Err(Error::Usage(format!("run {run:?} has no node {}", ns[0]))),
            Err(e) => return Err(e),
        };
        for &n in ns {
            if !log.log.nodes.contains_key(&n) {
                return Err(Error::Usage(format!("run {run:?} has no node {n}")));
            }
            let (_, node) = path_to(&log.log, n)?;
            if node.world.done() {
                return Err(Error::Usage(format!("node {n} is the final state of its task: nothing to expand")));
            }
        }
        logs.insert(task, log);
    }
    let reexecute = collector.properties().reexecutes;
    lake.sweep(run, &lock)?;
    let mut w = BatchWriter::begin(lake, run, &batch, by_task.keys().copied().collect())?;
    for (task, ns) in &by_task {
        let Logged { log, used, stage_starts } = &logs[task];
        let mut rec = Recorder::continuing(run, *task, *used, &mut w);
        let mut tr = TaskRun::new(&mut rec, log.spec.clone(), seed, policy.as_ref());
        tr.logged_hashes = log.nodes.iter().map(|(&id, n)| (id, n.state_hash.clone())).collect();
        let mut tried: BTreeSet<(u64, String)> =
            log.transitions.values().map(|t| tried_key(t.node, &t.action)).collect();
        let before = tr.nodes();
        for &n in ns {
            let (prefix, node) = path_to(log, n)?;
            tr.policy_seeds.insert(n, derive_seed(derive_seed(seed, "policy", n), "extend", marker));
            if prefix.is_empty() && !stage_starts.contains(&n) {
                tr.stage_started(&node)?;
            }
            let r = extend_node(&mut tr, prefix, &node, b, coach.as_deref(), reexecute, &mut tried)?;
            out.branches += r.branches;
            out.interventions += r.interventions;
        }
        out.nodes += tr.nodes() - before;
        out.transitions += tr.stats.transitions;
    }
    // An endpoint that went down during the extension: nothing is committed.
    magma_models::health::Watch::new([policy.health(), coach.as_deref().and_then(|c| c.health())]).check()?;
    w.commit()?;
    Ok(out)
}
