//! The `magma-gen` collector (paper §4 "Rollout tree", Appendix "Stage-Wise
//! Tree Expansion Control"). Per task, stage by stage:
//!
//! 1. From each released parent (a stage-start node) the policy continues
//!    until the stage closes, sampling `B` actions at every state it
//!    expands (§4 "Branching Factor": "at each expanded state"): the first
//!    sample continues the branch, every other distinct one starts a
//!    sibling branch from that state. A sample equal to one already taken
//!    from the state is logged (the call was made) but not executed again:
//!    the same action defines the same child.
//! 2. When a branch's stage fails, the coach diagnoses it; each candidate is
//!    re-executed from its node (the parent of step `l` for a correction, its
//!    child for a recovery): the node's `World` is the snapshot of that state
//!    (its hash is the logged one, checked in debug builds) and carries the
//!    stage's fixed perturbation schedule, so the branch runs under the same
//!    conditions as its siblings. The policy continues until the stage
//!    closes. A failed candidate branch is diagnosed again, and so on while
//!    the stage's branch budget (`BRANCHES_PER_STAGE_MAX`) and the tree's
//!    node budget (`TREE_NODES_MAX`) allow: the paper's "multiple diagnoses"
//!    of one trajectory (Appendix "Sequential attribution"), with no cap of
//!    its own.
//! 3. Every completed branch is a rollout with edges from the stage-start
//!    node to its leaf. Successful leaves go to the stage's pool; at most
//!    `RELEASE_MAX` are released as the next stage's parents, leaves with
//!    nearly identical ancestor decisions down-sampled. When the next stage
//!    would receive fewer than `PARENTS_MIN` parents (none when the stage
//!    had no success), the rule is relaxed: further leaves of the same pool,
//!    near-identical ones included, then successful leaves of the nearest
//!    upstream pool that has any, are released (at most `RELAX_MAX` per
//!    task); those upstream parents are expanded again from their stage. A
//!    task whose stage gets no parent stops there and its later subgoals
//!    are not received.
//!
//! Ancestor decisions, precisely: the decision signature of a branch is the
//! list of tool calls of its stage that the tool schema accepted (feedback
//! status not `error`), each rendered canonically (`ToolCall::render`:
//! sorted arguments), in order; text turns, malformed output and rejected
//! calls are left out. A leaf's ancestry is the signatures of its stages
//! from the task's root. Two leaves are near-identical when their ancestries
//! are equal; the release takes, one at a time, the leaf of the pool whose
//! ancestry is farthest (in steps to the branch point) from every leaf the
//! pool released before, ties to the earliest leaf.
//!
//! A candidate is not executed (its `child` stays empty in the intervention
//! event) when the same action was already taken from the same node (the
//! failed original, a sibling or an earlier candidate), or when a bound
//! would be passed; in the `no-reexec` ablation (`collect_no_reexec`) no
//! candidate is executed. Everything is deterministic: ids in emission order, seeds
//! from (run seed, node id), iteration in id order, no hash maps.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::rc::Rc;

use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_replay::{Perturbation, STAGE_STEPS_SLACK};
use magma_schemas::events::{Candidate, CandidateKind, Origin};
use magma_schemas::{Action, FeedbackStatus, canonical_json};
use serde_json::{Value, json};

use crate::collect::{NodeRef, TaskRun};
use crate::consult::{consult, intervention};
use crate::error::Result;
use crate::plan::PlannedTask;
use magma_models::coach::{Coach, FailedStage, StageStep, proposal_raw};
use magma_models::policy::Sample;

/// Successful leaves of a stage released at once as parents of the next one.
pub const RELEASE_MAX: usize = 2;
/// A stage that would receive fewer parents than this relaxes the release.
pub const PARENTS_MIN: usize = 2;
/// Extra parents released by relaxation, per task.
pub const RELAX_MAX: usize = 2;
/// Branches (policy samples and executed candidates) per stage of a task.
pub const BRANCHES_PER_STAGE_MAX: usize = 32;
/// Nodes per task tree; a branch starts only if it fits whole.
pub const TREE_NODES_MAX: u64 = 2_000;
/// Bound on `--branching`.
pub const BRANCHING_MAX: u32 = 8;

/// The named limits, as `run.json` records them.
pub fn limits_json() -> Value {
    json!({
        "release_max": RELEASE_MAX,
        "parents_min": PARENTS_MIN,
        "relax_max": RELAX_MAX,
        "branches_per_stage_max": BRANCHES_PER_STAGE_MAX,
        "tree_nodes_max": TREE_NODES_MAX,
        "stage_steps_slack": STAGE_STEPS_SLACK,
    })
}

/// One re-execution start: the node a candidate was executed from and the
/// world used, as seen at that moment (tests compare them with the log).
#[derive(Clone, Debug, PartialEq)]
pub struct Reexecution {
    pub stage_start: u64,
    pub node: u64,
    pub kind: CandidateKind,
    pub state_hash: String,
    pub perturbations: Vec<Perturbation>,
}

/// One parent released by relaxation: a successful leaf of stage
/// `from_stage` released because stage `short_stage` would have received
/// fewer than `PARENTS_MIN` parents.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Relaxation {
    pub short_stage: u32,
    pub from_stage: u32,
    pub node: u64,
}

/// What the collector did for one task.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TreeReport {
    pub branches: u64,
    pub successes: u64,
    pub interventions: u64,
    pub candidates: u64,
    pub candidates_executed: u64,
    /// Parents released by relaxation.
    pub relaxed: Vec<Relaxation>,
    /// The deepest stage with a successful leaf, plus one (0: none).
    pub stages_completed: u32,
    /// A branch did not start because a bound would have been passed.
    pub bounded: bool,
    pub reexecutions: Vec<Reexecution>,
}

/// One executed step of a branch.
struct Step {
    parent: NodeRef,
    action: Action,
    outcome: StepOutcome,
    child: NodeRef,
}

/// A branch from its stage-start node; prefixes are shared.
type Path = Vec<Rc<Step>>;

/// A successful stage leaf: a candidate parent of the next stage.
struct Leaf {
    node: NodeRef,
    /// The decision signatures of its stages from the root, this one last.
    ancestry: Vec<String>,
}

/// A branch waiting to start: its first action, sampled at `node`, which
/// `prefix` reaches from the stage start.
struct Pending {
    prefix: Path,
    node: NodeRef,
    sample: Sample,
    call: u64,
}

/// The decision signature of a branch (see the module doc).
fn signature(path: &[Rc<Step>]) -> Vec<String> {
    path.iter()
        .filter_map(|s| match (s.action.tool_call(), &s.outcome.feedback) {
            (Some(c), Some(fb)) if fb.status != FeedbackStatus::Error => Some(c.render()),
            _ => None,
        })
        .collect()
}

/// Steps between two ancestries through their branch point.
fn distance(a: &[String], b: &[String]) -> usize {
    let common = a.iter().zip(b).take_while(|(x, y)| x == y).count();
    a.len() + b.len() - 2 * common
}

fn action_key(node: u64, action: &Action) -> (u64, String) {
    (node, canonical_json(&serde_json::to_value(action).expect("action serializes")))
}

struct Tree<'a, 'r, 's> {
    tr: &'a mut TaskRun<'r, 's>,
    branching: usize,
    coach: Option<&'a dyn Coach>,
    /// Whether coach candidates are executed (`false`: the `no-reexec`
    /// ablation, candidates logged as labels with no child).
    reexecute: bool,
    /// (node, action) of every executed step.
    tried: BTreeSet<(u64, String)>,
    /// Branches started per stage.
    stage_branches: Vec<usize>,
    report: TreeReport,
}

impl<'a, 'r, 's> Tree<'a, 'r, 's> {
    /// A tree over `tr`'s task with `branching` samples per expanded state
    /// (clamped to `1..=BRANCHING_MAX`), remembering `tried` steps.
    fn new(
        tr: &'a mut TaskRun<'r, 's>,
        branching: u32,
        coach: Option<&'a dyn Coach>,
        reexecute: bool,
        tried: BTreeSet<(u64, String)>,
    ) -> Self {
        let n = tr.spec.stages_len();
        Tree {
            tr,
            branching: branching.clamp(1, BRANCHING_MAX) as usize,
            coach,
            reexecute,
            tried,
            stage_branches: vec![0; n],
            report: TreeReport::default(),
        }
    }

    /// Whether a new branch from `from` fits every bound.
    fn fits(&mut self, from: &NodeRef) -> bool {
        let j = from.world.stage() as usize;
        let need = (from.world.steps_budget() + STAGE_STEPS_SLACK).saturating_sub(from.world.stage_steps()) as u64;
        let ok = self.stage_branches[j] < BRANCHES_PER_STAGE_MAX && self.tr.nodes() + need <= TREE_NODES_MAX;
        if !ok {
            self.report.bounded = true;
        }
        ok
    }

    /// Takes the first action of a new branch from `from`, after `prefix`.
    fn begin(
        &mut self,
        prefix: &[Rc<Step>],
        from: &NodeRef,
        raw: &str,
        action: &Action,
        origin: Origin,
        call: Option<u64>,
    ) -> Result<Path> {
        self.stage_branches[from.world.stage() as usize] += 1;
        self.report.branches += 1;
        let (child, outcome) = self.tr.step(from, raw, action, origin, call)?;
        self.tried.insert(action_key(from.id, action));
        let mut path = prefix.to_vec();
        path.push(Rc::new(Step { parent: from.clone(), action: action.clone(), outcome, child }));
        Ok(path)
    }

    /// `B` policy samples at `node`: the first one, and each later one whose
    /// action differs from the earlier ones and was never taken from `node`
    /// (queued in `pending` as a sibling branch after `prefix`).
    fn expand_state(
        &mut self,
        prefix: &[Rc<Step>],
        node: &NodeRef,
        pending: &mut VecDeque<Pending>,
    ) -> Result<Option<(Sample, u64)>> {
        let mut first = None;
        let mut seen: Vec<Action> = Vec::new();
        for (sample, call) in self.tr.sample(node, self.branching)? {
            let fresh = !seen.contains(&sample.action);
            seen.push(sample.action.clone());
            if first.is_none() {
                first = Some((sample, call));
            } else if fresh && !self.tried.contains(&action_key(node.id, &sample.action)) {
                pending.push_back(Pending { prefix: prefix.to_vec(), node: node.clone(), sample, call });
            }
        }
        Ok(first)
    }

    /// Lets the policy continue `path` until its stage closes, sampling `B`
    /// actions at every state (siblings go to `pending`); emits the rollout.
    fn finish(&mut self, mut path: Path, pending: &mut VecDeque<Pending>) -> Result<(Path, StageVerdict)> {
        let verdict = loop {
            let last = path.last().expect("a branch has a step");
            if let Some(v) = &last.outcome.closed {
                break v.clone();
            }
            let node = last.child.clone();
            let (sample, call) = self.expand_state(&path, &node, pending)?.expect("B >= 1 samples");
            let (child, outcome) =
                self.tr.step(&node, &sample.raw, &sample.action, Origin::PolicySample, Some(call))?;
            self.tried.insert(action_key(node.id, &sample.action));
            path.push(Rc::new(Step { parent: node, action: sample.action, outcome, child }));
        };
        let edges: Vec<(u64, u64)> = path.iter().map(|s| (s.parent.id, s.child.id)).collect();
        let leaf = path.last().expect("a branch has a step").child.id;
        self.tr.rollout(path[0].parent.id, &edges, leaf, &verdict)?;
        if verdict.success {
            self.report.successes += 1;
        }
        Ok((path, verdict))
    }

    /// Runs every pending sibling branch (and those they spawn), in order.
    fn drain(
        &mut self,
        pending: &mut VecDeque<Pending>,
        leaves: &mut Vec<(Path, NodeRef)>,
        failed: &mut VecDeque<(Path, StageVerdict)>,
    ) -> Result<()> {
        while let Some(p) = pending.pop_front() {
            if self.tried.contains(&action_key(p.node.id, &p.sample.action)) || !self.fits(&p.node) {
                continue;
            }
            let path =
                self.begin(&p.prefix, &p.node, &p.sample.raw, &p.sample.action, Origin::PolicySample, Some(p.call))?;
            let (path, v) = self.finish(path, pending)?;
            settle(path, v, leaves, failed);
        }
        Ok(())
    }

    /// Expands `parent`, reached from its stage's start by `prefix` (empty
    /// for a stage-start node); returns the successful leaves with the
    /// stage's decision signature of each.
    fn expand_at(&mut self, prefix: &[Rc<Step>], parent: &NodeRef) -> Result<Vec<(NodeRef, Vec<String>)>> {
        let mut leaves = Vec::new();
        let mut failed: VecDeque<(Path, StageVerdict)> = VecDeque::new();
        if !self.fits(parent) {
            return Ok(Vec::new());
        }
        // The first sample always starts a branch (`gen --extend` may name a
        // node whose logged action the policy samples again: a new rollout
        // of it is what the user asked for); the others only when new.
        let mut pending = VecDeque::new();
        if let Some((sample, call)) = self.expand_state(prefix, parent, &mut pending)? {
            let path = self.begin(prefix, parent, &sample.raw, &sample.action, Origin::PolicySample, Some(call))?;
            let (path, v) = self.finish(path, &mut pending)?;
            settle(path, v, &mut leaves, &mut failed);
        }
        self.drain(&mut pending, &mut leaves, &mut failed)?;
        let j = parent.world.stage() as usize;
        while let Some((path, verdict)) = failed.pop_front() {
            let Some(coach) = self.coach else { break };
            // Consultations go on while the stage can still start a branch.
            if self.stage_branches[j] >= BRANCHES_PER_STAGE_MAX {
                self.report.bounded = true;
                break;
            }
            let tools = self.tr.tools.clone();
            let stage = FailedStage {
                tools: &tools,
                steps: path
                    .iter()
                    .map(|s| StageStep { parent: &s.parent, action: &s.action, outcome: &s.outcome, child: &s.child })
                    .collect(),
                verdict: &verdict,
                rates: self.tr.rates.clone(),
            };
            let coached = consult(self.tr, coach, &stage)?;
            self.report.interventions += 1;
            let l = coached.step(&stage);
            let mut candidates = Vec::new();
            let mut started = Vec::new();
            for p in &coached.proposals {
                self.report.candidates += 1;
                let (node, prefix) = match p.kind {
                    CandidateKind::Correction => (&path[l].parent, &path[..l]),
                    CandidateKind::Recovery if path[l].outcome.closed.is_none() => (&path[l].child, &path[..=l]),
                    // Nothing can be inserted after a stage's closing step.
                    CandidateKind::Recovery => continue,
                };
                let mut child = None;
                if self.reexecute && !self.tried.contains(&action_key(node.id, &p.action)) && self.fits(node) {
                    self.restore_check(prefix.first().map_or(node.id, |s| s.parent.id), node, p.kind);
                    let origin = match p.kind {
                        CandidateKind::Correction => Origin::CoachCorrection,
                        CandidateKind::Recovery => Origin::CoachRecovery,
                    };
                    let np = self.begin(prefix, node, &proposal_raw(p), &p.action, origin, Some(coached.calls[1]))?;
                    child = Some(np.last().expect("a branch has a step").child.id);
                    self.report.candidates_executed += 1;
                    started.push(np);
                }
                candidates.push(Candidate { kind: p.kind, node: node.id, action: p.action.clone(), child });
            }
            intervention(self.tr, &stage, &coached.diagnosis, &coached.calls, candidates)?;
            drop(stage);
            for np in started {
                let (np, v) = self.finish(np, &mut pending)?;
                settle(np, v, &mut leaves, &mut failed);
                self.drain(&mut pending, &mut leaves, &mut failed)?;
            }
        }
        Ok(leaves.into_iter().map(|(path, node)| (node, signature(&path))).collect())
    }

    /// Records the state a candidate is re-executed from. The node's world is
    /// the snapshot of the replayed state: its hash is the one logged.
    fn restore_check(&mut self, stage_start: u64, node: &NodeRef, kind: CandidateKind) {
        let state_hash = node.world.hash().hex();
        debug_assert_eq!(
            Some(&state_hash),
            self.tr.logged_hashes.get(&node.id),
            "node {} is not the state that was logged",
            node.id
        );
        self.report.reexecutions.push(Reexecution {
            stage_start,
            node: node.id,
            kind,
            state_hash,
            perturbations: node.world.perturbations().to_vec(),
        });
    }
}

/// Files a finished branch: its leaf among the successes, or the branch
/// among the failures the coach reads.
fn settle(
    path: Path,
    verdict: StageVerdict,
    leaves: &mut Vec<(Path, NodeRef)>,
    failed: &mut VecDeque<(Path, StageVerdict)>,
) {
    if verdict.success {
        let node = path.last().expect("a branch has a step").child.clone();
        leaves.push((path, node));
    } else {
        failed.push_back((path, verdict));
    }
}

/// Takes up to `n` leaves from `pool` (kept in id order), one at a time: the
/// leaf whose ancestry is farthest from every ancestry in `released` (which
/// grows), ties to the earliest; a leaf equal to a released one only when
/// `relaxed`.
/// Accounts for leaves of stage `k`'s pool released because stage `j + 1`
/// was short of parents: the relaxation budget, the parents stage `k + 1`
/// receives, and the report.
fn note_relaxed(
    extra: &[Leaf],
    j: usize,
    k: usize,
    relax_left: &mut usize,
    received: &mut [usize],
    relaxed: &mut Vec<Relaxation>,
) {
    *relax_left -= extra.len();
    received[k + 1] += extra.len();
    relaxed.extend(extra.iter().map(|l| Relaxation {
        short_stage: j as u32 + 1,
        from_stage: k as u32,
        node: l.node.id,
    }));
}

fn release(pool: &mut Vec<Leaf>, released: &mut Vec<Vec<String>>, n: usize, relaxed: bool) -> Vec<Leaf> {
    let mut out = Vec::new();
    while out.len() < n {
        let far = |leaf: &Leaf| released.iter().map(|r| distance(&leaf.ancestry, r)).min().unwrap_or(usize::MAX);
        let mut best: Option<(usize, usize)> = None;
        for (i, leaf) in pool.iter().enumerate() {
            let d = far(leaf);
            if (d > 0 || relaxed) && best.is_none_or(|(_, bd)| d > bd) {
                best = Some((i, d));
            }
        }
        let Some((i, _)) = best else { break };
        let leaf = pool.remove(i);
        released.push(leaf.ancestry.clone());
        out.push(leaf);
    }
    out.sort_by_key(|l| l.node.id);
    out
}

/// The `magma-gen` collector on one task.
pub fn collect_magma_gen(
    tr: &mut TaskRun<'_, '_>,
    planned: &PlannedTask,
    branching: u32,
    coach: Option<&dyn Coach>,
) -> Result<TreeReport> {
    collect_tree(tr, planned, branching, coach, true)
}

/// One logged step on the path to a node that `gen --extend` expands,
/// rebuilt by replay.
pub struct LoggedStep {
    pub parent: NodeRef,
    pub action: Action,
    pub outcome: StepOutcome,
    pub child: NodeRef,
}

/// `gen --extend`: expands `node` of an existing tree, reached from its
/// stage's start by `prefix`, as `magma-gen` expands a parent (`B` policy
/// samples continued to the stage's close, the coach on failed branches,
/// candidates re-executed unless `reexecute` is false); new rollouts run
/// from the stage start through `prefix`. `tried` holds the (node, action)
/// keys of the steps already in the tree (`tried_key`), so no candidate
/// repeats a logged step. The node bound counts the whole tree (the task
/// run's `logged_hashes` holds the logged nodes). The stage is not left:
/// successful leaves are not released into later stages.
pub fn extend_node(
    tr: &mut TaskRun<'_, '_>,
    prefix: Vec<LoggedStep>,
    node: &NodeRef,
    branching: u32,
    coach: Option<&dyn Coach>,
    reexecute: bool,
    tried: &mut BTreeSet<(u64, String)>,
) -> Result<TreeReport> {
    let mut tree = Tree::new(tr, branching, coach, reexecute, std::mem::take(tried));
    let prefix: Vec<Rc<Step>> = prefix
        .into_iter()
        .map(|s| Rc::new(Step { parent: s.parent, action: s.action, outcome: s.outcome, child: s.child }))
        .collect();
    let leaves = tree.expand_at(&prefix, node)?;
    tree.report.stages_completed = if leaves.is_empty() { 0 } else { node.world.stage() + 1 };
    *tried = std::mem::take(&mut tree.tried);
    Ok(tree.report)
}

/// The key under which a step taken from `node` is remembered as tried.
pub fn tried_key(node: u64, action: &Action) -> (u64, String) {
    action_key(node, action)
}

/// The `no-reexec` ablation on one task: the magma-gen tree, with the
/// coach consulted on every failed branch as usual, but its candidates
/// logged as labels (interventions whose candidates have no child) and never
/// executed; so no branch is re-diagnosed and a stage whose policy branches
/// all fail starves as without a coach.
pub fn collect_no_reexec(
    tr: &mut TaskRun<'_, '_>,
    planned: &PlannedTask,
    branching: u32,
    coach: &dyn Coach,
) -> Result<TreeReport> {
    collect_tree(tr, planned, branching, Some(coach), false)
}

fn collect_tree(
    tr: &mut TaskRun<'_, '_>,
    planned: &PlannedTask,
    branching: u32,
    coach: Option<&dyn Coach>,
    reexecute: bool,
) -> Result<TreeReport> {
    let root = tr.start(planned)?;
    let n = tr.spec.stages_len();
    let mut tree = Tree::new(tr, branching, coach, reexecute, BTreeSet::new());
    let mut pools: Vec<Vec<Leaf>> = (0..n).map(|_| Vec::new()).collect();
    // The ancestries each pool released, and the parents each stage received.
    let mut released: Vec<Vec<Vec<String>>> = vec![Vec::new(); n];
    let mut received = vec![0usize; n];
    let mut relax_left = RELAX_MAX;
    // Parents waiting to be expanded, by stage, with their ancestries; the
    // lowest stage first, so relaxed upstream parents run before the stage
    // that was short of parents.
    let mut work: BTreeMap<usize, Vec<Leaf>> = BTreeMap::new();
    work.insert(0, vec![Leaf { node: root.clone(), ancestry: Vec::new() }]);
    received[0] = 1;
    while let Some((j, parents)) = work.pop_first() {
        let mut new = 0;
        for p in parents {
            if !tree.fits(&p.node) {
                continue;
            }
            if p.node.id != root.id {
                tree.tr.stage_started(&p.node)?;
            }
            for (node, signature) in tree.expand_at(&[], &p.node)? {
                let mut ancestry = p.ancestry.clone();
                ancestry.extend(signature);
                pools[j].push(Leaf { node, ancestry });
                new += 1;
            }
        }
        if new > 0 {
            tree.report.stages_completed = tree.report.stages_completed.max(j as u32 + 1);
        }
        if j + 1 == n {
            continue;
        }
        let mut out = release(&mut pools[j], &mut released[j], RELEASE_MAX, false);
        received[j + 1] += out.len();
        // Relaxation: stage j + 1 is short of parents. Near-identical leaves
        // of the same pool first, then the nearest upstream pool with leaves,
        // whose parents are expanded again from their own stage.
        let short = |received: &[usize], left: usize| PARENTS_MIN.saturating_sub(received[j + 1]).min(left);
        let need = short(&received, relax_left);
        if need > 0 {
            let extra = release(&mut pools[j], &mut released[j], need, true);
            note_relaxed(&extra, j, j, &mut relax_left, &mut received, &mut tree.report.relaxed);
            out.extend(extra);
        }
        if !out.is_empty() {
            work.entry(j + 1).or_default().extend(out);
        }
        let need = short(&received, relax_left);
        if need > 0
            && let Some(k) = (0..j).rev().find(|&k| !pools[k].is_empty())
        {
            let extra = release(&mut pools[k], &mut released[k], need, true);
            note_relaxed(&extra, j, k, &mut relax_left, &mut received, &mut tree.report.relaxed);
            work.entry(k + 1).or_default().extend(extra);
        }
    }
    Ok(tree.report)
}

#[cfg(test)]
mod tests;
