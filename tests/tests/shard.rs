//! `magma gen --shard K/N`: the paper-180 plan collected by one process and
//! by four shards writing one run at once (one of them SIGKILLed after its
//! first commit and resumed) gives the same lake: every file but the
//! shards' partition and lock files byte for byte, every table hashed by
//! DuckDB and every log by the `mcap` reader alike, and the same answers
//! from `lake check`, `replay verify`, `query`, `metrics`, `export sft`,
//! `lake files`, `lake views` and `report`. Bad shards, a second process
//! on a held shard, `--shard auto` without a scheduler and a shard whose
//! settings differ from the run's are one-line errors that write nothing.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use magma_lake::Lake;
use magma_lake::shard::Shard;
use magma_tests::{Run, assert_one_line_error, digests, python_or_skip, scratch, workspace_root};

const BIN: &str = env!("CARGO_BIN_EXE_magma");
/// What `--shard auto` reads: scrubbed from every child, so a test run
/// inside a Slurm job or a Kubernetes pod sees none.
const SCHEDULER_VARS: &[&str] = &[
    "SLURM_ARRAY_TASK_ID",
    "SLURM_ARRAY_TASK_MIN",
    "SLURM_ARRAY_TASK_MAX",
    "SLURM_ARRAY_TASK_COUNT",
    "SLURM_ARRAY_TASK_STEP",
    "JOB_COMPLETION_INDEX",
    "MAGMA_SHARD_COUNT",
];

fn command(args: &[String], env: &[(&str, &str)]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args).stdin(Stdio::null());
    for v in SCHEDULER_VARS {
        c.env_remove(v);
    }
    c.envs(env.iter().copied());
    c
}

fn magma_env(args: &[String], env: &[(&str, &str)]) -> Run {
    let out = command(args, env).output().unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn magma(args: &[String]) -> Run {
    magma_env(args, &[])
}

fn ok(r: &Run) -> &Run {
    assert_eq!(r.code, 0, "{r:?}");
    r
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

/// `magma gen` into `run` of `lake` with `flags`, then `extra`.
fn gen_args(lake: &Path, run: &str, flags: &[&str], extra: &[&str]) -> Vec<String> {
    let mut a = strings(&["gen", "--lake", lake.to_str().unwrap(), "--run", run]);
    a.extend(strings(flags));
    a.extend(strings(extra));
    a
}

/// The files a sharded run has beside the one-process run's: its
/// partition and its shards' lock files (empty once released).
fn shard_files(run: &str, count: u32) -> Vec<String> {
    let mut out = vec![format!("runs/{run}/shards.json")];
    out.extend((0..count).map(|k| format!("runs/{run}/shards/{k}.lock")));
    out.sort();
    out
}

/// Asserts the lake at `sharded` is the one at `one`, file for file,
/// beside the shards' own files of `runs` (name, count).
fn check_same_files(one: &Path, sharded: &Path, runs: &[(&str, u32)]) {
    let (a, mut b) = (digests(one), digests(sharded));
    let mut extra: Vec<String> = runs.iter().flat_map(|(r, n)| shard_files(r, *n)).collect();
    extra.sort();
    let mut found: Vec<String> = b.keys().filter(|k| !a.contains_key(*k)).cloned().collect();
    found.sort();
    assert_eq!(found, extra, "files only the sharded lake has");
    for f in &extra {
        let bytes = std::fs::read(sharded.join(f)).unwrap();
        if f.ends_with(".lock") {
            assert!(bytes.is_empty(), "{f} holds {:?} after its writer ended", String::from_utf8_lossy(&bytes));
        }
        b.remove(f);
    }
    let empty_run_lock = blake3::hash(b"").to_hex().to_string();
    for (f, d) in &a {
        assert_eq!(b.get(f), Some(d), "{f} differs or is missing in the sharded lake");
        if f.ends_with("writer.lock") {
            assert_eq!(d, &empty_run_lock, "{f}");
        }
    }
    assert_eq!(a.len(), b.len());
}

/// `table_hashes.py` on `lake`: every table's rows and md5 by DuckDB, every
/// run's log by the `mcap` reader.
fn outside_hashes(python: &Path, lake: &Path) -> serde_json::Value {
    let out =
        Command::new(python).arg(workspace_root().join("tests/python/table_hashes.py")).arg(lake).output().unwrap();
    assert!(out.status.success(), "table_hashes.py: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Commit records of `run` in `lake` whose batch `shard` owns.
fn committed_by(lake: &Path, run: &str, shard: Shard) -> usize {
    Lake::open(lake).unwrap().commits(run).unwrap().iter().filter(|c| shard.owns_batch(&c.batch)).count()
}

/// The output of `args` with `lake`'s path replaced by `LAKE`, asserting it
/// succeeds.
fn output_of(args: &[&str], lake: &Path) -> String {
    let l = lake.to_str().unwrap();
    let args: Vec<String> = args.iter().map(|a| a.replace("LAKE", l)).collect();
    ok(&magma(&args)).stdout.replace(l, "LAKE")
}

#[test]
fn four_shards_of_paper_180_one_killed_and_resumed_equal_one_process() {
    let plan = workspace_root().join("data/plans/paper-180.toml");
    let plan = plan.to_str().unwrap();
    let flags = ["--collector", "best-of-n", "--plan", plan, "--seed", "3", "--batch-tasks", "4"];
    // The same folder name in two places: the report names the lake's folder.
    let (one, sharded) = (scratch("shard", "one").join("lake"), scratch("shard", "four").join("lake"));
    let t0 = Instant::now();
    let r = ok(&magma(&gen_args(&one, "p", &flags, &[]))).stdout.clone();
    assert!(r.contains("run p: 180 tasks in 45 batches"), "{r}");
    let t_one = t0.elapsed();

    // Four shards at once, each a process of its own; shard 2 is killed
    // once it has committed a batch and before it has committed them all.
    let t0 = Instant::now();
    let spawn = |k: u32, extra: &[&str]| -> Child {
        let shard = format!("{k}/4");
        let mut args = gen_args(&sharded, "p", &flags, &["--shard", &shard]);
        args.extend(strings(extra));
        command(&args, &[]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
    };
    let mut children: Vec<(u32, Child)> = (0..4).map(|k| (k, spawn(k, &[]))).collect();
    let victim = Shard::new(2, 4).unwrap();
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let n = if sharded.join("lake.json").exists() { committed_by(&sharded, "p", victim) } else { 0 };
        if n >= 1 {
            break;
        }
        assert!(Instant::now() < deadline, "shard 2 committed nothing in 600 s");
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut killed = children.remove(2).1;
    killed.kill().unwrap(); // SIGKILL
    let status = killed.wait().unwrap();
    assert!(status.code().is_none(), "shard 2 ended before its kill: {status:?}");
    let at_kill = committed_by(&sharded, "p", victim);
    // Batches 2, 6, ..., 42: eleven.
    assert!(at_kill < 11, "shard 2 had committed all its batches when killed");
    for (k, c) in children {
        let out = c.wait_with_output().unwrap();
        assert!(out.status.success(), "shard {k}: {}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout);
        let batches = if k < 1 { 12 } else { 11 };
        assert!(text.contains(&format!("shard {k}/4 of run p: ")), "{text}");
        assert!(text.contains(&format!(" in {batches} batches (0 already committed")), "shard {k}: {text}");
    }
    // The run is readable while shard 2 is missing batches: the other
    // shards' batches and what shard 2 committed.
    let tasks = magma_tests::query_json(BIN, sharded.to_str().unwrap(), "SELECT count(*) AS n FROM tasks");
    assert_eq!(tasks[0]["n"], serde_json::json!(180 - 4 * (11 - at_kill)), "tasks committed before the resume");
    // Shard 2 again, without --resume: refused; with it, finished.
    let again = magma(&gen_args(&sharded, "p", &flags, &["--shard", "2/4"]));
    assert_one_line_error(&again, "shard 2/4 of run \"p\" was started before");
    let resumed = ok(&magma(&gen_args(&sharded, "p", &flags, &["--shard", "2/4", "--resume"]))).stdout.clone();
    assert!(
        resumed.contains(&format!("shard 2/4 of run p: 44 tasks in 11 batches ({at_kill} already committed")),
        "{resumed}"
    );
    let t_sharded = t0.elapsed();
    eprintln!(
        "paper-180, best-of-n: one process {:.1} s; four shards, one killed and resumed, {:.1} s",
        t_one.as_secs_f64(),
        t_sharded.as_secs_f64()
    );

    // The same files, but for the shards' own.
    check_same_files(&one, &sharded, &[("p", 4)]);
    // Every table and log, hashed by DuckDB and the mcap reader.
    if let Some(python) = python_or_skip("requirements.txt", "four_shards_of_paper_180 (DuckDB hashes)") {
        let (a, b) = (outside_hashes(&python, &one), outside_hashes(&python, &sharded));
        let tables = a["tables"].as_object().unwrap();
        for t in
            ["tasks", "stages", "nodes", "transitions", "model_calls", "rollouts", "rollout_edges", "chat_messages"]
        {
            assert!(tables.get(t).is_some_and(|v| v[0].as_u64() > Some(0)), "no rows of {t}: {a}");
        }
        assert_eq!(tables["tasks"][0], 180);
        assert_eq!(a, b, "DuckDB's (or mcap's) hashes differ between one process and four shards");
    }
    // Every reader sees the union.
    for args in [
        &["lake", "check", "--lake", "LAKE"][..],
        &["replay", "verify", "--lake", "LAKE", "--run", "p"],
        &["metrics", "--lake", "LAKE"],
        &[
            "query",
            "--lake",
            "LAKE",
            "--format",
            "csv",
            "SELECT count(*), sum(succ), count(DISTINCT task) FROM subtree_success",
        ],
        &["query", "--lake", "LAKE", "--format", "csv", "SELECT * FROM stage_coverage"],
        &["lake", "files", "--lake", "LAKE", "--json"],
        &["lake", "views", "--lake", "LAKE", "--dialect", "spark"],
    ] {
        let (a, b) = (output_of(args, &one), output_of(args, &sharded));
        assert_eq!(a, b, "{args:?}");
        if args[0] == "lake" && args[1] == "check" {
            assert!(!a.contains("stray") && !a.contains("in progress"), "{a}");
        }
        if args[0] == "replay" {
            assert!(a.contains("every state hash matches"), "{a}");
        }
    }
    // The report (84 s a lake in the dev profile on paper-180) is
    // compared on the smaller sharded runs below.
    check_same_output("export", &["export", "sft", "--lake", "LAKE", "--run", "p", "--out", "OUT"], &one, &sharded);
    for d in [one, sharded] {
        std::fs::remove_dir_all(d.parent().unwrap()).unwrap();
    }
}

/// Asserts the folder `args` writes at `OUT` is the same for the lakes
/// `one` and `sharded`.
fn check_same_output(what: &str, args: &[&str], one: &Path, sharded: &Path) {
    let outs: Vec<BTreeMap<String, String>> = [one, sharded]
        .iter()
        .map(|lake| {
            let out = lake.with_extension(what);
            let args: Vec<&str> = args.iter().map(|a| if *a == "OUT" { out.to_str().unwrap() } else { a }).collect();
            output_of(&args, lake);
            let d = digests(&out);
            std::fs::remove_dir_all(&out).unwrap();
            d
        })
        .collect();
    assert!(outs[0].len() > 1, "{what} wrote {:?}", outs[0]);
    assert_eq!(outs[0], outs[1], "{what} of one process and of the shards");
}

/// A run of six rollout tasks in batches of two (batches 0 and 2 are shard
/// 0's of two, batch 1 shard 1's).
const SMALL: &[&str] = &["--collector", "rollout", "--tasks", "6", "--batch-tasks", "2", "--seed", "5"];

/// Asserts `args` fail with one line naming `needle` and change nothing in
/// `lake` (which may not exist).
fn refused(args: &[String], env: &[(&str, &str)], lake: &Path, needle: &str) {
    let before = lake.exists().then(|| digests(lake));
    let r = magma_env(args, env);
    assert_one_line_error(&r, needle);
    assert_eq!(lake.exists().then(|| digests(lake)), before, "{args:?} wrote into {}", lake.display());
}

#[test]
fn bad_shards_held_shards_and_other_settings_are_one_line_errors_that_write_nothing() {
    let lake = scratch("shard", "bad").join("lake");
    for (shard, needle) in [
        ("5/4", "--shard \"5/4\": K counts from 0: shards of 4 are 0..=3, got 5"),
        ("0/0", "--shard \"0/0\": N must be 1..="),
        ("1/0", "--shard \"1/0\": N must be 1..="),
        ("abc", "--shard \"abc\": expected K/N"),
        ("auto", "--shard auto: no job array variables are set"),
    ] {
        refused(&gen_args(&lake, "r", SMALL, &["--shard", shard]), &[], &lake, needle);
        assert!(!lake.exists(), "--shard {shard} created the lake");
    }
    refused(
        &gen_args(&lake, "r", SMALL, &["--shard", "auto"]),
        &[("JOB_COMPLETION_INDEX", "1")],
        &lake,
        "MAGMA_SHARD_COUNT is not",
    );

    ok(&magma(&gen_args(&lake, "r", SMALL, &["--shard", "0/2"])));
    // Shard 1 with other settings, another plan or another count.
    let seed9: Vec<&str> = SMALL.iter().map(|a| if *a == "5" { "9" } else { a }).collect();
    refused(&gen_args(&lake, "r", &seed9, &["--shard", "1/2"]), &[], &lake, "seed: 5 -> 9 (--seed)");
    let tasks7: Vec<&str> = SMALL.iter().map(|a| if *a == "6" { "7" } else { a }).collect();
    refused(&gen_args(&lake, "r", &tasks7, &["--shard", "1/2"]), &[], &lake, "(--plan or --tasks)");
    refused(&gen_args(&lake, "r", SMALL, &["--shard", "1/3"]), &[], &lake, "is collected in 2 shards");
    refused(&gen_args(&lake, "r", SMALL, &["--shard", "0/2"]), &[], &lake, "shard 0/2 of run \"r\" was started before");
    assert!(!lake.join("runs/r/shards/1.lock").exists(), "a refused shard left its lock file");

    // Another process holds shard 1 (this one): the binary claiming it
    // refuses naming it, and so does every whole-run writer; readers read.
    let ingest = Lake::open(&lake).unwrap();
    let held = ingest.lock_shard("r", Shard::new(1, 2).unwrap(), "gen --shard 1/2").unwrap();
    let me = format!("pid {} (`magma gen --shard 1/2`)", std::process::id());
    for resume in [false, true] {
        let extra: &[&str] = if resume { &["--shard", "1/2", "--resume"] } else { &["--shard", "1/2"] };
        refused(
            &gen_args(&lake, "r", SMALL, extra),
            &[],
            &lake,
            &format!("shard 1/2 of run \"r\" is being written by {me}"),
        );
    }
    let l = lake.to_str().unwrap();
    let whole_run = format!("run \"r\" is being written by 1 shard(s) (shard 1: {me})");
    refused(&gen_args(&lake, "r", SMALL, &["--resume"]), &[], &lake, &whole_run);
    refused(&strings(&["lake", "rebuild", "--lake", l, "--run", "r"]), &[], &lake, &whole_run);
    let check = ok(&magma(&strings(&["lake", "check", "--lake", l]))).stdout.clone();
    assert!(check.contains(&format!("in progress: run r is being written by pid {}", std::process::id())), "{check}");
    drop(held);

    // Shard 1 from a Kubernetes index finishes the run: the union is the
    // one-process run. So for a Slurm array counted from 1.
    let r = ok(&magma_env(
        &gen_args(&lake, "r", SMALL, &["--shard", "auto", "--resume"]),
        &[("JOB_COMPLETION_INDEX", "1"), ("MAGMA_SHARD_COUNT", "2")],
    ))
    .stdout
    .clone();
    assert!(r.contains("shard 1/2 of run r: 2 tasks in 1 batches"), "{r}");
    for id in ["1", "2"] {
        let slurm = [
            ("SLURM_ARRAY_TASK_ID", id),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ];
        ok(&magma_env(&gen_args(&lake, "s", SMALL, &["--shard", "auto"]), &slurm));
    }
    // Once every shard is done, the whole-run writers are free again.
    let one = scratch("shard", "bad-one").join("lake");
    for run in ["r", "s"] {
        ok(&magma(&gen_args(&one, run, SMALL, &[])));
    }
    // The one-process lake's commands leave its lock files empty, as the
    // shards' do; the locks' holders are the only difference.
    check_same_files(&one, &lake, &[("r", 2), ("s", 2)]);
    check_same_output("report", &["report", "--lake", "LAKE", "--out", "OUT"], &one, &lake);
    ok(&magma(&strings(&["lake", "check", "--lake", l])));
    ok(&magma(&gen_args(&lake, "r", SMALL, &["--resume"])));
    for d in [lake, one] {
        std::fs::remove_dir_all(d.parent().unwrap()).unwrap();
    }
}

/// A shard killed mid-batch leaves stray files that `lake check` reports
/// as stray (not in progress) even while another shard of the run is
/// live, and that its own next start sweeps, leaving the live shard's
/// files alone. Three shards of `SMALL`: shard K has batch K.
#[test]
fn a_killed_shards_strays_are_its_own_to_sweep() {
    let lake = scratch("shard", "stray");
    ok(&magma(&gen_args(&lake, "r", SMALL, &["--shard", "2/3"])));
    // What a shard 0 killed in its batch and a live shard 1 in its own
    // leave: staging folders and a file renamed into place.
    let put = |rel: &str| {
        let p = lake.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, b"partial").unwrap();
    };
    let killed = ["runs/r/staging/batch-000000/batch-000000.mcap", "tables/nodes/run=r/batch-000000.parquet"];
    let live = ["runs/r/staging/batch-000001/batch-000001.mcap", "runs/r/log/batch-000001.mcap"];
    for f in killed.iter().chain(&live) {
        put(f);
    }
    let ingest = Lake::open(&lake).unwrap();
    let held = ingest.lock_shard("r", Shard::new(1, 3).unwrap(), "gen --shard 1/3").unwrap();
    let check = magma(&strings(&["lake", "check", "--lake", lake.to_str().unwrap()]));
    for f in killed {
        assert!(check.stdout.contains(&format!("stray: {f}")), "{f}: {}", check.stdout);
    }
    for f in live {
        assert!(!check.stdout.contains(&format!("stray: {f}")), "{f}: {}", check.stdout);
    }
    assert!(check.stdout.contains("`magma gen --shard 1/3`), 2 uncommitted files"), "{}", check.stdout);
    let r = ok(&magma(&gen_args(&lake, "r", SMALL, &["--shard", "0/3"]))).stdout.clone();
    assert!(r.contains("2 stale files swept"), "{r}");
    // Shard 0's strays are gone (its batch, written since, replaced the
    // table file); shard 1's are left to it.
    for f in killed {
        assert!(std::fs::read(lake.join(f)).ok().is_none_or(|b| b != b"partial"), "{f} survived shard 0's sweep");
    }
    for f in live {
        assert_eq!(std::fs::read(lake.join(f)).unwrap(), b"partial", "shard 0 swept shard 1's {f}");
    }
    drop(held);
    // Shard 1 resumed sweeps its strays; the union is then whole.
    let r = ok(&magma(&gen_args(&lake, "r", SMALL, &["--shard", "1/3", "--resume"]))).stdout.clone();
    assert!(r.contains("2 stale files swept"), "{r}");
    ok(&magma(&strings(&["lake", "check", "--lake", lake.to_str().unwrap()])));
    std::fs::remove_dir_all(&lake).unwrap();
}
