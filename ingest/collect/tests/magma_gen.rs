//! The `magma-gen` collector in memory: every candidate is re-executed from
//! exactly the logged state of the node the diagnosis names (the parent of
//! step `l` for a correction, its child for a recovery), under the
//! perturbation schedule its stage started with; rollouts run from their
//! stage-start node to their leaf; the tree respects its bounds; and two runs
//! give the same events.

use std::collections::BTreeMap;
use std::sync::Arc;

use magma_collect::collect::TaskRun;
use magma_collect::magma_gen::{PARENTS_MIN, RELAX_MAX, RELEASE_MAX, TREE_NODES_MAX, TreeReport, collect_magma_gen};
use magma_collect::plan::Plan;
use magma_lake::batch::VecSink;
use magma_lake::record::Recorder;
use magma_models::coach::OracleCoach;
use magma_models::models::parse_policy;
use magma_models::policy::{NoisyOracle, Profile};
use magma_replay::Data;
use magma_schemas::events::{CandidateKind, Event, Node, Origin, StageStarted, Transition};

const SEED: u64 = 3;

/// Runs the collector on `n` round-robin tasks; the events and reports.
fn collect(n: u32, branching: u32, coach: &OracleCoach) -> (Vec<Event>, Vec<TreeReport>) {
    let policy = parse_policy("noisy-oracle:small").unwrap();
    let mut sink = VecSink::default();
    let mut reports = Vec::new();
    for t in Plan::round_robin(n).tasks() {
        let spec = Arc::new(t.spec(SEED, true, Data::embedded()).unwrap());
        let mut rec = Recorder::new("r", t.index, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, SEED, policy.as_ref());
        reports.push(collect_magma_gen(&mut tr, &t, branching, Some(coach)).unwrap());
    }
    (sink.0.into_iter().map(|(_, e)| e).collect(), reports)
}

/// The tree most tests read: 28 tasks (every scenario four times), B = 2,
/// the default (fallible) oracle coach; collected once.
fn shared() -> &'static (Vec<Event>, Vec<TreeReport>) {
    static TREE: std::sync::OnceLock<(Vec<Event>, Vec<TreeReport>)> = std::sync::OnceLock::new();
    TREE.get_or_init(|| collect(SHARED_TASKS, 2, &OracleCoach::default()))
}

const SHARED_TASKS: u32 = 28;

struct Log {
    nodes: BTreeMap<u64, Node>,
    /// child -> transition
    into: BTreeMap<u64, Transition>,
    stages: BTreeMap<u64, StageStarted>,
}

fn index(events: &[Event]) -> Log {
    let mut log = Log { nodes: BTreeMap::new(), into: BTreeMap::new(), stages: BTreeMap::new() };
    for e in events {
        match e {
            Event::Node(n) => {
                log.nodes.insert(n.node, n.clone());
            }
            Event::Transition(t) => {
                log.into.insert(t.child, t.clone());
            }
            Event::StageStarted(s) => {
                log.stages.insert(s.node, s.clone());
            }
            _ => {}
        }
    }
    log
}

/// The transitions of the stage that ends at `leaf`, stage start first.
fn stage_path(log: &Log, leaf: u64) -> Vec<&Transition> {
    let mut out = Vec::new();
    let mut cur = leaf;
    while let Some(t) = log.into.get(&cur) {
        out.push(t);
        if t.step == 0 {
            break;
        }
        cur = t.node;
    }
    out.reverse();
    out
}

#[test]
fn candidates_start_from_the_logged_parent_state_under_the_stage_perturbations() {
    let (events, reports) = shared();
    let log = index(events);
    let mut checked = 0;
    let mut perturbed = 0;
    for r in reports.iter().flat_map(|r| &r.reexecutions) {
        let node = &log.nodes[&r.node];
        assert_eq!(node.state_hash, r.state_hash, "node {}: re-executed from another state than logged", r.node);
        let stage = &log.stages[&r.stage_start];
        assert_eq!(node.stage, stage.stage);
        assert_eq!(
            serde_json::to_value(&r.perturbations).unwrap(),
            stage.perturbations,
            "node {}: re-executed under other perturbations than its stage's",
            r.node
        );
        perturbed += usize::from(!r.perturbations.is_empty());
        checked += 1;
    }
    assert!(checked >= 10, "only {checked} re-executions");
    assert!(perturbed > 0, "no re-execution under a non-empty perturbation schedule");
}

#[test]
fn candidates_run_from_the_diagnosed_step_and_are_logged_with_their_origin() {
    let (events, _) = shared();
    let log = index(events);
    let mut executed = 0;
    for e in events {
        let Event::Intervention(iv) = e else { continue };
        let path = stage_path(&log, iv.leaf);
        assert_eq!(path.last().unwrap().child, iv.leaf);
        assert!(path.last().unwrap().stage_closed);
        assert_eq!(path.last().unwrap().stage_success, Some(false), "the coach only reads failed stages");
        let l = iv.diagnosed_step as usize;
        let at = path[l];
        assert_eq!(at.step as usize, l);
        assert_eq!(iv.model_calls.len(), 2);
        for c in &iv.candidates {
            let expected = match c.kind {
                CandidateKind::Correction => at.node,
                CandidateKind::Recovery => at.child,
            };
            assert_eq!(
                c.node, expected,
                "intervention {}: candidate {:?} from the wrong node",
                iv.intervention, c.kind
            );
            let Some(child) = c.child else { continue };
            executed += 1;
            let t = &log.into[&child];
            assert_eq!(t.node, c.node);
            assert_eq!(t.action, c.action);
            assert_eq!(t.model_call, Some(iv.model_calls[1]), "the transition names the correction call");
            let origin = match c.kind {
                CandidateKind::Correction => Origin::CoachCorrection,
                CandidateKind::Recovery => Origin::CoachRecovery,
            };
            assert_eq!(log.nodes[&child].origin, origin);
        }
    }
    assert!(executed >= 10, "only {executed} executed candidates");
}

#[test]
fn rollouts_run_from_the_stage_start_to_a_closed_leaf() {
    let (events, reports) = shared();
    let log = index(events);
    let mut edges: BTreeMap<u64, Vec<(u64, u64)>> = BTreeMap::new();
    for e in events {
        if let Event::RolloutEdge(x) = e {
            edges.entry(x.rollout).or_default().push((x.node, x.child));
        }
    }
    let mut coached = 0;
    for e in events {
        let Event::Rollout(r) = e else { continue };
        let es = &edges[&r.rollout];
        assert_eq!(es.first().unwrap().0, r.root);
        assert_eq!(es.last().unwrap().1, r.leaf);
        assert!(es.windows(2).all(|w| w[0].1 == w[1].0), "rollout {} is not a path", r.rollout);
        assert!(log.stages.contains_key(&r.root), "rollout {} does not start at a stage start", r.rollout);
        let last = &log.into[&r.leaf];
        assert!(last.stage_closed);
        assert_eq!(last.stage_success, Some(r.success));
        assert_eq!(es.len() as u32, r.steps);
        coached += usize::from(es.iter().any(|(_, c)| log.nodes[c].origin != Origin::PolicySample));
    }
    assert!(coached > 0, "no rollout through a coach candidate");
    for (r, e) in reports.iter().zip(Plan::round_robin(SHARED_TASKS).tasks()) {
        let nodes = log.nodes.values().filter(|n| magma_schemas::events::task_of_id(n.node) == e.index).count();
        assert!(nodes as u64 <= TREE_NODES_MAX);
        assert!(r.stages_completed as usize <= e.spec(SEED, true, Data::embedded()).unwrap().stages_len());
    }
    // Stage-wise release: at most RELEASE_MAX stage starts per stage and
    // expansion of the stage before it (one, plus one per relaxed lineage),
    // plus the relaxed parents themselves.
    let mut starts: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for s in log.stages.values() {
        *starts.entry((s.task, s.stage)).or_default() += 1;
    }
    for ((task, stage), n) in starts {
        let relaxed = reports[task as usize].relaxed.len();
        assert!(n <= RELEASE_MAX * (1 + relaxed) + relaxed, "task {task} stage {stage}: {n} stage starts");
    }
}

#[test]
fn the_collector_is_deterministic_and_the_coach_changes_the_tree() {
    let (a, _) = collect(7, 1, &OracleCoach::default());
    let (b, _) = collect(7, 1, &OracleCoach::default());
    assert_eq!(a, b);
    let (c, _) = collect(7, 1, &OracleCoach { p_wrong_step: 1.0, p_useless: 1.0 });
    assert_ne!(a, c, "coach fallibility must show in the tree");
}

#[test]
fn a_stage_short_of_parents_relaxes_and_a_task_without_success_stops() {
    let (events, reports) = shared();
    let log = index(events);
    let mut relaxed_tasks = 0;
    for (task, r) in reports.iter().enumerate() {
        let task = task as u32;
        let mine = |e: &&Event| match e {
            Event::StageStarted(s) => s.task == task,
            Event::Rollout(x) => x.task == task,
            _ => false,
        };
        let evs: Vec<&Event> = events.iter().filter(mine).collect();
        let last_started = evs
            .iter()
            .filter_map(|e| match e {
                Event::StageStarted(s) => Some(s.stage),
                _ => None,
            })
            .max()
            .unwrap();
        // No later subgoal is received without a success in the one before.
        assert!(last_started <= r.stages_completed, "task {task}: stage {last_started} started");
        assert!(r.relaxed.len() <= RELAX_MAX);
        for x in &r.relaxed {
            relaxed_tasks += usize::from(std::ptr::eq(x, &r.relaxed[0]));
            // The released node is a successful leaf of an earlier stage
            // (the short stage's own predecessor, or upstream of it), not
            // expanded before it was released.
            assert!(x.from_stage < x.short_stage);
            assert_eq!(log.nodes[&x.node].stage, x.from_stage + 1);
            let at = evs
                .iter()
                .position(|e| matches!(e, Event::StageStarted(s) if s.node == x.node))
                .expect("a relaxed parent is expanded");
            assert!(
                evs[..at].iter().any(|e| matches!(e, Event::Rollout(o) if o.leaf == x.node && o.success)),
                "task {task}: relaxed node {} is not a successful leaf",
                x.node
            );
            assert!(!evs[..at].iter().any(|e| matches!(e, Event::StageStarted(s) if s.node == x.node)));
            // The short stage had received fewer than PARENTS_MIN parents
            // before the relaxation released this one.
            let before =
                evs[..at].iter().filter(|e| matches!(e, Event::StageStarted(s) if s.stage == x.short_stage)).count();
            assert!(before < PARENTS_MIN, "task {task}: stage {} had {before} parents", x.short_stage);
        }
    }
    assert!(relaxed_tasks > 0, "no task relaxed");
}

/// A profile with only the named probabilities set.
fn profile(set: &[(&str, f64)]) -> NoisyOracle {
    let mut p = Profile::small();
    p.name = "t".into();
    for n in Profile::PROBABILITIES {
        p.set(n, 0.0);
    }
    for (n, v) in set {
        p.set(n, *v);
    }
    NoisyOracle { profile: p }
}

/// `collect` with a policy of the test's own.
fn collect_with(n: u32, branching: u32, policy: &NoisyOracle, coach: &OracleCoach) -> (Vec<Event>, Vec<TreeReport>) {
    let mut sink = VecSink::default();
    let mut reports = Vec::new();
    for t in Plan::round_robin(n).tasks() {
        let spec = Arc::new(t.spec(SEED, true, Data::embedded()).unwrap());
        let mut rec = Recorder::new("r", t.index, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, SEED, policy);
        reports.push(collect_magma_gen(&mut tr, &t, branching, Some(coach)).unwrap());
    }
    (sink.0.into_iter().map(|(_, e)| e).collect(), reports)
}

#[test]
fn b_samples_at_every_expanded_state_and_each_distinct_action_is_a_branch() {
    let (events, _) = shared();
    let log = index(events);
    let mut policy_calls: BTreeMap<u64, usize> = BTreeMap::new();
    for e in events {
        if let Event::ModelCall(c) = e
            && c.role == magma_schemas::events::Role::Policy
        {
            *policy_calls.entry(c.node).or_default() += 1;
        }
    }
    let mut children: BTreeMap<u64, Vec<&Transition>> = BTreeMap::new();
    for t in log.into.values() {
        if log.nodes[&t.child].origin == Origin::PolicySample {
            children.entry(t.node).or_default().push(t);
        }
    }
    let mut branched = 0;
    for (node, ts) in &children {
        // Every state the policy acted in was expanded with B = 2 samples,
        // once.
        assert_eq!(policy_calls.get(node), Some(&2), "node {node}");
        let mut actions: Vec<String> = ts.iter().map(|t| serde_json::to_string(&t.action).unwrap()).collect();
        let n = actions.len();
        actions.sort();
        actions.dedup();
        assert_eq!(actions.len(), n, "node {node}: the same action executed twice");
        branched += usize::from(n > 1 && log.nodes[node].depth > 0 && !log.stages.contains_key(node));
    }
    assert!(branched > 10, "only {branched} states inside a stage branched");
}

#[test]
fn the_coach_diagnoses_again_while_the_budget_allows() {
    // A policy wrong at every decision, the same way every time, and a
    // coach that is never wrong: each consultation fixes one decision, so a
    // stage of n decisions needs n diagnoses along one lineage.
    let policy = profile(&[("p_persist", 1.0)]);
    let (events, reports) = collect_with(7, 1, &policy, &OracleCoach::infallible());
    let log = index(&events);
    let mut deepest = 0;
    for e in &events {
        let Event::Rollout(r) = e else { continue };
        if !r.success {
            continue;
        }
        let corrections =
            stage_path(&log, r.leaf).iter().filter(|t| log.nodes[&t.child].origin == Origin::CoachCorrection).count();
        deepest = deepest.max(corrections);
    }
    assert!(deepest >= 3, "no successful branch with more than {deepest} corrections");
    assert!(reports.iter().any(|r| r.stages_completed > 0));
}

#[test]
fn a_recovery_after_an_ignored_execution_failure_can_complete_its_stage() {
    // Blind to failed executions and wrong at every other decision, the
    // same way every time: after a failed grasp the policy puts anyway,
    // then errs again. The correction replaces the put; the recovery keeps
    // it and grasps again from the state it left, one step more, which the
    // perturbed stage's recovery allowance grants; later errors are
    // corrected in turn. Some recovery must lie on a successful rollout.
    let policy = profile(&[("p_blind", 1.0), ("p_persist", 1.0)]);
    let (events, _) = collect_with(28, 1, &policy, &OracleCoach::infallible());
    let log = index(&events);
    let mut ok_edges = std::collections::BTreeSet::new();
    let mut successful = std::collections::BTreeSet::new();
    for e in &events {
        match e {
            Event::Rollout(r) if r.success => {
                successful.insert(r.rollout);
            }
            Event::RolloutEdge(x) if successful.contains(&x.rollout) => {
                ok_edges.insert(x.child);
            }
            _ => {}
        }
    }
    let recoveries: Vec<&Node> = log.nodes.values().filter(|n| n.origin == Origin::CoachRecovery).collect();
    let validated = recoveries.iter().filter(|n| ok_edges.contains(&n.node)).count();
    assert!(validated > 0, "none of {} executed recoveries completed its stage", recoveries.len());
}

/// Delegates to the noisy oracle and keeps the chat of every sampled call.
struct Recording {
    inner: Box<dyn magma_models::policy::Policy>,
    chats: std::sync::Mutex<Vec<Vec<magma_schemas::chat::ChatMessage>>>,
}

impl magma_models::policy::Policy for Recording {
    fn model(&self) -> String {
        self.inner.model()
    }
    fn sample(
        &self,
        req: &magma_models::policy::PolicyRequest<'_>,
        n: usize,
        seed: u64,
    ) -> Vec<magma_models::policy::Sample> {
        let samples = self.inner.sample(req, n, seed);
        self.chats.lock().unwrap().extend(std::iter::repeat_n(req.messages.to_vec(), samples.len()));
        samples
    }
}

#[test]
fn every_policy_call_names_exactly_the_chat_the_policy_was_given_each_message_logged_once() {
    let policy = Recording { inner: parse_policy("noisy-oracle:small").unwrap(), chats: Default::default() };
    let mut sink = VecSink::default();
    for t in Plan::round_robin(14).tasks() {
        let spec = Arc::new(t.spec(SEED, true, Data::embedded()).unwrap());
        let mut rec = Recorder::new("r", t.index, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, SEED, &policy);
        collect_magma_gen(&mut tr, &t, 2, Some(&OracleCoach::default())).unwrap();
    }
    let mut messages = BTreeMap::new();
    let mut calls = Vec::new();
    for (_, e) in &sink.0 {
        match e {
            Event::ChatMessage(m) => {
                assert!(messages.insert(m.message, m.clone()).is_none(), "message {} twice", m.message)
            }
            Event::ModelCall(c) if c.role == magma_schemas::events::Role::Policy => calls.push(c.clone()),
            _ => {}
        }
    }
    let chats = policy.chats.into_inner().unwrap();
    assert_eq!(calls.len(), chats.len());
    assert!(calls.len() > 300, "{} calls", calls.len());
    let mut depth_max = 0;
    for (c, chat) in calls.iter().zip(&chats) {
        let named: Vec<_> = c.messages.iter().map(|id| &messages[id]).collect();
        for (i, m) in named.iter().enumerate() {
            assert_eq!(m.position as usize, i, "call {}", c.call);
            assert_eq!(m.task, c.task);
        }
        let named: Vec<_> = named.into_iter().map(|m| m.chat.clone()).collect();
        assert_eq!(&named, chat, "call {}", c.call);
        // The stand-in's request is its parameters; the chat is not repeated there.
        assert_eq!(c.request["model"], "noisy-oracle:small");
        assert!(c.request.get("messages").is_none());
        depth_max = depth_max.max(chat.len());
    }
    // Deep chats share their prefixes: far fewer messages than call entries.
    let entries: usize = calls.iter().map(|c| c.messages.len()).sum();
    assert!(depth_max > 10 && messages.len() * 3 < entries, "{} messages, {entries} entries", messages.len());
}
