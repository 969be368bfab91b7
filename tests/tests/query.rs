//! `magma query` and `magma metrics` end to end: an independent engine
//! (DuckDB, with SQL of its own) recomputes subtree success and selection
//! from the raw Parquet files and gets the same rows as the views; the
//! read-only guard; one-line errors for a bad lake, an unknown run, an
//! unknown table and malformed SQL.

use std::process::Command;

use magma_tests::{assert_one_line_error, python_or_skip, query_json, run, run_env, scratch, workspace_root};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn generate(lake: &str, run_name: &str, collector: &str, extra: &[&str]) {
    let mut args = vec!["gen", "--lake", lake, "--run", run_name, "--collector", collector, "--tasks", "21"];
    args.extend_from_slice(extra);
    let r = run(BIN, &args);
    assert_eq!(r.code, 0, "{r:?}");
}

#[test]
fn duckdb_recomputes_subtree_success_and_selection_identically() {
    let dir = scratch("query", "duckdb");
    let l = dir.to_str().unwrap();
    generate(l, "mg", "magma-gen", &["--seed", "3"]);
    // An extension batch too (nodes named out of task order): its files
    // must keep the declared order and its branches count like the others.
    let r = run(
        BIN,
        &[
            "gen",
            "--lake",
            l,
            "--run",
            "mg",
            "--extend",
            "--from-node",
            "8589934595",
            "--from-node",
            "4294967297",
            "--branching",
            "2",
        ],
    );
    assert_eq!(r.code, 0, "{r:?}");
    generate(l, "b2", "magma-gen", &["--seed", "4", "--branching", "2"]);
    generate(l, "bon", "best-of-n", &["--policy", "noisy-oracle:large"]);
    let Some(python) =
        python_or_skip("requirements.txt", "duckdb_recomputes_subtree_success_and_selection_identically")
    else {
        return;
    };
    let out = Command::new(python)
        .arg(workspace_root().join("tests/python/crosscheck_selection.py"))
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let duck: Value = serde_json::from_slice(&out.stdout).unwrap();

    let ours = query_json(
        BIN,
        l,
        "SELECT run, node, child, children, rollouts, successes, succ FROM subtree_success ORDER BY run, node, child",
    );
    let theirs = duck["subtree"].as_array().unwrap();
    assert!(ours.len() > 500, "a real tree: {} actions", ours.len());
    assert_eq!(ours.len(), theirs.len());
    let cols = ["run", "node", "child", "children", "rollouts", "successes", "succ"];
    for (o, t) in ours.iter().zip(theirs) {
        for (i, c) in cols.iter().enumerate() {
            assert_eq!(&o[c], &t[i], "column {c}: {o} vs {t}");
        }
    }
    let ours =
        query_json(BIN, l, "SELECT run, node, child FROM selected WHERE source = 'validated' ORDER BY run, node");
    let theirs = duck["selected"].as_array().unwrap();
    assert!(ours.len() > 200);
    assert_eq!(ours.len(), theirs.len());
    for (o, t) in ours.iter().zip(theirs) {
        assert_eq!([&o["run"], &o["node"], &o["child"]], [&t[0], &t[1], &t[2]]);
    }
    // The sort orders the session declares hold in these files, in file
    // order: the id column strictly increases within every file.
    let lake = magma_lake::Lake::open(&dir).unwrap();
    for kind in magma_schemas::events::EventKind::ALL {
        let Some(key) = magma_query::session::sort_key(kind) else { continue };
        for run_name in lake.runs().unwrap() {
            for commit in lake.commits(&run_name).unwrap() {
                for f in commit.files.iter().filter(|f| f.path.starts_with(&format!("tables/{}/", kind.table()))) {
                    let (_, batches) = magma_lake::parquet_out::read_table(&lake.abs(&f.path)).unwrap();
                    let mut prev: Option<i64> = None;
                    for b in &batches {
                        let col = b.column_by_name(key).unwrap();
                        let ids: Vec<i64> = if let Some(a) = col.as_any().downcast_ref::<arrow::array::Int64Array>() {
                            a.values().to_vec()
                        } else {
                            let a = col.as_any().downcast_ref::<arrow::array::Int32Array>().unwrap();
                            a.values().iter().map(|&v| v as i64).collect()
                        };
                        for id in ids {
                            assert!(prev.is_none_or(|p| p < id), "{}: {key} {id} after {prev:?}", f.path);
                            prev = Some(id);
                        }
                    }
                }
            }
        }
    }
    // A tree with B = 2 evaluates more than one action in some states.
    let multi = query_json(
        BIN,
        l,
        "SELECT COUNT(*) AS n FROM (SELECT node FROM subtree_success WHERE run = 'b2' GROUP BY node HAVING COUNT(*) > 1)",
    );
    assert!(multi[0]["n"].as_i64().unwrap() > 50, "{multi:?}");
}

#[test]
fn metrics_prints_table_2_for_the_chosen_runs() {
    let dir = scratch("query", "metrics");
    let l = dir.to_str().unwrap();
    generate(l, "mg", "magma-gen", &[]);
    generate(l, "ex", "expert", &["--policy", "noisy-oracle:large"]);
    let r = run(BIN, &["metrics", "--lake", l, "--run", "mg", "--run", "ex"]);
    assert_eq!(r.code, 0, "{r:?}");
    let header = r.stdout.lines().next().unwrap();
    assert!(header.find("mg").unwrap() < header.find("ex").unwrap(), "columns in the order asked: {header}");
    for row in [
        "policy calls (noisy-oracle:small)",
        "coach_diagnosis calls",
        "simulator transitions",
        "stage coverage",
        "positive examples",
        "transitions per positive",
        "coach proposals validated",
    ] {
        assert!(r.stdout.contains(row), "no row {row:?}:\n{}", r.stdout);
    }
    // The cells are the views' numbers.
    let n = query_json(BIN, l, "SELECT COUNT(*) AS n FROM selected WHERE run = 'mg'")[0]["n"].as_i64().unwrap();
    let line = r.stdout.lines().find(|l| l.starts_with("positive examples")).unwrap();
    let cells: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(cells[2], n.to_string(), "{line}");
    let r = run(BIN, &["metrics", "--lake", l, "--run", "nope"]);
    assert_one_line_error(&r, "unknown run \"nope\"");
}

#[test]
fn bad_input_gets_one_line_errors() {
    let dir = scratch("query", "errors");
    let l = dir.to_str().unwrap();
    generate(l, "mg", "rollout", &[]);
    assert_one_line_error(&run(BIN, &["query", "--lake", "/nonexistent/lake", "SELECT 1"]), "no lake at");
    assert_one_line_error(&run(BIN, &["metrics", "--lake", "/nonexistent/lake"]), "no lake at");
    assert_one_line_error(&run(BIN, &["query", "--lake", l, "SELECT * FROM nodez"]), "nodez' not found");
    let r = run(BIN, &["query", "--lake", l, "SELECT node FROM nodes WHERE"]);
    assert_one_line_error(&r, "line 1, column 29");
    let r = run(BIN, &["query", "--lake", l, "SELEC 1"]);
    assert_one_line_error(&r, "at Line: 1, Column: 1");
    let r = run(BIN, &["query", "--lake", l, "SELECT nod FROM nodes"]);
    assert_one_line_error(&r, "(at line 1, column 8)");
    assert_one_line_error(&run(BIN, &["query", "--lake", l, "SELECT 1", "--format", "xml"]), "xml");
    // Read-only unless asked, and never the lake's tables.
    for sql in [
        "CREATE TABLE x AS SELECT 1",
        "COPY (SELECT 1) TO '/tmp/magma-copy.csv'",
        "INSERT INTO nodes SELECT * FROM nodes",
    ] {
        assert_one_line_error(&run(BIN, &["query", "--lake", l, sql]), "read-only");
    }
    let r = run(BIN, &["query", "--lake", l, "--allow-write", "INSERT INTO nodes SELECT * FROM nodes"]);
    assert_one_line_error(&r, "only `magma gen` appends");
    let r = run(BIN, &["query", "--lake", l, "--allow-write", "CREATE VIEW v AS SELECT 1 AS one"]);
    assert_eq!(r.code, 0, "{r:?}");
    // A file no commit names (a batch killed before its commit record) is
    // not read.
    let count = "SELECT COUNT(*) AS n FROM nodes";
    let before = magma_tests::query_json(BIN, l, count);
    let stray = dir.join("tables/nodes/run=mg/batch-99999.parquet");
    std::fs::copy(dir.join("tables/nodes/run=mg").read_dir().unwrap().next().unwrap().unwrap().path(), &stray).unwrap();
    assert_eq!(magma_tests::query_json(BIN, l, count), before);
    std::fs::remove_file(&stray).unwrap();
    // DataFusion's settings from the environment: applied, and a bad one is
    // a one-line error.
    let sql = "SELECT value FROM information_schema.df_settings WHERE name = 'datafusion.execution.batch_size'";
    let env_run = |value: &str| {
        run_env(BIN, &["query", "--lake", l, "--format", "csv", sql], &[("DATAFUSION_EXECUTION_BATCH_SIZE", value)])
    };
    let r = env_run("4096");
    assert_eq!(r.stdout, "value\n4096\n", "{r:?}");
    assert_one_line_error(&env_run("many"), "DATAFUSION_* environment variable");
    // A corrupt committed file.
    let f = dir.join("tables/nodes/run=mg").read_dir().unwrap().next().unwrap().unwrap().path();
    std::fs::write(&f, b"not parquet").unwrap();
    let r = run(BIN, &["query", "--lake", l, "SELECT COUNT(*) FROM nodes"]);
    assert_one_line_error(&r, &format!("{}: 11 bytes where its commit recorded", f.display()));
}

#[test]
fn query_formats_table_csv_and_json() {
    let dir = scratch("query", "formats");
    let l = dir.to_str().unwrap();
    generate(l, "r", "rollout", &[]);
    let sql = "SELECT run, COUNT(*) AS tasks FROM tasks GROUP BY run";
    let t = run(BIN, &["query", "--lake", l, sql]);
    assert!(t.stdout.contains("| r   | 21    |"), "{}", t.stdout);
    let c = run(BIN, &["query", "--lake", l, "--format", "csv", sql]);
    assert_eq!(c.stdout, "run,tasks\nr,21\n");
    let j = run(BIN, &["query", "--lake", l, "--format", "json", sql]);
    assert_eq!(j.stdout.trim(), r#"[{"run":"r","tasks":21}]"#);
    let e = run(BIN, &["query", "--lake", l, "--format", "csv", "SELECT * FROM tasks WHERE false"]);
    assert!(e.stdout.starts_with("task,scenario,block,seed,stages,spec,tools,log_time,run\n"), "{}", e.stdout);
}

#[test]
fn a_sort_beyond_the_memory_limit_spills_and_gives_the_same_rows() {
    let dir = scratch("query", "spill");
    let l = dir.to_str().unwrap();
    let plan = workspace_root().join("bench/plans/symbolic.toml");
    let r = run(BIN, &["gen", "--lake", l, "--run", "r", "--collector", "rollout", "--plan", plan.to_str().unwrap()]);
    assert_eq!(r.code, 0, "{r:?}");
    // About a megabyte of chat text to sort, on one partition, under a limit of
    // 1.7 times their size: the sort must spill, and still return every row
    // in order. (Two partitions need more: their merge holds a batch of
    // each; DataFusion's external sort of wide strings is fragile near the
    // limit, apache/datafusion#12136.)
    let bytes = query_json(BIN, l, "SELECT SUM(LENGTH(content)) AS n FROM chat_messages")[0]["n"].as_u64().unwrap();
    let limit = (bytes * 17 / 10).to_string();
    let sql = "SELECT message, content FROM chat_messages ORDER BY content, message";
    let free = run(BIN, &["query", "--lake", l, "--format", "csv", sql]);
    let tight = run(BIN, &["query", "--lake", l, "--format", "csv", "--threads", "1", "--memory-limit", &limit, sql]);
    assert_eq!(tight.code, 0, "{tight:?}");
    assert!(free.stdout == tight.stdout, "the spilled sort returned other rows");
    let explain = format!("EXPLAIN ANALYZE {sql}");
    let e = run(BIN, &["query", "--lake", l, "--threads", "1", "--memory-limit", &limit, &explain]);
    assert_eq!(e.code, 0, "{e:?}");
    let spills: u64 = e
        .stdout
        .split("spill_count=")
        .skip(1)
        .filter_map(|s| s.split(|c: char| !c.is_ascii_digit()).next()?.parse::<u64>().ok())
        .sum();
    assert!(spills > 0, "no spill under the limit:\n{}", e.stdout);
    // Far below what the sort needs: a one-line error, not a crash.
    let r = run(BIN, &["query", "--lake", l, "--memory-limit", "100000", sql]);
    assert_one_line_error(&r, "Resources exhausted");
}
