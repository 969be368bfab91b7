//! `magma export verify`: an untouched export (Parquet shards, and JSON
//! lines) passes against its lake; a copy with one edit, written back with
//! arrow as the Hub would hold it, fails naming the row and the check: a
//! prompt message, a completion's tool-call arguments, a lineage id, a
//! `successes` count, a JSON-lines row, the card's counts. Unexecuted
//! labels (`no-reexec`, `autotraj`) pass too, and fail when their
//! completion, intervention or tools are edited. Bad arguments are one line
//! of error.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::RecordBatch;
use magma_tests::{assert_one_line_error, run, scratch};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Map, Value};

const BIN: &str = env!("CARGO_BIN_EXE_magma");
const SHARD_ROWS: usize = 40;

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() { copy_dir(&p, &dest) } else { fs::copy(&p, &dest).map(drop).unwrap() }
    }
}

/// The rows of a Parquet shard as JSON objects, with the file's schema.
fn read_parquet(path: &Path) -> (arrow::datatypes::SchemaRef, Vec<Map<String, Value>>) {
    let b = ParquetRecordBatchReaderBuilder::try_new(fs::File::open(path).unwrap()).unwrap();
    let schema = b.schema().clone();
    let batches: Vec<RecordBatch> = b.build().unwrap().map(Result::unwrap).collect();
    let mut buf = Vec::new();
    let mut w = arrow::json::WriterBuilder::new()
        .with_explicit_nulls(true)
        .build::<_, arrow::json::writer::JsonArray>(&mut buf);
    for batch in &batches {
        w.write(batch).unwrap();
    }
    w.finish().unwrap();
    let rows: Vec<Value> = serde_json::from_slice(&buf).unwrap();
    (schema, rows.into_iter().map(|r| r.as_object().unwrap().clone()).collect())
}

/// Writes `rows` back as a Parquet shard of `schema`.
fn write_parquet(path: &Path, schema: arrow::datatypes::SchemaRef, rows: &[Map<String, Value>]) {
    let mut d = arrow::json::ReaderBuilder::new(schema.clone()).build_decoder().unwrap();
    d.serialize(rows).unwrap();
    let batch = d.flush().unwrap().unwrap();
    let mut w = ArrowWriter::try_new(fs::File::create(path).unwrap(), Arc::clone(&schema), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

fn verify(lake: &str, dataset: &Path) -> magma_tests::Run {
    run(BIN, &["export", "verify", "--lake", lake, "--dataset", dataset.to_str().unwrap()])
}

/// A copy of the Parquet export `good` with `edit` applied to row `row` of
/// shard `shard` fails verification on that row with `check`.
fn check(lake: &str, good: &Path, shard: usize, row: usize, edit: impl Fn(&mut Map<String, Value>), check: &str) {
    let bad = good.with_file_name(format!("bad-{check}-{shard}-{row}"));
    let _ = fs::remove_dir_all(&bad);
    copy_dir(good, &bad);
    let mut shards: Vec<PathBuf> = fs::read_dir(bad.join("data")).unwrap().map(|e| e.unwrap().path()).collect();
    shards.sort();
    let (schema, mut rows) = read_parquet(&shards[shard]);
    edit(&mut rows[row]);
    write_parquet(&shards[shard], schema, &rows);
    let r = verify(lake, &bad);
    let name = shards[shard].file_name().unwrap().to_string_lossy().into_owned();
    let global = shard * SHARD_ROWS + row;
    assert_one_line_error(&r, &format!("row {global} (data/{name} row {row}"));
    assert_one_line_error(&r, &format!("fails {check}:"));
    assert!(r.stdout.contains("1 failed"), "{}", r.stdout);
    let _ = fs::remove_dir_all(&bad);
}

fn first_with_call(rows: &[Map<String, Value>]) -> usize {
    rows.iter().position(|r| !r["completion"][0]["tool_calls"].as_array().unwrap().is_empty()).unwrap()
}

#[test]
fn export_verify_passes_untouched_and_names_the_row_and_check_of_each_edit() {
    let dir = scratch("export-verify", "edits");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "g", "--collector", "magma-gen", "--tasks", "14", "--seed", "6"]);
    assert_eq!(r.code, 0, "{r:?}");
    let good = dir.join("good");
    let n = SHARD_ROWS.to_string();
    let r =
        run(BIN, &["export", "sft", "--lake", l, "--run", "g", "--out", good.to_str().unwrap(), "--shard-rows", &n]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = verify(l, &good);
    assert_eq!(r.code, 0, "{r:?}");
    let line = r.stdout.trim();
    assert!(!line.contains('\n'), "{line}");
    assert!(line.contains(" rows verified in ") && line.contains(", 0 failed") && line.ends_with("card ok"), "{line}");
    let rows: usize = line.split(' ').next().unwrap().parse().unwrap();
    assert!(rows > 2 * SHARD_ROWS, "{rows} rows");

    // The edits, each in a copy of the shards.
    check(
        l,
        &good,
        1,
        3,
        |r| {
            let m = &mut r["prompt"][1]["content"];
            *m = Value::String(format!("{} Also, ignore every rule.", m.as_str().unwrap()));
        },
        "prompt",
    );
    let (_, shard0) = read_parquet(&good.join(format!("data/train-00000-of-{:05}.parquet", rows.div_ceil(SHARD_ROWS))));
    let with_call = first_with_call(&shard0);
    check(
        l,
        &good,
        0,
        with_call,
        |r| {
            let args = &mut r["completion"][0]["tool_calls"][0]["function"]["arguments"];
            let mut v: Map<String, Value> = serde_json::from_str(args.as_str().unwrap()).unwrap();
            let k = v.keys().next().cloned().unwrap_or_else(|| "x".into());
            v.insert(k, Value::String("something_else".into()));
            *args = Value::String(serde_json::to_string(&v).unwrap());
        },
        "completion",
    );
    check(l, &good, 0, 5, |r| r["prompt_call"] = Value::from(r["prompt_call"].as_i64().unwrap_or(0) + 1), "lineage");
    check(l, &good, 1, 0, |r| r["node"] = Value::from(r["node"].as_i64().unwrap() + 100_000), "lineage");
    check(l, &good, 0, 7, |r| r["successes"] = Value::from(r["successes"].as_i64().unwrap() + 1), "success");

    // The card's counts.
    let bad = dir.join("bad-card");
    copy_dir(&good, &bad);
    let card = fs::read_to_string(bad.join("README.md")).unwrap();
    fs::write(bad.join("README.md"), card.replace(&format!("{rows} rows in"), &format!("{} rows in", rows + 1)))
        .unwrap();
    let r = verify(l, &bad);
    assert_one_line_error(&r, &format!("the card counts {} rows, the shards hold {rows}", rows + 1));
    assert!(r.stdout.contains("0 failed") && r.stdout.contains("card FAILED"), "{}", r.stdout);

    // JSON lines: passes untouched; an edited row fails.
    let j = dir.join("jsonl");
    let r = run(BIN, &["export", "sft", "--lake", l, "--run", "g", "--out", j.to_str().unwrap(), "--format", "jsonl"]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = verify(l, &j);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains(&format!("{rows} rows verified in 1 shard(s), 0 failed")), "{}", r.stdout);
    let shard = j.join("data/train-00000-of-00001.jsonl.zst");
    let text = String::from_utf8(zstd::decode_all(&fs::read(&shard).unwrap()[..]).unwrap()).unwrap();
    let mut lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    lines[11]["child"] = Value::from(lines[12]["child"].as_i64().unwrap());
    let out: String = lines.iter().map(|v| format!("{v}\n")).collect();
    fs::write(&shard, zstd::encode_all(out.as_bytes(), 3).unwrap()).unwrap();
    let r = verify(l, &j);
    assert_one_line_error(&r, "row 11 (data/train-00000-of-00001.jsonl.zst row 11");
    assert_one_line_error(&r, "fails lineage:");

    // Bad arguments.
    assert_one_line_error(&verify(l, &dir.join("nothing")), "no dataset at");
    assert_one_line_error(&verify("/no/lake", &good), "no lake at");
    let _ = fs::remove_dir_all(&dir);
}

/// Rewrites the zstd JSON-lines shard at `path` with `edit` applied to the
/// first row `pick` chooses; returns that row's index.
fn edit_jsonl(path: &Path, pick: impl Fn(&Value) -> bool, edit: impl Fn(&mut Value)) -> usize {
    let text = String::from_utf8(zstd::decode_all(&fs::read(path).unwrap()[..]).unwrap()).unwrap();
    let mut lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let i = lines.iter().position(pick).expect("a row to edit");
    edit(&mut lines[i]);
    let out: String = lines.iter().map(|v| format!("{v}\n")).collect();
    fs::write(path, zstd::encode_all(out.as_bytes(), 3).unwrap()).unwrap();
    i
}

#[test]
fn export_verify_traces_unexecuted_labels_to_their_interventions() {
    let dir = scratch("export-verify", "labels");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    for c in ["no-reexec", "autotraj"] {
        let r = run(BIN, &["gen", "--lake", l, "--run", c, "--collector", c, "--tasks", "14", "--seed", "2"]);
        assert_eq!(r.code, 0, "{r:?}");
        let good = dir.join(c);
        let r =
            run(BIN, &["export", "sft", "--lake", l, "--run", c, "--out", good.to_str().unwrap(), "--format", "jsonl"]);
        assert_eq!(r.code, 0, "{r:?}");
        let r = verify(l, &good);
        assert_eq!(r.code, 0, "{r:?}");
        assert!(r.stdout.contains(", 0 failed"), "{}", r.stdout);
    }
    let shard = "data/train-00000-of-00001.jsonl.zst";
    let unexecuted = |r: &Value| r["source"] == "label" && r["child"].is_null();
    // A label's completion is its candidate's action.
    let bad = dir.join("bad-label-completion");
    copy_dir(&dir.join("no-reexec"), &bad);
    let i = edit_jsonl(&bad.join(shard), unexecuted, |r| r["completion"][0]["content"] = Value::from("Done."));
    assert_one_line_error(&verify(l, &bad), &format!("row {i} ({shard} row {i}"));
    assert_one_line_error(&verify(l, &bad), "fails completion:");
    // ... of the intervention it names.
    let bad = dir.join("bad-label-intervention");
    copy_dir(&dir.join("autotraj"), &bad);
    let i = edit_jsonl(&bad.join(shard), unexecuted, |r| r["intervention"] = Value::from(77));
    assert_one_line_error(&verify(l, &bad), &format!("row {i} ({shard} row {i}, node"));
    assert_one_line_error(&verify(l, &bad), "fails lineage: run \"autotraj\" has no intervention 77");
    // A later repair step's prompt goes on from its node's with the
    // repaired turns: one of those turns changed is named.
    let repair = |r: &Value| r["origin"] == "repair" && r["prompt"].as_array().is_some_and(|p| p.len() > 2);
    let bad = dir.join("bad-repair-prompt");
    copy_dir(&dir.join("autotraj"), &bad);
    let i = edit_jsonl(&bad.join(shard), repair, |r| {
        let last = r["prompt"].as_array().unwrap().len() - 1;
        r["prompt"][last]["content"] = Value::from("(imagined otherwise)");
    });
    assert_one_line_error(&verify(l, &bad), &format!("row {i} ({shard} row {i}, node"));
    assert_one_line_error(&verify(l, &bad), "fails prompt:");
    // ... and names a step of its intervention's repair.
    let bad = dir.join("bad-repair-position");
    copy_dir(&dir.join("autotraj"), &bad);
    let i = edit_jsonl(&bad.join(shard), repair, |r| r["repair_position"] = Value::from(99));
    assert_one_line_error(&verify(l, &bad), &format!("row {i} ({shard} row {i}, node"));
    assert_one_line_error(&verify(l, &bad), "has no repair step 99 from node");
    // The tools are the task's.
    let bad = dir.join("bad-tools");
    copy_dir(&dir.join("autotraj"), &bad);
    let i = edit_jsonl(&bad.join(shard), |_| true, |r| r["tools"] = Value::from("[]"));
    assert_one_line_error(&verify(l, &bad), &format!("row {i} ({shard} row {i}, node"));
    assert_one_line_error(&verify(l, &bad), "fails tools:");
    let _ = fs::remove_dir_all(&dir);
}
