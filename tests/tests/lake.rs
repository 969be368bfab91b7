//! The lake through the CLI: byte-identical whatever `--jobs` is; SIGKILL at
//! random moments loses only uncommitted batches and `--resume` finishes
//! with the same bytes as an uninterrupted run; rebuild regenerates Parquet
//! from MCAP alone; corrupt files give one-line errors naming the file and
//! nothing committed is lost or rewritten.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use magma_replay::Rng;
use magma_tests::{assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");
const TASKS: &str = "48";

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("lake", name)
}

fn gen_args<'a>(lake: &'a str, jobs: &'a str, resume: bool) -> Vec<&'a str> {
    let mut a = vec![
        "gen",
        "--lake",
        lake,
        "--run",
        "r",
        "--collector",
        "rollout",
        "--tasks",
        TASKS,
        "--seed",
        "11",
        "--jobs",
        jobs,
    ];
    if resume {
        a.push("--resume");
    }
    a
}

fn generate(lake: &Path, jobs: &str) {
    let l = lake.to_str().unwrap();
    let r = run(BIN, &gen_args(l, jobs, false));
    assert_eq!(r.code, 0, "{r:?}");
}

/// A fresh lake of the reference run, in a directory of its own.
fn reference(name: &str) -> PathBuf {
    let lake = scratch(name);
    generate(&lake, "1");
    lake
}

#[test]
fn jobs_never_change_the_bytes() {
    let a = reference("jobs1");
    let b = scratch("jobs2");
    generate(&b, "2");
    assert_eq!(digests(&a), digests(&b));
    let r = run(BIN, &["lake", "check", "--lake", a.to_str().unwrap()]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = run(BIN, &["replay", "verify", "--lake", a.to_str().unwrap(), "--run", "r"]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("every state hash matches"), "{}", r.stdout);
}

#[test]
fn sigkill_then_resume_gives_the_uninterrupted_lake() {
    let want = digests(&reference("kill-reference"));
    let lake = scratch("killed");
    let l = lake.to_str().unwrap().to_string();
    let seed = 20261214;
    let mut rng = Rng::new(seed);
    let mut committed_before: BTreeMap<String, String> = BTreeMap::new();
    for kill in 0..8 {
        let mut child = Command::new(BIN)
            .args(gen_args(&l, "2", true))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(rng.range(30, 900) as u64));
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        if !lake.join("lake.json").exists() {
            continue;
        }
        // Nothing committed before this kill was lost or rewritten.
        let now = digests(&lake);
        for (f, d) in &committed_before {
            assert_eq!(now.get(f), Some(d), "seed {seed} kill {kill}: committed file {f} lost or rewritten");
        }
        let ingest_lake = magma_lake::Lake::open(&lake).unwrap();
        let checked = magma_lake::check::check(&ingest_lake).unwrap();
        assert!(checked.problems.is_empty(), "seed {seed} kill {kill}: {:?}", checked.problems);
        committed_before = ingest_lake
            .commits("r")
            .unwrap_or_default()
            .iter()
            .flat_map(|c| c.files.iter().map(|f| (f.path.clone(), f.blake3.clone())))
            .collect();
    }
    let r = run(BIN, &gen_args(&l, "2", true));
    assert_eq!(r.code, 0, "{r:?}");
    assert_eq!(digests(&lake), want, "seed {seed}: resumed lake differs from the uninterrupted one");
}

#[test]
fn a_second_gen_without_resume_is_refused_and_resume_of_a_finished_run_is_a_no_op() {
    let lake = reference("second");
    let l = lake.to_str().unwrap();
    let before = digests(&lake);
    assert_one_line_error(&run(BIN, &gen_args(l, "1", false)), "already exists");
    let r = run(BIN, &gen_args(l, "1", true));
    assert_eq!(r.code, 0, "{r:?}");
    assert_eq!(digests(&lake), before);
    let mut other = gen_args(l, "1", true);
    other[10] = "12";
    assert_one_line_error(&run(BIN, &other), "other settings");
}

#[test]
fn batch_tasks_sets_the_files_per_run_and_is_part_of_the_run() {
    let lake = scratch("batch-tasks");
    let l = lake.to_str().unwrap();
    let mut args = gen_args(l, "2", false);
    args.extend(["--batch-tasks", "20"]);
    let r = run(BIN, &args);
    assert_eq!(r.code, 0, "{r:?}");
    // 48 tasks in batches of 20: 3 batches (20, 20, 8) besides the run's own.
    assert!(r.stdout.contains("48 tasks in 3 batches"), "{}", r.stdout);
    let ingest_lake = magma_lake::Lake::open(&lake).unwrap();
    let commits = ingest_lake.commits("r").unwrap();
    let batches: Vec<&str> = commits.iter().map(|c| c.batch.as_str()).filter(|b| *b != "run").collect();
    assert_eq!(batches, ["batch-000000", "batch-000001", "batch-000002"]);
    let config = ingest_lake.read_run_config("r").unwrap();
    assert_eq!(config["batch_tasks"], 20);
    // The same events as the default batching: only the files differ.
    let default = reference("batch-tasks-default");
    // (the run's first event records its configuration, batch size included).
    let body = |lake: &Path| {
        let mut events = magma_tests::run_events(lake, "r");
        let n = events.len();
        events.retain(|e| !matches!(e, magma_schemas::events::Event::RunStarted(_)));
        assert_eq!(events.len(), n - 1);
        events
    };
    assert_eq!(body(&lake), body(&default));
    let r = run(BIN, &["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = run(BIN, &["replay", "verify", "--lake", l, "--run", "r"]);
    assert_eq!(r.code, 0, "{r:?}");
    // Resuming with another batch size would cut the tasks differently.
    let before = digests(&lake);
    let mut other = gen_args(l, "1", true);
    other.extend(["--batch-tasks", "8"]);
    assert_one_line_error(&run(BIN, &other), "other settings");
    assert_eq!(digests(&lake), before);
    let mut bad = gen_args(l, "1", false);
    bad[4] = "r2";
    bad.extend(["--batch-tasks", "0"]);
    assert_one_line_error(&run(BIN, &bad), "--batch-tasks must be 1..=4096");
}

#[test]
fn rebuild_regenerates_parquet_from_mcap_alone() {
    let lake = reference("rebuild");
    let l = lake.to_str().unwrap();
    let before = digests(&lake);
    let r = run(BIN, &["lake", "rebuild", "--lake", l, "--run", "r"]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("0 differed"), "{}", r.stdout);
    assert_eq!(digests(&lake), before);
    // Delete every Parquet file: the log alone brings them back, byte for byte.
    std::fs::remove_dir_all(lake.join("tables")).unwrap();
    let r = run(BIN, &["lake", "rebuild", "--lake", l, "--run", "r"]);
    assert_eq!(r.code, 0, "{r:?}");
    assert_eq!(digests(&lake), before);
}

fn corrupt_case(name: &str, damage: impl Fn(&Path) -> PathBuf, needle_of: impl Fn(&Path) -> String) {
    let lake = reference(&name.replace(' ', "-"));
    let l = lake.to_str().unwrap().to_string();
    let victim = damage(&lake);
    let before = digests(&lake);
    let needle = needle_of(&victim);
    assert_one_line_error(&run(BIN, &["lake", "check", "--lake", &l]), &needle);
    // The log is the source of truth: verify fails on a damaged log.
    if victim.extension().is_some_and(|e| e == "mcap") {
        assert_one_line_error(&run(BIN, &["replay", "verify", "--lake", &l, "--run", "r"]), &needle);
    }
    assert_eq!(digests(&lake), before, "{name}: a failed command changed the lake");
}

fn file(lake: &Path, rel: &str) -> PathBuf {
    lake.join(rel)
}

#[test]
fn truncated_mcap_is_a_one_line_error_naming_the_file() {
    corrupt_case(
        "truncated mcap",
        |lake| {
            let p = file(lake, "runs/r/log/batch-000001.mcap");
            let bytes = std::fs::read(&p).unwrap();
            std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
            p
        },
        |p| p.file_name().unwrap().to_string_lossy().into_owned(),
    );
}

#[test]
fn flipped_bytes_in_a_chunk_are_a_one_line_error_naming_the_file() {
    corrupt_case(
        "flipped bytes",
        |lake| {
            let p = file(lake, "runs/r/log/batch-000002.mcap");
            let mut bytes = std::fs::read(&p).unwrap();
            let mid = bytes.len() / 3;
            for b in &mut bytes[mid..mid + 16] {
                *b ^= 0xA5;
            }
            std::fs::write(&p, &bytes).unwrap();
            p
        },
        |p| p.file_name().unwrap().to_string_lossy().into_owned(),
    );
}

#[test]
fn truncated_parquet_footer_is_a_one_line_error_naming_the_file() {
    corrupt_case(
        "parquet footer",
        |lake| {
            let p = file(lake, "tables/transitions/run=r/batch-000000.parquet");
            let bytes = std::fs::read(&p).unwrap();
            std::fs::write(&p, &bytes[..bytes.len() - 12]).unwrap();
            p
        },
        |p| p.file_name().unwrap().to_string_lossy().into_owned(),
    );
}

#[test]
fn unknown_format_version_is_a_one_line_error() {
    let lake = reference("version");
    let l = lake.to_str().unwrap();
    let manifest = lake.join("lake.json");
    let text = std::fs::read_to_string(&manifest)
        .unwrap()
        .replace(&format!("\"format\": {}", magma_schemas::FORMAT_VERSION), "\"format\": 99");
    std::fs::write(&manifest, text).unwrap();
    let before = digests(&lake);
    for args in [vec!["lake", "check", "--lake", l], vec!["replay", "verify", "--lake", l, "--run", "r"]] {
        assert_one_line_error(&run(BIN, &args), "unknown format version 99");
    }
    assert_one_line_error(&run(BIN, &gen_args(l, "1", true)), "unknown format version 99");
    assert_eq!(digests(&lake), before);
}

#[test]
fn bad_lake_run_and_node_are_one_line_errors() {
    let lake = reference("bad-input");
    let l = lake.to_str().unwrap();
    assert_one_line_error(&run(BIN, &["replay", "verify", "--lake", "/nonexistent/lake", "--run", "r"]), "no lake at");
    assert_one_line_error(&run(BIN, &["replay", "verify", "--lake", l, "--run", "nope"]), "unknown run \"nope\"");
    assert_one_line_error(&run(BIN, &["replay", "state", "--lake", l, "--run", "r", "--node", "77"]), "no node 77");
    assert_one_line_error(
        &run(BIN, &["replay", "state", "--lake", l, "--run", "r", "--node", "999999999999"]),
        "no committed task",
    );
}

#[test]
fn replay_state_prints_observation_history_and_privileged_latent() {
    let lake = reference("state");
    let l = lake.to_str().unwrap();
    // Node 3 of task 5.
    let node = ((5u64 << 32) | 3).to_string();
    let r = run(BIN, &["replay", "state", "--lake", l, "--run", "r", "--node", &node, "--json"]);
    assert_eq!(r.code, 0, "{r:?}");
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["node"]["node"].as_u64().unwrap(), (5u64 << 32) | 3);
    assert_eq!(v["state_hash"], v["node"]["state_hash"]);
    assert!(v["history"].as_array().unwrap().len() >= 3);
    assert_eq!(v["history"][0]["role"], "system");
    assert!(v["privileged"]["latent"].is_object());
    assert!(v["observation"]["attributes"].is_object());
    let text = run(BIN, &["replay", "state", "--lake", l, "--run", "r", "--node", &node]);
    assert!(text.stdout.contains("PRIVILEGED"), "{}", text.stdout);
}
