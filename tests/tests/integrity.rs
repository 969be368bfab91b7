//! The lake cannot be broken by its users: readers (query, metrics, export,
//! replay, check) run beside a writer without an error and each sees whole
//! committed batches; one writer per run, the second refused naming the
//! first's pid; SIGKILLs at seeded random moments of campaigns (one run,
//! and two runs written at once into one lake) followed by `--resume` give
//! the uninterrupted lake byte for byte; damaged, deleted and truncated
//! committed files are named by `lake check`, refused by readers, and
//! restored byte for byte by `lake check --repair`; nothing writes into the
//! lake through the read path; stray files are reported and removed;
//! `lake drop-run` removes a run at once.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use magma_lake::Lake;
use magma_models::openai_stub::{Reply, Stub};
use magma_replay::Rng;
use magma_tests::{Run, assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("integrity", name)
}

/// `gen` of run `run` into `lake`: rollout, `tasks` tasks of batches of 2.
fn gen_args(lake: &Path, run: &str, tasks: u32, seed: u64, jobs: u32, resume: bool) -> Vec<String> {
    let mut a: Vec<String> = [
        "gen",
        "--lake",
        lake.to_str().unwrap(),
        "--run",
        run,
        "--collector",
        "rollout",
        "--tasks",
        &tasks.to_string(),
        "--seed",
        &seed.to_string(),
        "--batch-tasks",
        "2",
        "--jobs",
        &jobs.to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    if resume {
        a.push("--resume".into());
    }
    a
}

fn run_s(args: &[String]) -> Run {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    run(BIN, &a)
}

fn ok(r: &Run) {
    assert_eq!(r.code, 0, "{r:?}");
}

fn spawn(args: &[String]) -> Child {
    Command::new(BIN).args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// The batches of `run` committed now (none before the lake exists).
fn committed(lake: &Path, run: &str) -> BTreeSet<String> {
    match Lake::open(lake) {
        Ok(l) => l.commits(run).unwrap_or_default().into_iter().map(|c| c.batch).collect(),
        Err(_) => BTreeSet::new(),
    }
}

/// Rows per (run, task) of `table`, through `magma query`.
fn task_counts(r: &Run) -> BTreeMap<(String, u64), u64> {
    let rows: Vec<serde_json::Value> = serde_json::from_str(&r.stdout).expect("JSON rows");
    rows.iter()
        .map(|v| ((v["run"].as_str().unwrap().to_string(), v["task"].as_u64().unwrap()), v["n"].as_u64().unwrap()))
        .collect()
}

fn count_query(table: &str) -> String {
    format!("SELECT run, task, COUNT(*) AS n FROM {table} GROUP BY run, task ORDER BY run, task")
}

#[test]
fn readers_never_fail_and_see_whole_batches_while_gen_writes() {
    let dir = scratch("readers");
    let lake = dir.join("lake");
    let tables = ["nodes", "transitions"];
    // A served policy that answers slowly until the readers have run three
    // rounds beside the writer: a long campaign whose lake stays small (its
    // answer, plain text, ends each stage at once).
    let slow = Arc::new(AtomicBool::new(true));
    let s = slow.clone();
    let stub = Stub::start(move |_, _| {
        let text = Reply::Text("done".into());
        if s.load(Ordering::SeqCst) { Reply::Delay(Duration::from_millis(400), Box::new(text)) } else { text }
    });
    let mut args = gen_args(&lake, "w", 60, 3, 1, false);
    args.extend(["--policy".to_string(), format!("openai:{}#slow", stub.base_url())]);
    let mut writer = spawn(&args);
    let l = lake.to_str().unwrap().to_string();
    // Readers start once a batch of tasks is committed.
    let t0 = Instant::now();
    while committed(&lake, "w").len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(120), "the writer committed nothing");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Per round and table: the batches committed before and after the
    // query, and the rows per task it saw.
    type Seen = (BTreeSet<String>, BTreeSet<String>, BTreeMap<(String, u64), u64>);
    let mut seen: Vec<(usize, &str, Seen)> = Vec::new();
    let mut rounds_beside_writer = 0;
    let mut round = 0;
    loop {
        let writing = writer.try_wait().unwrap().is_none();
        for t in tables {
            let before = committed(&lake, "w");
            let r = run(BIN, &["query", "--lake", &l, "--format", "json", &count_query(t)]);
            ok(&r);
            seen.push((round, t, (before, committed(&lake, "w"), task_counts(&r))));
        }
        ok(&run(BIN, &["metrics", "--lake", &l]));
        let out = dir.join(format!("sft-{round}"));
        ok(&run(BIN, &["export", "sft", "--lake", &l, "--run", "w", "--out", out.to_str().unwrap()]));
        std::fs::remove_dir_all(&out).unwrap();
        ok(&run(BIN, &["replay", "verify", "--lake", &l, "--run", "w"]));
        let c = run(BIN, &["lake", "check", "--lake", &l]);
        ok(&c);
        assert!(!c.stdout.contains("stray:"), "a live writer's files reported stray: {}", c.stdout);
        eprintln!(
            "readers: round {round} ({}) at {:.1} s",
            if writing { "beside the writer" } else { "after" },
            t0.elapsed().as_secs_f64()
        );
        round += 1;
        if writing {
            rounds_beside_writer += 1;
            if rounds_beside_writer == 3 {
                slow.store(false, Ordering::SeqCst);
            }
        } else {
            break;
        }
    }
    let out = writer.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(rounds_beside_writer >= 3, "only {rounds_beside_writer} reader rounds ran beside the writer");
    // Every answer was a snapshot of whole batches: each batch committed
    // before the query is in it with all its rows, none committed after
    // it is, and each task has its final rows.
    let final_counts: BTreeMap<&str, BTreeMap<(String, u64), u64>> = tables
        .iter()
        .map(|t| (*t, task_counts(&run(BIN, &["query", "--lake", &l, "--format", "json", &count_query(t)]))))
        .collect();
    let batch_tasks: Vec<(String, Vec<u64>)> = Lake::open(&lake)
        .unwrap()
        .commits("w")
        .unwrap()
        .into_iter()
        .map(|c| (c.batch, c.tasks.into_iter().map(u64::from).collect()))
        .collect();
    assert_eq!(batch_tasks.len(), 31);
    let mut partial_snapshots = 0;
    for (round, t, (before, after, got)) in &seen {
        let final_n = &final_counts[t];
        let key = |k: &u64| ("w".to_string(), *k);
        for (b, tasks) in &batch_tasks {
            let has: Vec<&u64> = tasks.iter().filter(|k| final_n.contains_key(&key(k))).collect();
            let n = has.iter().filter(|k| got.contains_key(&key(k))).count();
            assert!(n == 0 || n == has.len(), "round {round}: {t}: batch {b} seen in part");
            if before.contains(b) {
                assert_eq!(n, has.len(), "round {round}: {t}: committed batch {b} missing");
            }
            if !after.contains(b) {
                assert_eq!(n, 0, "round {round}: {t}: uncommitted batch {b} read");
            }
        }
        for (k, n) in got {
            assert_eq!(final_n.get(k), Some(n), "round {round}: {t}: task {k:?} has {n} rows");
        }
        partial_snapshots += (got.len() < final_n.len()) as usize;
    }
    assert!(partial_snapshots >= 4, "only {partial_snapshots} answers saw a run in progress");
    ok(&run(BIN, &["lake", "check", "--lake", &l]));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn two_resumes_at_once_one_refuses_naming_the_other_twenty_times() {
    let dir = scratch("two-resumes");
    let (lake, reference) = (dir.join("lake"), dir.join("reference"));
    ok(&run_s(&gen_args(&reference, "r", 24, 7, 1, false)));
    let want = digests(&reference);
    let l = lake.to_str().unwrap();
    for i in 0..20 {
        if Lake::open(&lake).is_ok_and(|x| x.has_run("r")) {
            ok(&run(BIN, &["lake", "drop-run", "--lake", l, "--run", "r"]));
        }
        let args = gen_args(&lake, "r", 24, 7, 1, true);
        let (a, b) = (spawn(&args), spawn(&args));
        let pids = [a.id(), b.id()];
        let outs = [a.wait_with_output().unwrap(), b.wait_with_output().unwrap()];
        let won: Vec<usize> = (0..2).filter(|&k| outs[k].status.success()).collect();
        assert_eq!(won.len(), 1, "iteration {i}: exactly one writer must run: {outs:?}");
        let (w, lost) = (won[0], 1 - won[0]);
        let err = String::from_utf8_lossy(&outs[lost].stderr);
        let lines: Vec<&str> = err.lines().filter(|x| !x.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "iteration {i}: {err}");
        assert!(
            lines[0].contains(&format!("is being written by pid {}", pids[w])) && lines[0].contains("wait for it"),
            "iteration {i}: the refusal must name the writer's pid {}: {}",
            pids[w],
            lines[0]
        );
        ok(&run(BIN, &["lake", "check", "--lake", l]));
        ok(&run(BIN, &["replay", "verify", "--lake", l, "--run", "r"]));
        assert_eq!(digests(&lake), want, "iteration {i}: the lake differs from an uninterrupted run");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// SIGKILLs `kills` writers at seeded random moments while `runs` (name,
/// seed) are written at once into one lake, each followed by `--resume`;
/// whenever every run has finished, the lake must equal the uninterrupted
/// one and the runs are dropped to start over. Between kills, nothing
/// committed changes and `lake check` finds no problem.
fn chaos(name: &str, runs: &[(&str, u64)], kills: usize, seed: u64) {
    let dir = scratch(name);
    let (lake, reference) = (dir.join("lake"), dir.join("reference"));
    const TASKS: u32 = 24;
    for (r, s) in runs {
        ok(&run_s(&gen_args(&reference, r, TASKS, *s, 2, false)));
    }
    let want = digests(&reference);
    let mut rng = Rng::new(seed);
    let (mut killed, mut campaigns, mut staged, mut mid_commit) = (0, 0, 0, 0);
    let mut done: BTreeSet<&str> = BTreeSet::new();
    let mut before: BTreeMap<String, String> = BTreeMap::new();
    while killed < kills {
        let mut children: Vec<(&str, Child, Duration)> = runs
            .iter()
            .filter(|(r, _)| !done.contains(r))
            .map(|(r, s)| {
                (*r, spawn(&gen_args(&lake, r, TASKS, *s, 2, true)), Duration::from_millis(rng.range(20, 400) as u64))
            })
            .collect();
        children.sort_by_key(|c| c.2);
        let t0 = Instant::now();
        for (r, child, at) in &mut children {
            if let Some(wait) = at.checked_sub(t0.elapsed()) {
                std::thread::sleep(wait);
            }
            let _ = child.kill(); // SIGKILL
            let status = child.wait().unwrap();
            use std::os::unix::process::ExitStatusExt;
            if status.success() {
                done.insert(*r);
            } else if status.signal() == Some(9) {
                killed += 1;
            } else {
                let mut err = String::new();
                std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
                panic!("seed {seed}: run {r} failed on its own ({status}): {err}");
            }
        }
        let l = Lake::open(&lake).unwrap();
        let now = digests(&lake);
        for (f, d) in &before {
            assert_eq!(now.get(f), Some(d), "seed {seed} kill {killed}: committed file {f} lost or rewritten");
        }
        let checked = magma_lake::check::check(&l).unwrap();
        assert!(checked.problems.is_empty(), "seed {seed} kill {killed}: {:?}", checked.problems);
        // Where the kills landed, for the record: mid-batch (staged files)
        // or mid-commit (files in place that no commit names yet).
        staged += checked.stray.iter().any(|(p, _)| p.contains("/staging/")) as usize;
        mid_commit += checked.stray.iter().any(|(p, _)| p.starts_with("tables/") || p.contains("/log/")) as usize;
        before = runs
            .iter()
            .flat_map(|(r, _)| l.commits(r).unwrap_or_default())
            .flat_map(|c| c.files.into_iter().map(|f| (f.path, f.blake3)))
            .collect();
        if done.len() == runs.len() {
            assert_eq!(
                now, want,
                "seed {seed}: campaign {campaigns} after kill {killed} differs from the uninterrupted lake"
            );
            campaigns += 1;
            for (r, _) in runs {
                ok(&run(BIN, &["lake", "drop-run", "--lake", lake.to_str().unwrap(), "--run", r]));
            }
            done.clear();
            before.clear();
        }
    }
    for (r, s) in runs {
        if !done.contains(r) {
            ok(&run_s(&gen_args(&lake, r, TASKS, *s, 2, true)));
        }
    }
    assert_eq!(digests(&lake), want, "seed {seed}: the resumed lake differs from the uninterrupted one");
    eprintln!(
        "{name}: {killed} kills ({staged} left a batch in staging, {mid_commit} one in place without its commit), {campaigns} campaigns finished under them"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_hundred_sigkills_then_resume_give_the_uninterrupted_lake() {
    chaos("chaos-one", &[("r", 11)], 100, 20261217);
}

#[test]
fn a_hundred_sigkills_of_two_runs_written_at_once_give_the_uninterrupted_lake() {
    chaos("chaos-two", &[("a", 21), ("b", 22)], 100, 20261218);
}

/// A finished lake of two runs, made once; each test works on a copy.
fn base() -> &'static Path {
    static BASE: OnceLock<PathBuf> = OnceLock::new();
    BASE.get_or_init(|| {
        let lake = scratch("base");
        ok(&run_s(&gen_args(&lake, "r", 12, 5, 1, false)));
        ok(&run(
            BIN,
            &[
                "gen",
                "--lake",
                lake.to_str().unwrap(),
                "--run",
                "g",
                "--collector",
                "magma-gen",
                "--tasks",
                "7",
                "--seed",
                "2",
            ],
        ));
        lake
    })
}

fn copy_of_base(name: &str) -> PathBuf {
    let lake = scratch(name);
    copy_dir(base(), &lake);
    lake
}

/// Damages `rel` of a copy of the base lake with `damage`, then checks
/// what each reader and `lake check` say, and that `--repair` restores
/// the lake byte for byte.
fn check_damage(name: &str, rel: &str, damage: impl Fn(&Path), readers_refuse: &[&str]) {
    let lake = copy_of_base(name);
    let l = lake.to_str().unwrap();
    let want = digests(&lake);
    let path = lake.join(rel);
    damage(&path);
    let needle = path.display().to_string();
    assert_one_line_error(&run(BIN, &["lake", "check", "--lake", l]), &needle);
    for sql in readers_refuse {
        assert_one_line_error(&run(BIN, &["query", "--lake", l, sql]), &needle);
    }
    let damaged = digests(&lake);
    let r = run(BIN, &["lake", "check", "--lake", l, "--repair"]);
    ok(&r);
    assert!(r.stdout.contains(&format!("rebuilt {rel} from its MCAP log (byte-identical")), "{}", r.stdout);
    assert_eq!(digests(&lake), want, "{name}: repair did not restore the lake");
    assert_ne!(damaged, want);
    ok(&run(BIN, &["query", "--lake", l, readers_refuse.first().copied().unwrap_or("SELECT 1")]));
    std::fs::remove_dir_all(&lake).unwrap();
}

fn flip(path: &Path, at: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    for b in &mut bytes[at..at + 8] {
        *b ^= 0xA5;
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn eight_flipped_bytes_in_a_column_are_refused_by_readers_and_repaired() {
    let rel = "tables/transitions/run=r/batch-000002.parquet";
    check_damage(
        "flip-data",
        rel,
        |p| flip(p, std::fs::metadata(p).unwrap().len() as usize / 3),
        &["SELECT * FROM transitions"],
    );
}

#[test]
fn eight_flipped_bytes_in_a_footer_are_refused_by_readers_and_repaired() {
    let rel = "tables/nodes/run=g/batch-000000.parquet";
    check_damage(
        "flip-footer",
        rel,
        |p| flip(p, std::fs::metadata(p).unwrap().len() as usize - 40),
        &["SELECT COUNT(*) FROM nodes"],
    );
}

#[test]
fn a_deleted_committed_file_fails_query_and_metrics_naming_it_and_is_repaired() {
    let rel = "tables/rollouts/run=g/batch-000000.parquet";
    let delete = |p: &Path| std::fs::remove_file(p).unwrap();
    check_damage("deleted", rel, delete, &["SELECT COUNT(*) FROM rollouts"]);
    metrics_names_the_damaged_file("deleted-metrics", rel, delete);
}

/// `magma metrics` on a fresh copy of the base lake with `rel` damaged
/// fails with one line naming the file.
fn metrics_names_the_damaged_file(name: &str, rel: &str, damage: impl Fn(&Path)) {
    let lake = copy_of_base(name);
    damage(&lake.join(rel));
    assert_one_line_error(
        &run(BIN, &["metrics", "--lake", lake.to_str().unwrap()]),
        &lake.join(rel).display().to_string(),
    );
    std::fs::remove_dir_all(&lake).unwrap();
}

#[test]
fn a_truncated_committed_file_fails_query_and_metrics_naming_it_and_is_repaired() {
    let rel = "tables/transitions/run=g/batch-000000.parquet";
    let cut = |p: &Path| {
        let bytes = std::fs::read(p).unwrap();
        std::fs::write(p, &bytes[..bytes.len() - 100]).unwrap();
    };
    check_damage("truncated", rel, cut, &["SELECT COUNT(*) FROM transitions"]);
    metrics_names_the_damaged_file("truncated-metrics", rel, cut);
}

#[test]
fn a_damaged_log_is_named_and_not_repaired() {
    let lake = copy_of_base("damaged-log");
    let l = lake.to_str().unwrap();
    let p = lake.join("runs/g/log/batch-000000.mcap");
    flip(&p, std::fs::metadata(&p).unwrap().len() as usize / 2);
    let needle = p.display().to_string();
    assert_one_line_error(&run(BIN, &["lake", "check", "--lake", l]), &needle);
    assert_one_line_error(&run(BIN, &["replay", "verify", "--lake", l, "--run", "g"]), &needle);
    let r = run(BIN, &["lake", "check", "--lake", l, "--repair"]);
    assert_ne!(r.code, 0);
    assert!(r.stdout.contains("cannot be rebuilt") || r.stderr.contains("cannot be rebuilt"), "{r:?}");
    std::fs::remove_dir_all(&lake).unwrap();
}

#[test]
fn the_read_path_never_writes_into_the_lake() {
    let lake = copy_of_base("read-only");
    let l = lake.to_str().unwrap();
    let want = digests(&lake);
    let link = lake.parent().unwrap().join(format!("magma-integrity-link-{}", std::process::id()));
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(lake.join("tables"), &link).unwrap();
    let outside = lake.parent().unwrap().join(format!("magma-integrity-outside-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&outside);
    std::fs::create_dir_all(&outside).unwrap();
    let refused = [
        format!("COPY (SELECT 1 AS x) TO '{l}/lake.json' STORED AS CSV"),
        format!("COPY (SELECT * FROM nodes) TO '{l}/tables/nodes/run=r/x.parquet' STORED AS PARQUET"),
        format!(
            "COPY (SELECT 1 AS x) TO '{}/../{}/tables/y.csv' STORED AS CSV",
            outside.display(),
            lake.file_name().unwrap().to_str().unwrap()
        ),
        format!("COPY (SELECT 1 AS x) TO '{}/nodes/new/z.csv' STORED AS CSV", link.display()),
        format!("COPY (SELECT 1 AS x) TO 'file://{l}/runs/r/run.json' STORED AS JSON"),
        format!("CREATE EXTERNAL TABLE t STORED AS PARQUET LOCATION '{l}/tables/nodes/'"),
    ];
    for sql in &refused {
        assert_one_line_error(&run(BIN, &["query", "--lake", l, "--allow-write", sql]), "inside the lake");
    }
    // From inside the lake's folder, relative paths resolve there too.
    let r = Command::new(BIN)
        .args(["query", "--lake", ".", "--allow-write", "COPY (SELECT 1 AS x) TO 'tables/w.csv' STORED AS CSV"])
        .current_dir(&lake)
        .output()
        .unwrap();
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("inside the lake"), "{r:?}");
    for out in [lake.join("tables/transitions/run=r"), lake.join("export"), link.join("x")] {
        assert_one_line_error(
            &run(BIN, &["export", "sft", "--lake", l, "--run", "g", "--out", out.to_str().unwrap()]),
            "inside the lake",
        );
    }
    assert_eq!(digests(&lake), want, "the read path changed the lake");
    // Outside the lake, writing works.
    let csv = outside.join("ok.csv");
    ok(&run(
        BIN,
        &["query", "--lake", l, "--allow-write", &format!("COPY (SELECT 1 AS x) TO '{}' STORED AS CSV", csv.display())],
    ));
    assert!(csv.exists());
    std::fs::remove_file(&link).unwrap();
    std::fs::remove_dir_all(&outside).unwrap();
    std::fs::remove_dir_all(&lake).unwrap();
}

#[test]
fn stray_files_are_ignored_by_readers_reported_and_repaired() {
    let lake = copy_of_base("stray");
    let l = lake.to_str().unwrap();
    let want = digests(&lake);
    let counts = run(BIN, &["query", "--lake", l, "--format", "json", &count_query("transitions")]);
    ok(&counts);
    // What a writer killed at the worst moments leaves: a batch half
    // written in staging, one renamed into place without its commit
    // record, a temporary commit record; its pid, long gone.
    let staged = lake.join("runs/r/staging/batch-000009");
    std::fs::create_dir_all(&staged).unwrap();
    std::fs::copy(lake.join("tables/transitions/run=r/batch-000001.parquet"), staged.join("transitions.parquet"))
        .unwrap();
    std::fs::copy(
        lake.join("tables/transitions/run=r/batch-000001.parquet"),
        lake.join("tables/transitions/run=r/batch-000008.parquet"),
    )
    .unwrap();
    std::fs::copy(lake.join("runs/r/log/batch-000001.mcap"), lake.join("runs/r/log/batch-000008.mcap")).unwrap();
    std::fs::write(lake.join("runs/r/commits/.tmp-batch-000008.json"), "{").unwrap();
    std::fs::write(lake.join("runs/r/.tmp-run.json"), "{").unwrap();
    std::fs::write(lake.join("runs/r/writer.lock"), "999999999 gen\n").unwrap();
    // A partition of no run.
    std::fs::create_dir_all(lake.join("tables/nodes/run=gone")).unwrap();
    std::fs::copy(
        lake.join("tables/nodes/run=r/batch-000000.parquet"),
        lake.join("tables/nodes/run=gone/batch-000000.parquet"),
    )
    .unwrap();
    let after = run(BIN, &["query", "--lake", l, "--format", "json", &count_query("transitions")]);
    ok(&after);
    assert_eq!(after.stdout, counts.stdout, "a reader counted stray files");
    ok(&run(BIN, &["metrics", "--lake", l]));
    let c = run(BIN, &["lake", "check", "--lake", l]);
    ok(&c);
    for f in [
        "runs/r/staging/batch-000009/transitions.parquet",
        "tables/transitions/run=r/batch-000008.parquet",
        "runs/r/log/batch-000008.mcap",
        "runs/r/commits/.tmp-batch-000008.json",
        "runs/r/.tmp-run.json",
        "tables/nodes/run=gone/batch-000000.parquet",
    ] {
        assert!(c.stdout.contains(&format!("stray: {f}")), "{f} not reported: {}", c.stdout);
    }
    assert!(c.stdout.contains(&format!("`magma lake check --lake {l} --repair` removes them")), "{}", c.stdout);
    let r = run(BIN, &["lake", "check", "--lake", l, "--repair"]);
    ok(&r);
    assert_eq!(digests(&lake), want, "repair left or removed the wrong files: {}", r.stdout);
    let c = run(BIN, &["lake", "check", "--lake", l]);
    ok(&c);
    assert!(!c.stdout.contains("stray"), "{}", c.stdout);
    std::fs::remove_dir_all(&lake).unwrap();
}

#[test]
fn a_held_lock_refuses_every_writer_naming_its_pid_but_no_reader() {
    let lake = copy_of_base("held");
    let l = lake.to_str().unwrap();
    let ingest = Lake::open(&lake).unwrap();
    let lock = ingest.lock_writer("r", "gen").unwrap();
    let me = format!("is being written by pid {}", std::process::id());
    assert_one_line_error(&run_s(&gen_args(&lake, "r", 12, 5, 1, true)), &me);
    // A second fresh gen is refused by the lock too, and is not told to resume.
    let fresh = run_s(&gen_args(&lake, "r", 12, 5, 1, false));
    assert_one_line_error(&fresh, &me);
    assert!(!fresh.stderr.contains("--resume"), "{}", fresh.stderr);
    assert_one_line_error(&run(BIN, &["lake", "drop-run", "--lake", l, "--run", "r"]), &me);
    assert_one_line_error(&run(BIN, &["lake", "rebuild", "--lake", l, "--run", "r"]), &me);
    let c = run(BIN, &["lake", "check", "--lake", l]);
    ok(&c);
    assert!(
        c.stdout.contains(&format!("in progress: run r is being written by pid {}", std::process::id())),
        "{}",
        c.stdout
    );
    ok(&run(BIN, &["query", "--lake", l, "SELECT COUNT(*) FROM nodes"]));
    ok(&run(BIN, &["replay", "verify", "--lake", l, "--run", "r"]));
    let rep = run(BIN, &["lake", "check", "--lake", l, "--repair"]);
    ok(&rep);
    assert!(rep.stdout.contains("skipped run r: a writer holds it"), "{}", rep.stdout);
    drop(lock);
    // Released: the lock file is empty again, and a finished run is told
    // how to resume or drop it.
    assert_eq!(std::fs::read(lake.join("runs/r/writer.lock")).unwrap(), b"");
    assert_one_line_error(&run_s(&gen_args(&lake, "r", 12, 5, 1, false)), "no process is writing it");
    std::fs::remove_dir_all(&lake).unwrap();
}

#[test]
fn drop_run_removes_a_run_at_once_and_finishes_an_interrupted_drop() {
    let lake = copy_of_base("drop");
    let l = lake.to_str().unwrap();
    // The lake with run g alone.
    let only_g = scratch("drop-only-g");
    ok(&run(
        BIN,
        &[
            "gen",
            "--lake",
            only_g.to_str().unwrap(),
            "--run",
            "g",
            "--collector",
            "magma-gen",
            "--tasks",
            "7",
            "--seed",
            "2",
        ],
    ));
    let r = run(BIN, &["lake", "drop-run", "--lake", l, "--run", "r"]);
    ok(&r);
    assert!(r.stdout.contains("run r: dropped"), "{}", r.stdout);
    assert_eq!(digests(&lake), digests(&only_g));
    let runs = magma_tests::query_json(BIN, l, "SELECT DISTINCT run FROM nodes");
    assert_eq!(runs, vec![serde_json::json!({"run": "g"})]);
    assert_one_line_error(&run(BIN, &["lake", "drop-run", "--lake", l, "--run", "r"]), "unknown run \"r\"");
    // A drop stopped after its rename: out of view, finished by the next.
    std::fs::rename(lake.join("runs/g"), lake.join("runs/.drop-g")).unwrap();
    let n = magma_tests::query_json(BIN, l, "SELECT COUNT(*) AS n FROM nodes");
    assert_eq!(n[0]["n"], 0);
    let c = run(BIN, &["lake", "check", "--lake", l]);
    ok(&c);
    assert!(
        c.stdout.contains(&format!("half dropped: run g; `magma lake drop-run --lake {l} --run g` finishes it")),
        "{}",
        c.stdout
    );
    let g = ["gen", "--lake", l, "--run", "g", "--collector", "magma-gen", "--tasks", "7", "--seed", "2"];
    assert_one_line_error(&run(BIN, &g), "was being dropped");
    let r = run(BIN, &["lake", "drop-run", "--lake", l, "--run", "g"]);
    ok(&r);
    assert!(r.stdout.contains("finished an interrupted drop"), "{}", r.stdout);
    assert!(digests(&lake).keys().all(|k| k == "lake.json" || k.ends_with("writer.lock")), "{:?}", digests(&lake));
    // The name is free again: the same run comes back byte for byte.
    ok(&run(BIN, &g));
    assert_eq!(digests(&lake), digests(&only_g));
    std::fs::remove_dir_all(&lake).unwrap();
    std::fs::remove_dir_all(&only_g).unwrap();
}

#[test]
fn a_lake_of_an_older_format_is_one_line_error_everywhere() {
    let lake = copy_of_base("old-format");
    let l = lake.to_str().unwrap();
    let manifest = lake.join("lake.json");
    let text = std::fs::read_to_string(&manifest)
        .unwrap()
        .replace(&format!("\"format\": {}", magma_schemas::FORMAT_VERSION), "\"format\": 3");
    std::fs::write(&manifest, text).unwrap();
    let before = digests(&lake);
    for args in [
        vec!["query", "--lake", l, "SELECT 1"],
        vec!["metrics", "--lake", l],
        vec!["lake", "check", "--lake", l],
        vec!["lake", "check", "--lake", l, "--repair"],
        vec!["lake", "drop-run", "--lake", l, "--run", "r"],
        vec!["replay", "verify", "--lake", l, "--run", "r"],
    ] {
        assert_one_line_error(&run(BIN, &args), "unknown format version 3/");
    }
    assert_one_line_error(&run_s(&gen_args(&lake, "r", 12, 5, 1, true)), "unknown format version 3/");
    assert_eq!(digests(&lake), before);
    std::fs::remove_dir_all(&lake).unwrap();
}
