//! The `cleaner` and `autotraj` baselines and the `no-reexec` ablation
//! through the CLI: their interventions are well-formed for the query layer
//! (cleaner: one executed replacement at the step where an interface-level
//! error became visible; autotraj and no-reexec: candidates never executed,
//! `leaf` a failed rollout leaf, `diagnosed_step` on its path; autotraj's
//! one repair call and the rest of its corrected remainder as repair
//! steps with the chat the coach imagined), every lake
//! passes `lake check` and `replay verify`, and the lake's bytes do not
//! depend on `--jobs`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use magma_schemas::events::{CandidateKind, Event, Intervention, Node, Origin, Role, Rollout, Transition};
use magma_tests::{assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("repair", name)
}

/// Collects run `t` with `--jobs jobs`, checks and verifies it; returns its events.
fn collect(lake: &Path, jobs: &str, extra: &[&str]) -> Vec<Event> {
    let mut args = vec!["--tasks", "21", "--seed", "5", "--jobs", jobs];
    args.extend_from_slice(extra);
    magma_tests::gen_checked(BIN, lake, "t", &args)
}

/// Collects with `--jobs 1` and `--jobs 2` into two lakes, asserts equal
/// bytes, and returns the events.
fn collect_both(name: &str, extra: &[&str]) -> Vec<Event> {
    let (a, b) = (scratch(&format!("{name}-j1")), scratch(&format!("{name}-j2")));
    let evs = collect(&a, "1", extra);
    collect(&b, "2", extra);
    assert_eq!(digests(&a), digests(&b), "{name}: the lake depends on --jobs");
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
    evs
}

struct Index {
    nodes: BTreeMap<u64, Node>,
    /// child -> transition
    transitions: BTreeMap<u64, Transition>,
    rollouts: Vec<Rollout>,
    /// (node, child) edges of every rollout
    edges: BTreeSet<(u64, u64)>,
    interventions: Vec<Intervention>,
    roles: BTreeMap<u64, Role>,
}

fn index(evs: &[Event]) -> Index {
    let mut ix = Index {
        nodes: BTreeMap::new(),
        transitions: BTreeMap::new(),
        rollouts: Vec::new(),
        edges: BTreeSet::new(),
        interventions: Vec::new(),
        roles: BTreeMap::new(),
    };
    for e in evs {
        match e {
            Event::Node(n) => {
                ix.nodes.insert(n.node, n.clone());
            }
            Event::Transition(t) => {
                ix.transitions.insert(t.child, t.clone());
            }
            Event::Rollout(r) => ix.rollouts.push(r.clone()),
            Event::RolloutEdge(x) => {
                ix.edges.insert((x.node, x.child));
            }
            Event::Intervention(i) => ix.interventions.push(i.clone()),
            Event::ModelCall(m) => {
                ix.roles.insert(m.call, m.role);
            }
            _ => {}
        }
    }
    ix
}

/// Checks an intervention whose candidates were never executed: `leaf` is a
/// failed rollout's leaf, `diagnosed_step` a step of that rollout's stage
/// on the leaf's path, a correction sits at the parent of that step and a
/// recovery at its child.
fn unexecuted_labels_are_well_formed(ix: &Index, roles_want: &[Role]) {
    assert!(!ix.interventions.is_empty(), "no intervention");
    for iv in &ix.interventions {
        let r = ix.rollouts.iter().find(|r| r.leaf == iv.leaf).expect("the leaf ends a rollout");
        assert!(!r.success, "{iv:?}: a successful leaf");
        assert_eq!(r.stage, iv.stage);
        // The leaf's path within the stage, in order.
        let mut path = Vec::new();
        let mut cur = iv.leaf;
        while cur != r.root {
            let t = &ix.transitions[&cur];
            path.push(t.clone());
            cur = t.node;
        }
        path.reverse();
        let l = iv.diagnosed_step as usize;
        assert!(l < path.len(), "{iv:?}: step {l} of a {}-step stage", path.len());
        assert_eq!(path[l].step, iv.diagnosed_step);
        assert!(!iv.candidates.is_empty());
        for c in &iv.candidates {
            assert_eq!(c.child, None, "{iv:?}: an executed candidate");
            let want = match c.kind {
                CandidateKind::Correction => path[l].node,
                CandidateKind::Recovery => path[l].child,
            };
            assert_eq!(c.node, want, "{iv:?}");
        }
        let roles: Vec<Role> = iv.model_calls.iter().map(|c| ix.roles[c]).collect();
        assert_eq!(roles, roles_want);
    }
    assert!(
        ix.nodes.values().all(|n| matches!(n.origin, Origin::Root | Origin::PolicySample)),
        "a node that is not the policy's"
    );
}

#[test]
fn cleaner_replaces_the_step_where_an_error_became_visible_and_relaunches() {
    let evs = collect_both("cleaner", &["--collector", "cleaner", "--policy", "noisy-oracle:small"]);
    let ix = index(&evs);
    assert!(!ix.interventions.is_empty(), "no replacement");
    for iv in &ix.interventions {
        assert_eq!(iv.candidates.len(), 1, "{iv:?}");
        let c = &iv.candidates[0];
        assert_eq!(c.kind, CandidateKind::Correction);
        let child = c.child.expect("a replacement is executed");
        assert_eq!(ix.nodes[&child].origin, Origin::Replacement);
        assert_eq!(ix.nodes[&child].parent, Some(c.node));
        // The erroneous step: a sibling of the replacement, visible error,
        // in no rollout; the replacement is.
        let bad = &ix.transitions[&iv.leaf];
        assert_eq!(bad.node, c.node);
        assert_eq!(bad.step, iv.diagnosed_step);
        let class = bad.failure_class.expect("the erroneous step carries its error");
        assert!(class.is_interface_level(), "{class:?} is not detectable");
        assert_eq!(iv.failure_class, Some(class));
        assert!(!ix.edges.contains(&(bad.node, bad.child)), "the replaced step is in a rollout");
        assert!(ix.edges.contains(&(c.node, child)), "the replacement is in no rollout");
        let roles: Vec<Role> = iv.model_calls.iter().map(|c| ix.roles[c]).collect();
        assert_eq!(roles, vec![Role::CoachCorrection]);
    }
    // At most CLEANER_ATTEMPTS attempts (rollouts) per task and stage, at
    // most one replacement per attempt, and a task stops at a stage whose
    // attempts all failed.
    let mut attempts: BTreeMap<(u32, u32), (u32, bool)> = BTreeMap::new();
    for r in &ix.rollouts {
        let e = attempts.entry((r.task, r.stage)).or_default();
        e.0 += 1;
        e.1 |= r.success;
    }
    for ((task, stage), (n, ok)) in &attempts {
        assert!(*n <= magma_collect::repair::CLEANER_ATTEMPTS, "task {task} stage {stage}: {n} attempts");
        if !ok {
            assert!(!attempts.contains_key(&(*task, stage + 1)), "task {task} went on after stage {stage}");
        }
    }
    let mut per_rollout_root: BTreeMap<(u32, u32), usize> = BTreeMap::new();
    for iv in &ix.interventions {
        *per_rollout_root.entry((iv.task, iv.stage)).or_default() += 1;
    }
    for (k, n) in per_rollout_root {
        assert!(n as u32 <= attempts[&k].0, "{k:?}: more replacements than attempts");
    }
    assert!(ix.nodes.values().any(|n| n.origin == Origin::Retry), "no relaunch");
}

#[test]
fn autotraj_repairs_each_failed_expert_trajectory_once_without_executing() {
    let evs = collect_both("autotraj", &["--collector", "autotraj", "--policy", "noisy-oracle:large"]);
    let ix = index(&evs);
    // One call per repair, one candidate: the remainder's first action.
    unexecuted_labels_are_well_formed(&ix, &[Role::CoachRepair]);
    for iv in &ix.interventions {
        assert_eq!(iv.candidates.len(), 1, "{iv:?}");
        assert_eq!(iv.candidates[0].kind, CandidateKind::Correction);
    }
    // The rest of the remainder: positions 1, 2, ... at the correction's
    // node, each prompt the one before plus the previous repaired turn and
    // its imagined feedback, starting with the correction's own turn.
    let mut steps: BTreeMap<u64, Vec<magma_schemas::events::RepairStep>> = BTreeMap::new();
    for e in &evs {
        if let Event::RepairStep(r) = e {
            steps.entry(r.intervention).or_default().push(r.clone());
        }
    }
    assert!(!steps.is_empty(), "no repair went past its first action");
    for iv in &ix.interventions {
        let Some(rs) = steps.get(&iv.intervention) else { continue };
        let c = &iv.candidates[0];
        for (i, r) in rs.iter().enumerate() {
            assert_eq!(r.position as usize, i + 1);
            assert_eq!((r.node, r.stage, r.task), (c.node, iv.stage, iv.task));
            let first = &r.prompt[0];
            assert_eq!(first.role, "assistant");
            assert_eq!(
                first,
                &magma_schemas::chat::action_message(
                    &c.action,
                    "",
                    &first.tool_calls.first().map_or(String::new(), |t| t.id.clone())
                ),
                "{r:?}"
            );
            if i > 0 {
                assert!(r.prompt.starts_with(&rs[i - 1].prompt) && r.prompt.len() > rs[i - 1].prompt.len());
            }
        }
    }
    // One rollout per stage reached, stopping at the first failure, which
    // gets exactly one repair.
    let failed: BTreeSet<u64> = ix.rollouts.iter().filter(|r| !r.success).map(|r| r.leaf).collect();
    let repaired: Vec<u64> = ix.interventions.iter().map(|i| i.leaf).collect();
    assert_eq!(repaired.iter().copied().collect::<BTreeSet<_>>(), failed);
    assert_eq!(repaired.len(), failed.len(), "a trajectory repaired twice");
    let tasks_failed: BTreeSet<u32> = ix.rollouts.iter().filter(|r| !r.success).map(|r| r.task).collect();
    assert_eq!(tasks_failed.len(), failed.len(), "a task with two failed stages");
}

#[test]
fn no_reexec_keeps_the_coach_proposals_as_labels() {
    let evs = collect_both("noreexec", &["--collector", "no-reexec", "--branching", "2"]);
    let ix = index(&evs);
    unexecuted_labels_are_well_formed(&ix, &[Role::CoachDiagnosis, Role::CoachCorrection]);
    let cfg = evs.iter().find_map(|e| match e {
        Event::RunStarted(r) => Some(r.clone()),
        _ => None,
    });
    let cfg = cfg.expect("run started");
    assert_eq!(cfg.coach, "oracle");
    assert_eq!(cfg.config["limits"]["release_max"], 2);
}

#[test]
fn correcting_collectors_need_a_coach() {
    let lake = scratch("usage");
    let l = lake.to_str().unwrap();
    for (c, needle) in [("cleaner", "cleaner"), ("autotraj", "autotraj"), ("no-reexec", "no-reexec")] {
        let r = run(BIN, &["gen", "--lake", l, "--run", "u", "--collector", c, "--coach", "none", "--tasks", "2"]);
        assert_one_line_error(&r, needle);
    }
    let r = run(BIN, &["gen", "--lake", l, "--run", "u", "--collector", "cleaner", "--branching", "2", "--tasks", "2"]);
    assert_one_line_error(&r, "--branching");
    assert!(!lake.join("runs/u").exists(), "a refused run wrote something");
    let _ = std::fs::remove_dir_all(&lake);
}
