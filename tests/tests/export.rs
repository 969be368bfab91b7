//! `magma export sft` end to end: the shards load with pyarrow and with the
//! Hugging Face `datasets` library (pinned, in a virtual environment of its
//! own), every row has the TRL prompt-completion shape, the prompt is
//! exactly the chat the policy saw (as `replay state` rebuilds it), the
//! Hub layout holds with several shards, and exporting twice gives
//! byte-identical files.

use std::process::Command;

use magma_tests::{assert_one_line_error, digests, python_or_skip, query_json, run, scratch, workspace_root};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_magma");

/// What `check_sft.py` (pyarrow and `datasets`) reads of the export in
/// `dir`; `None` (the check skipped, and said so) without the environment.
fn check_with_datasets(dir: &std::path::Path, test: &str) -> Option<Value> {
    let python = python_or_skip("requirements-hf.txt", test)?;
    let home = dir.parent().unwrap().join("hf-home");
    let out = Command::new(python)
        .arg(workspace_root().join("tests/python/check_sft.py"))
        .arg(dir)
        .env("HF_HOME", &home)
        .env("HF_DATASETS_OFFLINE", "1")
        .env("HF_HUB_OFFLINE", "1")
        .output()
        .unwrap();
    assert!(out.status.success(), "check_sft.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

#[test]
fn shards_load_in_datasets_with_the_trl_shape_and_repeat_byte_for_byte() {
    let dir = scratch("export", "sft");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "mg", "--collector", "magma-gen", "--tasks", "21", "--seed", "5"]);
    assert_eq!(r.code, 0, "{r:?}");
    let want = query_json(BIN, l, "SELECT COUNT(*) AS n FROM selected WHERE run = 'mg'")[0]["n"].as_u64().unwrap();
    assert!(want > 100, "{want}");

    let a = dir.join("a");
    let b = dir.join("b");
    for out in [&a, &b] {
        let r = run(
            BIN,
            &["export", "sft", "--lake", l, "--run", "mg", "--out", out.to_str().unwrap(), "--shard-rows", "100"],
        );
        assert_eq!(r.code, 0, "{r:?}");
    }
    assert_eq!(digests(&a), digests(&b), "two exports differ");
    let shards = want.div_ceil(100);
    let names: Vec<String> = (0..shards).map(|i| format!("train-{i:05}-of-{shards:05}.parquet")).collect();
    let mut files: Vec<String> = std::fs::read_dir(a.join("data"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(files, names);
    if let Some(summary) = check_with_datasets(&a, "shards_load_in_datasets") {
        assert_eq!(summary["pyarrow_rows"].as_u64(), Some(want));
        assert_eq!(summary["datasets_rows"].as_u64(), Some(want));
        let files: Vec<String> = serde_json::from_value(summary["files"].clone()).unwrap();
        assert_eq!(files, names);
        let origins: Vec<String> = serde_json::from_value(summary["origins"].clone()).unwrap();
        assert!(origins.contains(&"coach_correction".to_string()), "{origins:?}");
        assert_eq!(summary["scenarios"].as_array().unwrap().len(), 7);
    }
    let card = std::fs::read_to_string(a.join("README.md")).unwrap();
    assert!(card.contains("path: data/train-*.parquet") && card.contains(&format!("{want} rows")), "{card}");

    // Re-exporting into the same directory with other shards leaves none behind.
    let r = run(BIN, &["export", "sft", "--lake", l, "--run", "mg", "--out", a.to_str().unwrap()]);
    assert_eq!(r.code, 0, "{r:?}");
    let left: Vec<_> = std::fs::read_dir(a.join("data")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("train-00000-of-00001.parquet")]);

    // JSON lines, zstd-compressed: the same rows.
    let j = dir.join("j");
    let r = run(BIN, &["export", "sft", "--lake", l, "--run", "mg", "--out", j.to_str().unwrap(), "--format", "jsonl"]);
    assert_eq!(r.code, 0, "{r:?}");
    if let Some(summary) = check_with_datasets(&j, "shards_load_in_datasets (jsonl)") {
        assert_eq!(summary["datasets_rows"].as_u64(), Some(want));
    }

    // The prompt is the chat the policy saw: what replay rebuilds for the node.
    let bytes = std::fs::read(j.join("data/train-00000-of-00001.jsonl.zst")).unwrap();
    let text = String::from_utf8(zstd::decode_all(&bytes[..]).unwrap()).unwrap();
    let rows: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for row in rows.iter().step_by(rows.len() / 7) {
        let node = row["node"].as_u64().unwrap().to_string();
        let r = run(BIN, &["replay", "state", "--lake", l, "--run", "mg", "--node", &node, "--json"]);
        assert_eq!(r.code, 0, "{r:?}");
        let state: Value = serde_json::from_str(&r.stdout).unwrap();
        let history = state["history"].as_array().unwrap();
        let prompt = row["prompt"].as_array().unwrap();
        assert_eq!(prompt.len(), history.len(), "node {node}");
        for (p, h) in prompt.iter().zip(history) {
            assert_eq!(p["role"], h["role"]);
            assert_eq!(p["content"], h["content"]);
            assert_eq!(p["tool_calls"].as_array().map_or(0, Vec::len), h["tool_calls"].as_array().map_or(0, Vec::len));
        }
    }
}

#[test]
fn export_errors_are_one_line() {
    let dir = scratch("export", "errors");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "r", "--collector", "rollout", "--tasks", "3"]);
    assert_eq!(r.code, 0, "{r:?}");
    let out = dir.join("out");
    let o = out.to_str().unwrap();
    assert_one_line_error(
        &run(BIN, &["export", "sft", "--lake", l, "--run", "nope", "--out", o]),
        "unknown run \"nope\"",
    );
    assert_one_line_error(&run(BIN, &["export", "sft", "--lake", "/no/lake", "--run", "r", "--out", o]), "no lake at");
    assert_one_line_error(
        &run(BIN, &["export", "sft", "--lake", l, "--run", "r", "--out", o, "--format", "csv"]),
        "csv",
    );
    assert!(!out.exists(), "a failed export wrote {}", out.display());
}

#[test]
fn unvalidated_labels_of_autotraj_and_no_reexec_export_as_such() {
    let dir = scratch("export", "labels");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    for (run_name, collector, policy) in [
        ("at", "autotraj", "noisy-oracle:large"),
        ("nr", "no-reexec", "noisy-oracle:small"),
        ("cl", "cleaner", "noisy-oracle:large"),
    ] {
        let r = run(
            BIN,
            &["gen", "--lake", l, "--run", run_name, "--collector", collector, "--policy", policy, "--tasks", "42"],
        );
        assert_eq!(r.code, 0, "{r:?}");
    }
    let counts =
        query_json(BIN, l, "SELECT run, source, COUNT(*) AS n FROM selected GROUP BY run, source ORDER BY run, source");
    let n = |run_name: &str, source: &str| {
        counts.iter().find(|c| c["run"] == run_name && c["source"] == source).map_or(0, |c| c["n"].as_u64().unwrap())
    };
    assert!(n("at", "label") > 0 && n("nr", "label") > 0, "{counts:?}");
    assert_eq!(n("cl", "label"), 0, "cleaner's replacements are executed and validated, never labels");
    // autotraj labels include prefix steps (with a child) and repairs (without).
    let at = query_json(
        BIN,
        l,
        "SELECT COUNT(child) AS prefix, COUNT(*) - COUNT(child) AS repairs FROM selected WHERE run = 'at' AND source = 'label'",
    );
    assert!(at[0]["prefix"].as_u64().unwrap() > 0 && at[0]["repairs"].as_u64().unwrap() > 0, "{at:?}");
    for run_name in ["at", "nr"] {
        let out = dir.join(format!("sft-{run_name}"));
        let r = run(BIN, &["export", "sft", "--lake", l, "--run", run_name, "--out", out.to_str().unwrap()]);
        assert_eq!(r.code, 0, "{r:?}");
        let Some(summary) = check_with_datasets(&out, "labels_export") else { continue };
        let sources: Vec<String> = serde_json::from_value(summary["sources"].clone()).unwrap();
        assert_eq!(sources, ["label", "validated"], "{run_name}");
        assert_eq!(summary["datasets_rows"].as_u64(), Some(n(run_name, "label") + n(run_name, "validated")));
    }
}
