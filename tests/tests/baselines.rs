//! The `expert` and `no-coach` collectors through the CLI: expert with
//! `--branching 1` is one rollout per task that stops at the first failed
//! stage; with `--branching 2` it is the magma-gen tree without a coach
//! (two branches from one node, no interventions); `no-coach` has no
//! interventions, is Best-of-N with the small policy (retries, no
//! branching) and records `coach = "none"` even when `--coach oracle` is
//! given. Every lake passes `lake check` and `replay verify`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magma_schemas::events::{Event, Origin, Role};
use magma_tests::{assert_one_line_error, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("baselines", name)
}

/// Collects run `t` into `lake`, checks and verifies it; returns its events
/// and its `run.json` config.
fn collect(lake: &Path, extra: &[&str]) -> (Vec<Event>, serde_json::Value) {
    let mut args = vec!["--tasks", "14", "--seed", "3"];
    args.extend_from_slice(extra);
    let evs = magma_tests::gen_checked(BIN, lake, "t", &args);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lake.join("runs/t/run.json")).unwrap()).unwrap();
    let cfg = cfg.get("config").cloned().unwrap_or(cfg);
    (evs, cfg)
}

fn no_coach_at_all(evs: &[Event]) {
    assert!(!evs.iter().any(|e| matches!(e, Event::Intervention(_))), "an intervention");
    assert!(
        evs.iter().all(|e| match e {
            Event::ModelCall(m) => m.role == Role::Policy,
            Event::Node(n) => matches!(n.origin, Origin::Root | Origin::PolicySample),
            _ => true,
        }),
        "a coach call or a non-policy node"
    );
}

/// Child transitions per node.
fn children(evs: &[Event]) -> BTreeMap<u64, usize> {
    let mut out = BTreeMap::new();
    for e in evs {
        if let Event::Transition(t) = e {
            *out.entry(t.node).or_default() += 1;
        }
    }
    out
}

#[test]
fn expert_with_b1_is_one_rollout_per_task_that_stops_at_the_first_failure() {
    let lake = scratch("expert1");
    let (evs, cfg) = collect(&lake, &["--collector", "expert", "--policy", "noisy-oracle:large"]);
    no_coach_at_all(&evs);
    assert!(children(&evs).values().all(|&n| n == 1), "a node with two children");
    let mut per_task: BTreeMap<u32, Vec<(u32, bool)>> = BTreeMap::new();
    for e in &evs {
        if let Event::Rollout(r) = e {
            per_task.entry(r.task).or_default().push((r.stage, r.success));
        }
    }
    assert_eq!(per_task.len(), 14);
    for (task, rs) in &per_task {
        for (k, &(stage, ok)) in rs.iter().enumerate() {
            assert_eq!(stage, k as u32, "task {task}: {rs:?}");
            assert!(ok || k + 1 == rs.len(), "task {task} continued after a failed stage: {rs:?}");
        }
    }
    assert_eq!(cfg["collector"], "expert", "{cfg}");
    assert_eq!(cfg["policy"], "noisy-oracle:large");
    assert_eq!(cfg["branching"], 1);
    assert_eq!(cfg["coach"], "none");
    assert!(cfg.get("limits").is_none(), "{cfg}");
    let _ = std::fs::remove_dir_all(&lake);
}

#[test]
fn expert_with_b2_is_the_tree_without_a_coach() {
    let lake = scratch("expert2");
    let (evs, cfg) = collect(&lake, &["--collector", "expert", "--branching", "2", "--policy", "noisy-oracle:large"]);
    no_coach_at_all(&evs);
    assert!(children(&evs).values().any(|&n| n >= 2), "no node with two branches");
    assert_eq!(cfg["collector"], "expert", "{cfg}");
    assert_eq!(cfg["branching"], 2);
    assert_eq!(cfg["coach"], "none");
    assert_eq!(cfg["limits"]["release_max"], 2, "{cfg}");
    let _ = std::fs::remove_dir_all(&lake);
}

#[test]
fn no_coach_is_best_of_n_with_the_small_policy_whatever_coach_says() {
    let lake = scratch("nocoach");
    let (evs, cfg) = collect(&lake, &["--collector", "no-coach", "--coach", "oracle"]);
    assert!(!evs.iter().any(|e| matches!(e, Event::Intervention(_))), "an intervention");
    assert!(
        evs.iter().all(|e| match e {
            Event::ModelCall(m) => m.role == Role::Policy,
            Event::Node(n) => matches!(n.origin, Origin::Root | Origin::PolicySample | Origin::Retry),
            _ => true,
        }),
        "a coach call or a node neither sampled nor retried"
    );
    // Best-of-N's shape: retries from the stage start, never two samples
    // of one node.
    let mut sampled: BTreeMap<u64, usize> = BTreeMap::new();
    for e in &evs {
        if let Event::Node(n) = e
            && n.origin == Origin::PolicySample
        {
            *sampled.entry(n.parent.unwrap()).or_default() += 1;
        }
    }
    assert!(sampled.values().all(|&n| n == 1), "a node with two sampled children");
    let retried = evs.iter().any(|e| matches!(e, Event::Node(n) if n.origin == Origin::Retry));
    assert!(retried, "no retry");
    assert_eq!(cfg["collector"], "no-coach", "{cfg}");
    assert_eq!(cfg["policy"], "noisy-oracle:small", "{cfg}");
    assert_eq!(cfg["coach"], "none", "{cfg}");
    assert!(cfg.get("coach_params").is_none(), "{cfg}");
    assert_eq!(cfg["best_of_n"], magma_collect::baselines::BEST_OF_N, "{cfg}");
    let started = evs.iter().find_map(|e| match e {
        Event::RunStarted(r) => Some(r.clone()),
        _ => None,
    });
    assert_eq!(started.unwrap().coach, "none");
    let _ = std::fs::remove_dir_all(&lake);
    // It retries; it does not branch.
    let bad = scratch("nocoach-b2");
    let l = bad.to_str().unwrap();
    let r =
        run(BIN, &["gen", "--lake", l, "--run", "x", "--tasks", "2", "--collector", "no-coach", "--branching", "2"]);
    assert_one_line_error(&r, "no --branching");
    assert!(!bad.exists(), "a refused gen created {}", bad.display());
}

#[test]
fn expert_takes_no_coach() {
    let lake = scratch("bad");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "x", "--tasks", "2", "--collector", "expert", "--coach", "oracle"]);
    assert_one_line_error(&r, "expert");
    assert!(!lake.exists(), "a refused gen created {}", lake.display());
}
