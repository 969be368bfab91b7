//! SQL meets replay. `gen --extend --from-sql` re-executes exactly the nodes
//! a query returns (every state a failed grasp led to), once; `lake check`
//! and `replay verify` pass after it and the same call again adds nothing;
//! a query that does not parse, has no `node` column, names another run or
//! nodes that do not exist is one line of error and writes nothing.
//! `replay_state(run, node)` in SQL is byte for byte what `magma replay
//! state --json` prints, over hundreds of nodes, and `replay_hash` is the
//! logged hash of every node.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use magma_schemas::events::{Event, Node, Origin, Transition};
use magma_tests::{assert_one_line_error, digests, query_json, run, run_events};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("sql-replay", name)
}

fn generate(lake: &Path, run_name: &str, args: &[&str]) {
    let l = lake.to_str().unwrap();
    let mut all = vec!["gen", "--lake", l, "--run", run_name];
    all.extend_from_slice(args);
    let r = run(BIN, &all);
    assert_eq!(r.code, 0, "{r:?}");
}

fn tree(lake: &Path, run_name: &str) -> (BTreeMap<u64, Node>, BTreeMap<u64, Transition>) {
    let (mut nodes, mut transitions) = (BTreeMap::new(), BTreeMap::new());
    for e in run_events(lake, run_name) {
        match e {
            Event::Node(n) => {
                nodes.insert(n.node, n);
            }
            Event::Transition(t) => {
                transitions.insert(t.child, t);
            }
            _ => {}
        }
    }
    (nodes, transitions)
}

const FAILED_GRASPS: &str = "SELECT run, child AS node FROM transitions
    WHERE run = 'g' AND feedback_code = 'grasp_failed' ORDER BY child";

#[test]
fn from_sql_extends_the_nodes_the_query_returns_once() {
    let lake = scratch("from-sql");
    let l = lake.to_str().unwrap();
    generate(&lake, "g", &["--collector", "magma-gen", "--tasks", "28", "--seed", "3"]);
    // A second run, so that node ids are ambiguous without `run`.
    generate(&lake, "r", &["--collector", "rollout", "--tasks", "7", "--seed", "3"]);
    let (before, before_t) = tree(&lake, "g");
    let want: BTreeSet<u64> = before_t
        .values()
        .filter(|t| t.feedback.as_ref().is_some_and(|f| f.code == "grasp_failed"))
        .map(|t| t.child)
        .collect();
    assert!(want.len() >= 3, "only {} failed grasps", want.len());
    let rows = query_json(BIN, l, FAILED_GRASPS);
    assert_eq!(rows.len(), want.len());

    let ext = ["gen", "--lake", l, "--run", "g", "--extend", "--from-sql", FAILED_GRASPS, "--branching", "2"];
    let r = run(BIN, &ext);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("adds"), "{}", r.stdout);
    let (after, after_t) = tree(&lake, "g");
    for (id, n) in &before {
        assert_eq!(after.get(id), Some(n), "logged node {id} changed");
    }
    // The old nodes that gained a child: exactly the query's, plus the
    // parents of coach candidates at earlier steps of the same stage (the
    // coach reads the whole failed stage, as with --from-node).
    let mut gained: BTreeMap<u64, Vec<&Node>> = BTreeMap::new();
    for n in after.values().filter(|n| !before.contains_key(&n.node)) {
        let p = n.parent.expect("a new node has a parent");
        if before.contains_key(&p) {
            gained.entry(p).or_default().push(n);
        }
    }
    let stage_prefix = |named: u64| {
        let mut out = BTreeSet::new();
        let mut cur = named;
        while let Some(t) = before_t.get(&cur).filter(|t| !t.stage_closed) {
            out.insert(t.node);
            cur = t.node;
        }
        out
    };
    let prefixes: BTreeSet<u64> = want.iter().flat_map(|&n| stage_prefix(n)).collect();
    for (p, children) in &gained {
        if want.contains(p) {
            continue;
        }
        assert!(prefixes.contains(p), "node {p} gained branches but the query did not return it");
        for c in children {
            assert!(
                matches!(c.origin, Origin::CoachCorrection | Origin::CoachRecovery),
                "node {p} gained a {:?} branch",
                c.origin
            );
        }
    }
    for n in &want {
        let samples = gained.get(n).map_or(0, |c| c.iter().filter(|c| c.origin == Origin::PolicySample).count());
        // B = 2 samples; one equal to its sibling is logged with the call,
        // not executed again.
        assert!((1..=2).contains(&samples), "node {n}: {samples} new policy samples");
    }
    assert!(after_t.len() > before_t.len());
    let check = run(BIN, &["lake", "check", "--lake", l]);
    assert_eq!(check.code, 0, "{check:?}");
    let verify = run(BIN, &["replay", "verify", "--lake", l, "--run", "g"]);
    assert_eq!(verify.code, 0, "{verify:?}");
    assert!(verify.stdout.contains(&format!("{} nodes", after.len())), "{}", verify.stdout);

    // The same call again adds nothing, though the new branches hold
    // failed grasps of their own; so does the query read from a file.
    let d = digests(&lake);
    let r = run(BIN, &ext);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("nothing added"), "{}", r.stdout);
    let file = lake.parent().unwrap().join(format!("{}-failed-grasps.sql", std::process::id()));
    std::fs::write(&file, format!("{FAILED_GRASPS}\n")).unwrap();
    let f = file.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-sql-file", f, "--branching", "2"]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("nothing added"), "{}", r.stdout);
    assert_eq!(digests(&lake), d);
    let _ = std::fs::remove_file(&file);

    // Bad input: one line each, nothing written.
    let bad = |sql: &str, needle: &str| {
        let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-sql", sql]);
        assert_one_line_error(&r, needle);
    };
    bad("SELEC node FROM nodes", "query:");
    bad("SELECT run, stage FROM nodes WHERE run = 'g'", "no `node` column");
    bad("SELECT node FROM nodes WHERE run = 'g' LIMIT 3", "no `run` column");
    bad("SELECT run, node FROM nodes WHERE run = 'r' LIMIT 3", "of run \"r\", not of --run \"g\"");
    bad("SELECT 'g' AS run, 123456789 AS node", "has no node 123456789");
    bad("SELECT run, node FROM nodes WHERE run = 'g' AND node < 0", "returned no rows");
    bad("SELECT run, node FROM nodes WHERE run = 'g' AND node = NULL", "returned no rows");
    bad("SELECT run, CAST(NULL AS BIGINT) AS node FROM runs WHERE run = 'g'", "no node (NULL)");
    bad("SELECT run, 'x' AS node FROM runs WHERE run = 'g'", "not node ids");
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-sql-file", "/no/such.sql"]);
    assert_one_line_error(&r, "/no/such.sql");
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--extend", "--from-node", "1", "--from-sql", FAILED_GRASPS]);
    assert_ne!(r.code, 0, "{r:?}");
    assert_eq!(digests(&lake), d);
    let _ = std::fs::remove_dir_all(&lake);
}

#[test]
fn replay_state_in_sql_is_replay_state_byte_for_byte() {
    let lake = scratch("replay-state");
    let l = lake.to_str().unwrap();
    generate(&lake, "g", &["--collector", "magma-gen", "--tasks", "21", "--seed", "4"]);
    generate(&lake, "e", &["--collector", "expert", "--tasks", "7", "--seed", "4"]);
    // Every other node of both runs, so rows of one task share its replay
    // and tasks of two runs meet in one batch.
    let sql = "SELECT run, node, replay_state(run, node) AS state, replay_hash(run, node) AS hash, state_hash
        FROM nodes WHERE node % 2 = 0 ORDER BY run, node";
    let rows = query_json(BIN, l, sql);
    assert!(rows.len() >= 300, "{} nodes", rows.len());
    let runs: BTreeSet<&str> = rows.iter().map(|r| r["run"].as_str().unwrap()).collect();
    assert_eq!(runs.len(), 2);
    for r in &rows {
        let (run_name, node) = (r["run"].as_str().unwrap(), r["node"].as_i64().unwrap().to_string());
        let cli = run(BIN, &["replay", "state", "--lake", l, "--run", run_name, "--node", &node, "--json"]);
        assert_eq!(cli.code, 0, "{cli:?}");
        assert_eq!(format!("{}\n", r["state"].as_str().unwrap()), cli.stdout, "run {run_name} node {node}");
        assert_eq!(r["hash"], r["state_hash"], "run {run_name} node {node}");
    }
    // Over every node, replay_hash is the logged hash.
    let all = query_json(
        BIN,
        l,
        "SELECT COUNT(*) AS n, SUM(CASE WHEN replay_hash(run, node) = state_hash THEN 1 ELSE 0 END) AS same FROM nodes",
    );
    assert!(all[0]["n"].as_i64().unwrap() > rows.len() as i64);
    assert_eq!(all[0]["n"], all[0]["same"]);
    // NULL in, NULL out; any integer and text types; errors are one line.
    let nulls = query_json(
        BIN,
        l,
        "SELECT replay_hash(NULL, 4294967296) AS a, replay_state('g', NULL) AS b, replay_hash('g', CAST(4294967296 AS BIGINT UNSIGNED)) AS c",
    );
    assert_eq!(nulls[0]["a"], serde_json::Value::Null);
    assert_eq!(nulls[0]["b"], serde_json::Value::Null);
    assert!(nulls[0]["c"].is_string());
    let q = |sql: &str| run(BIN, &["query", "--lake", l, sql]);
    assert_one_line_error(&q("SELECT replay_state('g', 123456789)"), "has no node 123456789");
    assert_one_line_error(&q("SELECT replay_state('nope', 4294967296)"), "unknown run");
    assert_one_line_error(&q("SELECT replay_hash(1, 2)"), "takes a run name and a node id");
    let _ = std::fs::remove_dir_all(&lake);
}
