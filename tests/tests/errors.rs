//! Errors by kind: every failure is one line on standard error, and the exit
//! status says whose problem it is (2 the request, 65 the lake's data, 69 a
//! model server, 74 the file system). A lake whose rows break its
//! invariants, though its files are as committed (a writer's bug, or an edit
//! resealed by hand), is a data error naming the table and the row, never a
//! panic.

use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, RecordBatch, StringArray};
use magma_tests::{Run, assert_one_line_error, run, scratch};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn check(r: &Run, status: i32, needle: &str) {
    assert_one_line_error(r, needle);
    assert_eq!(r.code, status, "{r:?}");
}

/// Rewrites column `column` of one committed Parquet file of `table` with
/// `edit` applied to each non-null value, and reseals the file's commit
/// record (size, blake3, one segment) as a writer would have written it.
/// Returns the file's path relative to the lake.
fn rewrite_committed(lake: &Path, table: &str, column: &str, edit: impl Fn(&str) -> String) -> String {
    let commits = lake.join("runs/r/commits");
    for e in fs::read_dir(&commits).unwrap() {
        let record_path = e.unwrap().path();
        let mut record: Value = serde_json::from_slice(&fs::read(&record_path).unwrap()).unwrap();
        let Some(files) = record["files"].as_array_mut() else { continue };
        for f in files.iter_mut() {
            let rel = f["path"].as_str().unwrap().to_string();
            if !rel.starts_with(&format!("tables/{table}/")) || f["records"].as_u64() == Some(0) {
                continue;
            }
            let path = lake.join(&rel);
            let reader = ParquetRecordBatchReaderBuilder::try_new(fs::File::open(&path).unwrap()).unwrap();
            let schema = reader.schema().clone();
            let batches: Vec<RecordBatch> = reader.build().unwrap().map(Result::unwrap).collect();
            let i = schema.index_of(column).unwrap();
            let mut edited = 0;
            let mut out = Vec::new();
            for b in &batches {
                let old = b.column(i).as_any().downcast_ref::<StringArray>().unwrap();
                let new: StringArray = old.iter().map(|v| v.map(&edit)).collect();
                edited += old.len() - old.null_count();
                let mut cols: Vec<ArrayRef> = b.columns().to_vec();
                cols[i] = Arc::new(new);
                out.push(RecordBatch::try_new(schema.clone(), cols).unwrap());
            }
            if edited == 0 {
                continue;
            }
            let mut bytes = Vec::new();
            let mut w = ArrowWriter::try_new(&mut bytes, schema, None).unwrap();
            for b in &out {
                w.write(b).unwrap();
            }
            w.close().unwrap();
            fs::write(&path, &bytes).unwrap();
            let seg = magma_lake::lake::segments_of(&bytes, []);
            f["bytes"] = bytes.len().into();
            f["blake3"] = magma_lake::lake::digest(&bytes).into();
            f["segments"] = serde_json::to_value(&seg).unwrap();
            fs::write(&record_path, serde_json::to_vec_pretty(&record).unwrap()).unwrap();
            return rel;
        }
    }
    panic!("no committed {table} file with a {column} value");
}

#[test]
fn a_resealed_lake_with_array_tool_arguments_is_a_data_error_of_export_not_a_panic() {
    let dir = scratch("errors", "tool_arguments");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "r", "--collector", "magma-gen", "--tasks", "3", "--seed", "4"]);
    assert_eq!(r.code, 0, "{r:?}");
    let rel = rewrite_committed(&lake, "transitions", "tool_arguments", |_| "[1, 2]".to_string());
    // The files are as their commit records say: the lake checks clean.
    let r = run(BIN, &["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
    let out = dir.join("sft");
    let r = run(BIN, &["export", "sft", "--lake", l, "--run", "r", "--out", out.to_str().unwrap()]);
    check(&r, 65, "tool_arguments");
    let folder = rel.rsplit_once('/').unwrap().0;
    assert!(r.stderr.contains(folder) && r.stderr.contains("node "), "names the table and the row: {}", r.stderr);
    assert!(r.stderr.contains("must be a JSON object, got an array"), "{}", r.stderr);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    assert!(!out.join("data").exists(), "nothing exported from a bad lake");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_exit_status_names_the_kind_of_error() {
    let dir = scratch("errors", "kinds");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    // The request.
    check(&run(BIN, &["task", "--scenario", "mars"]), 2, "mars");
    check(&run(BIN, &["gen", "--lake", l, "--run", "r", "--collector", "nope", "--tasks", "1"]), 2, "nope");
    check(&run(BIN, &["query", "--lake", l, "SELECT 1"]), 2, "no lake");
    let r = run(BIN, &["gen", "--lake", l, "--run", "r", "--collector", "best-of-n", "--tasks", "2"]);
    assert_eq!(r.code, 0, "{r:?}");
    check(&run(BIN, &["query", "--lake", l, "SELECT nope FROM tasks"]), 2, "nope");
    check(&run(BIN, &["replay", "state", "--lake", l, "--run", "r", "--node", "999999999"]), 2, "999999999");
    // The file system: an export into a folder that cannot be made.
    let blocked = dir.join("file");
    fs::write(&blocked, b"not a folder").unwrap();
    let out = blocked.join("sft");
    check(&run(BIN, &["export", "sft", "--lake", l, "--run", "r", "--out", out.to_str().unwrap()]), 74, "file");
    // A model server that is not there.
    let r = run(
        BIN,
        &[
            "gen",
            "--lake",
            l,
            "--run",
            "s",
            "--collector",
            "rollout",
            "--tasks",
            "1",
            "--policy",
            "openai:http://127.0.0.1:9/v1#m",
        ],
    );
    // Progress lines may come first (the retries take a minute); the error
    // is the last line.
    assert_eq!(r.code, 69, "{r:?}");
    let last = r.stderr.lines().last().unwrap_or("");
    assert!(last.starts_with("error: model endpoint openai:http://127.0.0.1:9/v1#m failed"), "{r:?}");
    // The lake's data: a committed file damaged on disk.
    let parquet = fs::read_dir(lake.join("tables/tasks/run=r")).unwrap().next().unwrap().unwrap().path();
    let mut bytes = fs::read(&parquet).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    fs::write(&parquet, &bytes).unwrap();
    check(&run(BIN, &["query", "--lake", l, "SELECT * FROM tasks"]), 65, "tasks");
    fs::remove_dir_all(&dir).unwrap();
}
