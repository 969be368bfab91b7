//! The `magma-gen` collector (paper §4 "Rollout tree", Appendix "Stage-Wise
//! Tree Expansion Control"). Per task, stage by stage:
//!
//! 1. From each released parent (a stage-start node) sample `B` policy
//!    actions; each defines a branch that the policy continues (one sample
//!    per state) until the stage closes.
//! 2. When a branch's stage fails, the coach diagnoses it; each candidate is
//!    re-executed from its node (the parent of step `l` for a correction, its
//!    child for a recovery): the node's `World` is the snapshot of that state
//!    (its hash is the logged one, checked in debug builds) and carries the
//!    stage's fixed perturbation schedule, so the branch runs under the same
//!    conditions as its siblings. The policy continues until the stage
//!    closes. A failed candidate branch is re-diagnosed, up to
//!    `COACH_ROUNDS_MAX` diagnoses along one lineage.
//! 3. Every completed branch is a rollout with edges from the stage-start
//!    node to its leaf. Successful leaves go to the stage's pool; at most
//!    `RELEASE_MAX` are released as the next stage's parents, one per
//!    decision signature first (near-identical leaves are down-sampled).
//!    When a stage gets no successful leaf, further leaves are released from
//!    the nearest upstream pool that has any (at most `RELAX_MAX` per task);
//!    with none left the task stops there and its later subgoals are not
//!    received.
//!
//! Near-identical, precisely: the decision signature of a leaf is the list of
//! tool calls of its stage that the tool schema accepted (feedback status not
//! `error`), each rendered canonically (`ToolCall::render`: sorted arguments),
//! in order; text turns, malformed output and rejected calls are left out.
//! Two leaves are near-identical when their signatures are equal.
//!
//! A candidate is not executed (its `child` stays empty in the intervention
//! event) when the same action was already taken from the same node (the
//! failed original, a sibling or an earlier candidate), or when a bound
//! would be passed; in the `no-reexec` ablation (`collect_no_reexec`) no
//! candidate is executed. Everything is deterministic: ids in emission order, seeds
//! from (run seed, node id), iteration in id order, no hash maps.

use std::collections::{BTreeSet, VecDeque};
use std::rc::Rc;

use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_replay::{Perturbation, STAGE_STEPS_SLACK};
use magma_schemas::events::{Candidate, CandidateKind, Origin};
use magma_schemas::{Action, FeedbackStatus, canonical_json};
use serde_json::{Value, json};

use crate::coach::{Coach, FailedStage, StageStep, consult, intervention, proposal_raw};
use crate::collect::{NodeRef, TaskRun};
use crate::error::Result;
use crate::plan::PlannedTask;

/// Successful leaves of a stage released as parents of the next one.
pub const RELEASE_MAX: usize = 2;
/// Extra parents released from upstream pools when a stage starves, per task.
pub const RELAX_MAX: usize = 2;
/// Branches (policy samples and executed candidates) per stage of a task.
pub const BRANCHES_PER_STAGE_MAX: usize = 32;
/// Diagnoses along one lineage: a failed branch is diagnosed, a failed
/// corrected branch re-diagnosed, up to this many times.
pub const COACH_ROUNDS_MAX: u32 = 2;
/// Nodes per task tree; a branch starts only if it fits whole.
pub const TREE_NODES_MAX: u64 = 2_000;
/// Bound on `--branching`.
pub const BRANCHING_MAX: u32 = 8;

/// The named limits, as `run.json` records them.
pub fn limits_json() -> Value {
    json!({
        "release_max": RELEASE_MAX,
        "relax_max": RELAX_MAX,
        "branches_per_stage_max": BRANCHES_PER_STAGE_MAX,
        "coach_rounds_max": COACH_ROUNDS_MAX,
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
/// `from_stage` released because stage `starved_stage` got no successful leaf.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Relaxation {
    pub starved_stage: u32,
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
    signature: Vec<String>,
}

/// The decision signature of a branch (see the module doc).
fn signature(path: &Path) -> Vec<String> {
    path.iter()
        .filter_map(|s| match (s.action.tool_call(), &s.outcome.feedback) {
            (Some(c), Some(fb)) if fb.status != FeedbackStatus::Error => Some(c.render()),
            _ => None,
        })
        .collect()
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

impl Tree<'_, '_, '_> {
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

    /// Lets the policy continue `path` until its stage closes; emits the rollout.
    fn finish(&mut self, mut path: Path) -> Result<(Path, StageVerdict)> {
        let verdict = loop {
            let last = path.last().expect("a branch has a step");
            if let Some(v) = &last.outcome.closed {
                break v.clone();
            }
            let node = last.child.clone();
            let (sample, call) = self.tr.sample(&node, 1)?.remove(0);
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

    /// Expands one stage-start node; returns its successful leaves.
    fn expand(&mut self, parent: &NodeRef) -> Result<Vec<Leaf>> {
        self.expand_at(&[], parent)
    }

    /// Expands `parent`, reached from its stage's start by `prefix` (empty
    /// for a stage-start node); returns the successful leaves.
    fn expand_at(&mut self, prefix: &[Rc<Step>], parent: &NodeRef) -> Result<Vec<Leaf>> {
        let mut leaves = Vec::new();
        let mut failed: VecDeque<(Path, StageVerdict, u32)> = VecDeque::new();
        if !self.fits(parent) {
            return Ok(leaves);
        }
        for (sample, call) in self.tr.sample(parent, self.branching)? {
            if !self.fits(parent) {
                break;
            }
            let path = self.begin(prefix, parent, &sample.raw, &sample.action, Origin::PolicySample, Some(call))?;
            let (path, v) = self.finish(path)?;
            self.settle(path, v, 0, &mut leaves, &mut failed);
        }
        while let Some((path, verdict, round)) = failed.pop_front() {
            let Some(coach) = self.coach else { break };
            if round >= COACH_ROUNDS_MAX {
                continue;
            }
            let tools = self.tr.tools.clone();
            let stage = FailedStage {
                tools: &tools,
                steps: path
                    .iter()
                    .map(|s| StageStep { parent: &s.parent, action: &s.action, outcome: &s.outcome, child: &s.child })
                    .collect(),
                verdict: &verdict,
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
                    self.restore_check(parent.id, node, p.kind);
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
            intervention(self.tr, &stage, &coached, candidates)?;
            drop(stage);
            for np in started {
                let (np, v) = self.finish(np)?;
                self.settle(np, v, round + 1, &mut leaves, &mut failed);
            }
        }
        Ok(leaves)
    }

    fn settle(
        &mut self,
        path: Path,
        verdict: StageVerdict,
        round: u32,
        leaves: &mut Vec<Leaf>,
        failed: &mut VecDeque<(Path, StageVerdict, u32)>,
    ) {
        if verdict.success {
            let node = path.last().expect("a branch has a step").child.clone();
            leaves.push(Leaf { signature: signature(&path), node });
        } else {
            failed.push_back((path, verdict, round));
        }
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

/// Takes up to `n` leaves from `pool` (kept in id order): first one per
/// signature not yet released from this pool; then, if none qualified or
/// `relaxed`, further leaves in id order.
fn release(pool: &mut Vec<Leaf>, released: &mut BTreeSet<Vec<String>>, n: usize, relaxed: bool) -> Vec<NodeRef> {
    let mut take: Vec<usize> = Vec::new();
    for (i, leaf) in pool.iter().enumerate() {
        if take.len() == n {
            break;
        }
        if !released.contains(&leaf.signature) && !take.iter().any(|&t| pool[t].signature == leaf.signature) {
            take.push(i);
        }
    }
    if take.is_empty() || relaxed {
        for i in 0..pool.len() {
            if take.len() == n || (!relaxed && !take.is_empty()) {
                break;
            }
            if !take.contains(&i) {
                take.push(i);
            }
        }
    }
    take.sort_unstable();
    let mut out = Vec::new();
    for &i in take.iter().rev() {
        let leaf = pool.remove(i);
        released.insert(leaf.signature);
        out.push(leaf.node);
    }
    out.reverse();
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
    let n = tr.spec.stages_len();
    let mut tree = Tree {
        tr,
        branching: branching.clamp(1, BRANCHING_MAX) as usize,
        coach,
        reexecute,
        tried: std::mem::take(tried),
        stage_branches: vec![0; n],
        report: TreeReport::default(),
    };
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
    let mut tree = Tree {
        tr,
        branching: branching.clamp(1, BRANCHING_MAX) as usize,
        coach,
        reexecute,
        tried: BTreeSet::new(),
        stage_branches: vec![0; n],
        report: TreeReport::default(),
    };
    let mut pools: Vec<Vec<Leaf>> = (0..n).map(|_| Vec::new()).collect();
    let mut released: Vec<BTreeSet<Vec<String>>> = vec![BTreeSet::new(); n];
    let mut relax_left = RELAX_MAX;
    let mut j = 0;
    let mut parents = vec![root.clone()];
    loop {
        let mut new = 0;
        for p in &parents {
            if !tree.fits(p) {
                continue;
            }
            if p.id != root.id {
                tree.tr.stage_started(p)?;
            }
            let leaves = tree.expand(p)?;
            new += leaves.len();
            pools[j].extend(leaves);
        }
        if new > 0 {
            tree.report.stages_completed = tree.report.stages_completed.max(j as u32 + 1);
            if j + 1 == n {
                break;
            }
            parents = release(&mut pools[j], &mut released[j], RELEASE_MAX, false);
            j += 1;
            continue;
        }
        // Stage j starved: relax from the nearest upstream pool.
        let Some(k) = (0..j).rev().find(|&k| !pools[k].is_empty()) else { break };
        if relax_left == 0 {
            break;
        }
        parents = release(&mut pools[k], &mut released[k], relax_left.min(RELEASE_MAX), true);
        relax_left -= parents.len();
        for p in &parents {
            tree.report.relaxed.push(Relaxation { starved_stage: j as u32, from_stage: k as u32, node: p.id });
        }
        j = k + 1;
    }
    Ok(tree.report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leaf(id: u64, sig: &[&str]) -> Leaf {
        let spec = magma_replay::testing::preset(magma_schemas::ScenarioId::PressButton, "even_first", 0, false);
        let node = NodeRef {
            id,
            world: magma_replay::World::new(spec),
            depth: 0,
            messages: Vec::new(),
            message_ids: Vec::new(),
        };
        Leaf { node, signature: sig.iter().map(|s| s.to_string()).collect() }
    }

    fn ids(v: &[NodeRef]) -> Vec<u64> {
        v.iter().map(|n| n.id).collect()
    }

    #[test]
    fn release_prefers_distinct_decisions_and_down_samples_near_identical_leaves() {
        let a = ["press_button(id=\"b2\")", "press_button(id=\"b4\")"];
        let b = ["press_button(id=\"b4\")", "press_button(id=\"b2\")"];
        let mut pool = vec![leaf(1, &a), leaf(2, &a), leaf(3, &b), leaf(4, &a)];
        let mut released = BTreeSet::new();
        assert_eq!(ids(&release(&mut pool, &mut released, RELEASE_MAX, false)), vec![1, 3]);
        // Only near-identical leaves are left: one is still released rather
        // than none, so a stage with successes never starves its successor.
        assert_eq!(ids(&release(&mut pool, &mut released, RELEASE_MAX, false)), vec![2]);
        // Relaxed: whatever is left, up to n.
        let mut pool = vec![leaf(5, &a), leaf(6, &a), leaf(7, &a)];
        assert_eq!(ids(&release(&mut pool, &mut released, 2, true)), vec![5, 6]);
        assert_eq!(ids(&pool.iter().map(|l| l.node.clone()).collect::<Vec<_>>()), vec![7]);
    }

    #[test]
    fn the_signature_keeps_accepted_calls_only() {
        use magma_schemas::{Feedback, chat::render_raw};
        let spec = magma_replay::testing::preset(magma_schemas::ScenarioId::PressButton, "even_first", 0, false);
        let w = magma_replay::World::new(spec);
        let node = NodeRef { id: 0, world: w, depth: 0, messages: Vec::new(), message_ids: Vec::new() };
        let step = |a: Action, fb: Option<Feedback>| {
            let outcome = StepOutcome { valid: true, error: None, feedback: fb, closed: None };
            Rc::new(Step { parent: node.clone(), action: a, outcome, child: node.clone() })
        };
        let press = Action::call("", "press_button", json!({"id": "b2"}));
        let path = vec![
            step(Action::text("Understood."), None),
            step(press.clone(), Some(Feedback::ok("pressed"))),
            step(Action::call("", "press_button", json!({"button": "b2"})), Some(Feedback::error("bad_args", "no"))),
            step(Action::Malformed { raw: render_raw(&press)[..5].to_string() }, Some(Feedback::error("format", "no"))),
        ];
        assert_eq!(signature(&path), vec!["press_button(id=\"b2\")".to_string()]);
    }
}
