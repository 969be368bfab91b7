//! `magma gen --extend`: re-execution from the lake. Expanding logged nodes
//! adds new branches under exactly those nodes, as a new committed batch
//! whose ids do not collide with the run's; `lake check`, `replay verify`
//! and `replay state` on the new nodes pass; the same extension again adds
//! nothing; an unknown run or node is a one-line error that writes nothing.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use magma_schemas::events::{Event, Node, Origin, Transition};
use magma_tests::{assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("extend", name)
}

struct Ids {
    nodes: BTreeMap<u64, Node>,
    transitions: BTreeMap<u64, Transition>,
    calls: BTreeSet<u64>,
    rollouts: BTreeSet<u64>,
    interventions: BTreeSet<u64>,
}

fn ids(evs: &[Event]) -> Ids {
    let mut ix = Ids {
        nodes: BTreeMap::new(),
        transitions: BTreeMap::new(),
        calls: BTreeSet::new(),
        rollouts: BTreeSet::new(),
        interventions: BTreeSet::new(),
    };
    for e in evs {
        match e {
            Event::Node(n) => assert!(ix.nodes.insert(n.node, n.clone()).is_none(), "node {} twice", n.node),
            Event::Transition(t) => {
                ix.transitions.insert(t.child, t.clone());
            }
            Event::ModelCall(m) => assert!(ix.calls.insert(m.call), "call {} twice", m.call),
            Event::Rollout(r) => assert!(ix.rollouts.insert(r.rollout), "rollout {} twice", r.rollout),
            Event::Intervention(i) => assert!(ix.interventions.insert(i.intervention), "intervention twice"),
            _ => {}
        }
    }
    ix
}

#[test]
fn extend_adds_branches_under_the_named_nodes_once() {
    let lake = scratch("extend");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--collector", "magma-gen", "--tasks", "8", "--seed", "2"]);
    assert_eq!(r.code, 0, "{r:?}");
    let before = ids(&magma_tests::run_events(&lake, "g"));
    // A mid-stage node of one task (the parent of a step that did not close
    // its stage) and a stage-start node of another.
    let mid = before.transitions.values().find(|t| !t.stage_closed && t.step > 0).expect("a mid-stage step").node;
    let start = before
        .transitions
        .values()
        .find(|t| t.stage_closed && t.stage_success == Some(true) && t.task != (mid >> 32) as u32)
        .map(|t| t.child)
        .filter(|c| before.transitions.values().any(|t| t.node == *c))
        .expect("a released stage-start node");
    let (m, s) = (mid.to_string(), start.to_string());
    let ext = ["gen", "--lake", l, "--run", "g", "--extend", "--from-node", &m, "--from-node", &s, "--branching", "2"];
    let r = run(BIN, &ext);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("adds"), "{}", r.stdout);
    let after = ids(&magma_tests::run_events(&lake, "g"));
    // Nothing logged before changed; every new id is new.
    for (id, n) in &before.nodes {
        assert_eq!(after.nodes.get(id), Some(n));
    }
    let new: Vec<&Node> = after.nodes.values().filter(|n| !before.nodes.contains_key(&n.node)).collect();
    assert!(!new.is_empty(), "no new node");
    assert!(after.calls.len() > before.calls.len() && after.rollouts.len() > before.rollouts.len());
    // Every new node descends from a named node, or from a coach candidate
    // executed at a step of the stage before it (the coach reads the whole
    // failed stage); each named node got up to B new children.
    let ancestors = |named: u64| {
        let mut out = BTreeSet::new();
        let mut cur = named;
        while let Some(t) = before.transitions.get(&cur) {
            if t.stage_closed {
                break;
            }
            out.insert(t.node);
            cur = t.node;
        }
        out
    };
    let prefix: BTreeSet<u64> = ancestors(mid).union(&ancestors(start)).copied().collect();
    for n in &new {
        let mut cur = n.node;
        loop {
            let p = after.nodes[&cur].parent.expect("a new node is not a root");
            if p == mid || p == start {
                break;
            }
            if before.nodes.contains_key(&p) {
                assert!(prefix.contains(&p), "new node {} hangs under old node {p}", n.node);
                let origin = after.nodes[&cur].origin;
                assert!(
                    matches!(origin, Origin::CoachCorrection | Origin::CoachRecovery),
                    "new node {cur} under old node {p} is a {origin:?}"
                );
                break;
            }
            cur = p;
        }
    }
    for named in [mid, start] {
        // B = 2 samples there; a sample equal to its sibling is logged with
        // the call, not executed again, so one or two new children.
        let children = new.iter().filter(|n| n.parent == Some(named)).count();
        assert!((1..=2).contains(&children), "node {named}: {children} new children");
    }
    let check = run(BIN, &["lake", "check", "--lake", l]);
    assert_eq!(check.code, 0, "{check:?}");
    let verify = run(BIN, &["replay", "verify", "--lake", l, "--run", "g"]);
    assert_eq!(verify.code, 0, "{verify:?}");
    assert!(verify.stdout.contains("every state hash matches"), "{}", verify.stdout);
    assert!(verify.stdout.contains(&format!("{} nodes", after.nodes.len())), "{}", verify.stdout);
    let leaf = new.last().unwrap().node.to_string();
    let state = run(BIN, &["replay", "state", "--lake", l, "--run", "g", "--node", &leaf]);
    assert_eq!(state.code, 0, "{state:?}");
    assert!(state.stdout.contains("matches the log"), "{}", state.stdout);

    // The same extension again (node order does not matter) adds nothing.
    let d = digests(&lake);
    let again =
        ["gen", "--lake", l, "--run", "g", "--extend", "--from-node", &s, "--from-node", &m, "--branching", "2"];
    let r = run(BIN, &again);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("nothing added"), "{}", r.stdout);
    assert_eq!(digests(&lake), d);

    // Errors: one line, nothing written.
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-node", "123456789"]);
    assert_one_line_error(&r, "no node 123456789");
    let r = run(BIN, &["gen", "--lake", l, "--run", "nope", "--extend", "--from-node", &m]);
    assert_one_line_error(&r, "unknown run");
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-node", &m, "--branching", "99"]);
    assert_one_line_error(&r, "--branching");
    assert_eq!(digests(&lake), d);
    let _ = std::fs::remove_dir_all(&lake);
}
