//! `magma lake files` lists exactly the committed files, and the README
//! recipe that reads that listing sees exactly the committed lake in DuckDB,
//! Polars and Spark, with `run` as text: runs named `7` and `007` stay two
//! runs (each engine's own partition inference types them as numbers, and
//! Polars and Spark then merge them into one run 7). A batch in progress and
//! a file a kill left are in the folders and not in the listing, so no
//! engine counts them. Without the Python environments of
//! `scripts/setup.sh` (or Java, for Spark) that part says it is skipped.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use magma_lake::Lake;
use magma_tests::{assert_one_line_error, python_or_skip, run, scratch, workspace_root};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_magma");

/// A lake with runs `7` and `007`, a batch in progress in run 7's staging
/// folder and a stray Parquet file a kill left in its transitions.
fn numeric_runs_lake(name: &str) -> std::path::PathBuf {
    let dir = scratch("lake-files", name);
    let l = dir.to_str().unwrap();
    for (run_name, seed) in [("7", "1"), ("007", "2")] {
        let r = run(
            BIN,
            &["gen", "--lake", l, "--run", run_name, "--collector", "magma-gen", "--tasks", "4", "--seed", seed],
        );
        assert_eq!(r.code, 0, "{r:?}");
    }
    let lake = Lake::open(&dir).unwrap();
    let staging = lake.staging_dir("7", "batch-000009");
    std::fs::create_dir_all(&staging).unwrap();
    std::fs::copy(dir.join("tables/nodes/run=7/batch-000000.parquet"), staging.join("nodes.parquet")).unwrap();
    std::fs::copy(
        dir.join("tables/transitions/run=7/batch-000000.parquet"),
        dir.join("tables/transitions/run=7/batch-000008.parquet"),
    )
    .unwrap();
    dir
}

/// (run, table) -> records, from the commit records.
fn committed_records(dir: &Path) -> BTreeMap<(String, String), u64> {
    let lake = Lake::open(dir).unwrap();
    let mut out = BTreeMap::new();
    for r in lake.runs().unwrap() {
        for c in lake.commits(&r).unwrap() {
            for f in c.files {
                let table = f.table().map_or("log", |k| k.table()).to_string();
                *out.entry((r.clone(), table)).or_default() += f.records;
            }
        }
    }
    out
}

/// The committed paths (relative to the lake) of `runs` (all when empty)
/// and `table`, as the commit records name them.
fn committed_paths(dir: &Path, runs: &[&str], table: Option<&str>) -> Vec<String> {
    let lake = Lake::open(dir).unwrap();
    let mut out = Vec::new();
    for (r, c, f) in lake.snapshot().unwrap().files() {
        let t = f.table().map_or("log", |k| k.table());
        if (runs.is_empty() || runs.contains(&r)) && table.is_none_or(|want| want == t) {
            out.push(c.batch.clone() + " " + &f.path);
        }
    }
    out
}

#[test]
fn lake_files_lists_exactly_the_committed_files() {
    let dir = numeric_runs_lake("list");
    let l = dir.to_str().unwrap();
    let root = std::fs::canonicalize(&dir).unwrap();
    let check = |args: &[&str], runs: &[&str], table: Option<&str>| {
        let mut all = vec!["lake", "files", "--lake", l];
        all.extend_from_slice(args);
        let r = run(BIN, &all);
        assert_eq!(r.code, 0, "{r:?}");
        let want: Vec<String> = committed_paths(&dir, runs, table)
            .iter()
            .map(|bp| root.join(bp.split_once(' ').unwrap().1).display().to_string())
            .collect();
        let got: Vec<&str> = r.stdout.lines().collect();
        assert!(!want.is_empty(), "{args:?}");
        assert_eq!(got, want, "{args:?}");
        // The same, as JSON, with what a reader needs to check each file.
        all.push("--json");
        let r = run(BIN, &all);
        assert_eq!(r.code, 0, "{r:?}");
        let rows: Vec<Value> = serde_json::from_str(&r.stdout).unwrap();
        let got: Vec<String> =
            rows.iter().map(|f| format!("{} {}", f["batch"].as_str().unwrap(), f["path"].as_str().unwrap())).collect();
        assert_eq!(got, committed_paths(&dir, runs, table), "{args:?} --json");
        for f in &rows {
            assert_eq!(f["location"].as_str().unwrap(), root.join(f["path"].as_str().unwrap()).display().to_string());
            let t = f["table"].as_str().unwrap();
            assert!(t == "log" || f["path"].as_str().unwrap().starts_with(&format!("tables/{t}/run=")), "{f}");
            for key in ["run", "records", "bytes", "blake3"] {
                assert!(!f[key].is_null(), "{key} of {f}");
            }
        }
    };
    check(&[], &[], None);
    check(&["--run", "7"], &["7"], None);
    check(&["--run", "7", "--run", "007"], &["7", "007"], None);
    check(&["--table", "transitions"], &[], Some("transitions"));
    check(&["--run", "007", "--table", "log"], &["007"], Some("log"));
    // Neither the batch in progress nor the stray file is listed.
    let r = run(BIN, &["lake", "files", "--lake", l]);
    assert!(!r.stdout.contains("batch-000008") && !r.stdout.contains("staging"), "{}", r.stdout);

    // Bad input: one line, nothing listed.
    let r = run(BIN, &["lake", "files", "--lake", l, "--table", "nope"]);
    assert_one_line_error(&r, "unknown table \"nope\"");
    assert_eq!(r.stdout, "");
    let r = run(BIN, &["lake", "files", "--lake", l, "--run", "8"]);
    assert_one_line_error(&r, "unknown run \"8\"");
    let r = run(BIN, &["lake", "files", "--lake", dir.join("nowhere").to_str().unwrap()]);
    assert_ne!(r.code, 0);
    assert_eq!(r.stderr.lines().count(), 1, "{r:?}");
    // A committed file gone: refused in one line naming it, as every reader does.
    std::fs::remove_file(dir.join("tables/rollouts/run=007/batch-000000.parquet")).unwrap();
    let r = run(BIN, &["lake", "files", "--lake", l]);
    assert_one_line_error(&r, "rollouts/run=007/batch-000000.parquet");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs `script` of tests/python with `args` under `python`; its JSON.
fn python_json(python: &Path, args: &[&str]) -> Value {
    let out =
        Command::new(python).arg(workspace_root().join("tests/python/outside_engines.py")).args(args).output().unwrap();
    assert!(out.status.success(), "outside_engines.py {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Whether `java` runs (Spark needs it), or why not.
pub fn java() -> Result<(), String> {
    match Command::new("java").arg("-version").output() {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(format!("java -version failed: {}", String::from_utf8_lossy(&o.stderr).trim())),
        Err(e) => Err(format!("no java to run Spark ({e})")),
    }
}

#[test]
fn duckdb_polars_and_spark_read_the_listing_with_run_as_text() {
    let dir = numeric_runs_lake("engines");
    let l = dir.to_str().unwrap();
    let want = committed_records(&dir);
    let listing = dir.with_extension("files.json");
    let r = run(BIN, &["lake", "files", "--lake", l, "--json"]);
    assert_eq!(r.code, 0, "{r:?}");
    std::fs::write(&listing, &r.stdout).unwrap();
    // Spark reads two tables only: each table costs it a job or two.
    let spark_listing = dir.with_extension("spark-files.json");
    let rows: Vec<Value> = serde_json::from_str(&r.stdout).unwrap();
    let spark_tables = ["runs", "transitions"];
    let few: Vec<&Value> = rows.iter().filter(|f| spark_tables.contains(&f["table"].as_str().unwrap())).collect();
    std::fs::write(&spark_listing, serde_json::to_string(&few).unwrap()).unwrap();

    let check = |engine: &str, got: &Value, tables: &[&str], merges: bool| {
        // [run, rows] pairs: JSON keeps a run's type, so "7" is text, 7 a number.
        let mut seen: BTreeMap<(String, String), u64> = BTreeMap::new();
        for (table, pairs) in got["pinned"].as_object().unwrap() {
            for p in pairs.as_array().unwrap() {
                let run_name = p[0].as_str().unwrap_or_else(|| panic!("{engine}: {table}: run {} is no text", p[0]));
                seen.insert((run_name.to_string(), table.clone()), p[1].as_u64().unwrap());
            }
        }
        let expected: BTreeMap<(String, String), u64> = want
            .iter()
            .filter(|((_, t), _)| t != "log" && (tables.is_empty() || tables.contains(&t.as_str())))
            .map(|(k, v)| (k.clone(), *v))
            .collect();
        assert!(expected.len() >= 4, "{expected:?}");
        assert_eq!(seen, expected, "{engine}");
        // What the pin prevents: the engine's own inference types the runs
        // as numbers and merges 7 with 007.
        let inferred = &got["inferred"]["transitions"];
        if merges {
            assert_eq!(inferred["runs"], serde_json::json!(["7"]), "{engine}: {inferred}");
        }
    };
    if let Some(python) =
        python_or_skip("requirements.txt", "duckdb_polars_and_spark_read_the_listing (DuckDB, Polars)")
    {
        let listing = listing.to_str().unwrap();
        check("duckdb", &python_json(&python, &["duckdb", listing]), &[], false);
        check("polars", &python_json(&python, &["polars", listing]), &[], true);
    }
    let spark = python_or_skip("requirements-spark.txt", "duckdb_polars_and_spark_read_the_listing (Spark)");
    match (spark, java()) {
        (Some(python), Ok(())) => {
            check("spark", &python_json(&python, &["spark", spark_listing.to_str().unwrap()]), &spark_tables, true)
        }
        (Some(_), Err(why)) => eprintln!("skipped: duckdb_polars_and_spark_read_the_listing (Spark): {why}"),
        (None, _) => {}
    }
    std::fs::remove_dir_all(&dir).unwrap();
    let _ = std::fs::remove_file(&listing);
    let _ = std::fs::remove_file(&spark_listing);
}
