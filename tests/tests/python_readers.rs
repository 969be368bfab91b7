//! The lake reads without glue in the tools users have: the official Python
//! `mcap` reader opens every MCAP file and counts the same messages, and
//! DuckDB, pyarrow and Polars read every table, Hive partition `run`
//! included, with the same row counts as the commit records. A batch in
//! progress (in its run's staging folder) is invisible to them; a batch
//! killed between its renames and its commit record is seen by a glob and
//! not by a reader of the files the commit records name, as README says.
//! The packages are installed, pinned, by `scripts/setup.sh`; without them
//! the test says it is skipped.

use std::collections::BTreeMap;
use std::process::Command;

use magma_lake::Lake;
use magma_lake::mcap_log::message_counts;
use magma_tests::{python_or_skip, run, workspace_root};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

#[test]
fn duckdb_pyarrow_polars_and_mcap_read_the_lake() {
    let dir = std::env::temp_dir().join(format!("magma-py-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let l = dir.to_str().unwrap();
    for (run_name, seed) in [("a", "1"), ("b", "2")] {
        let r = run(
            BIN,
            &["gen", "--lake", l, "--run", run_name, "--collector", "rollout", "--tasks", "20", "--seed", seed],
        );
        assert_eq!(r.code, 0, "{r:?}");
    }
    // What the lake says of itself.
    let lake = Lake::open(&dir).unwrap();
    let mut want_rows: BTreeMap<String, u64> = BTreeMap::new();
    let mut want_mcap: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
    for run_name in lake.runs().unwrap() {
        for c in lake.commits(&run_name).unwrap() {
            for f in c.files {
                if f.path.ends_with(".parquet") {
                    *want_rows.entry(f.path.split('/').nth(1).unwrap().to_string()).or_default() += f.records;
                } else {
                    let counts = message_counts(&lake.abs(&f.path)).unwrap();
                    want_mcap.insert(
                        f.path.clone(),
                        counts.into_iter().map(|(k, n)| (k.topic(), n)).filter(|(_, n)| *n > 0).collect(),
                    );
                }
            }
        }
    }
    let Some(python) = python_or_skip("requirements.txt", "duckdb_pyarrow_polars_and_mcap_read_the_lake") else {
        return;
    };
    // A batch being written: its files in the run's staging folder.
    let staging = lake.staging_dir("a", "batch-000009");
    std::fs::create_dir_all(&staging).unwrap();
    for (from, to) in [
        ("tables/nodes/run=a/batch-000000.parquet", "nodes.parquet"),
        ("runs/a/log/batch-000000.mcap", "batch-000009.mcap"),
    ] {
        std::fs::copy(dir.join(from), staging.join(to)).unwrap();
    }
    // A batch killed after renaming a file into place, before its commit.
    let killed = dir.join("tables/transitions/run=b/batch-000008.parquet");
    std::fs::copy(dir.join("tables/transitions/run=b/batch-000000.parquet"), &killed).unwrap();
    let killed_rows = magma_lake::parquet_out::count_rows(&killed).unwrap();
    let out = Command::new(&python).arg(workspace_root().join("tests/python/read_lake.py")).arg(&dir).output().unwrap();
    assert!(out.status.success(), "read_lake.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // MCAP: the official reader sees every message of every channel.
    let got_mcap: BTreeMap<String, BTreeMap<String, u64>> = serde_json::from_value(got["mcap"].clone()).unwrap();
    assert_eq!(got_mcap, want_mcap);
    // Parquet: three engines, same counts, both runs visible through the partition.
    let tables = got["tables"].as_object().unwrap();
    assert_eq!(tables.len(), want_rows.len(), "{tables:?}");
    for (t, n) in &want_rows {
        let g = &tables[t];
        let globbed = if t == "transitions" { n + killed_rows } else { *n };
        for engine in ["duckdb", "pyarrow", "polars"] {
            assert_eq!(g[engine].as_u64(), Some(globbed), "{engine} on {t}: {g}");
        }
        for engine in ["duckdb_committed", "polars_committed"] {
            assert_eq!(g[engine].as_u64(), Some(*n), "{engine} on {t}: {g}");
        }
        assert_eq!(g["duckdb_runs"].as_u64(), Some(2), "{t}: {g}");
        assert_eq!(g["polars_runs"].as_u64(), Some(2), "{t}: {g}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
