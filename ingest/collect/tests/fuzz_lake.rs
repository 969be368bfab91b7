//! Property tests: random truncations and byte flips at every kind of file
//! the lake and its users keep (MCAP logs, Parquet tables, `lake.json`,
//! `run.json`, commit records, plan, suite and prompt TOML). Each damaged
//! file must end in a one-line error that names it, or read back exactly
//! as written; never a panic. Where a file's own format cannot see the
//! damage (a flipped byte inside a Parquet page has no checksum), the read
//! is "silent" and `lake check` must report the file: every committed file
//! is named in its commit record with its size and blake3 digest. The
//! counts of each outcome per kind are printed (`--nocapture`).
//!
//! `MAGMA_FUZZ_CASES` cases per kind (default `CASES_DEFAULT`); the long
//! run in the README sets more.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use magma_collect::eval::Suite;
use magma_collect::generate::{GenConfig, run_collection};
use magma_collect::plan::Plan;
use magma_lake::Lake;
use magma_lake::check::check;
use magma_lake::mcap_log::{message_counts, read_all, read_time_range, recover};
use magma_lake::parquet_out::read_table;
use magma_models::prompts::Template;
use magma_replay::Data;
use magma_schemas::events::task_time_range;
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence, TestCaseError, TestRunner};

const CASES_DEFAULT: u32 = 150;

fn config() -> Config {
    let cases = std::env::var("MAGMA_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(CASES_DEFAULT);
    Config { cases, failure_persistence: Some(Box::new(FileFailurePersistence::Off)), ..Config::default() }
}

/// A small lake: four rollout tasks in two batches, and its files' bytes.
fn fixture() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("magma-fuzz-lake-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let lake = Lake::create_or_open(&dir).unwrap();
        let cfg = GenConfig {
            run: "r".into(),
            collector: magma_collect::collector::Collector::Rollout,
            plan: Plan::round_robin(4),
            seed: 3,
            policy: "noisy-oracle:small".into(),
            injection: true,
            branching: 1,
            coach: "none".into(),
            simuser: "template".into(),
            concurrency: 1,
            batch_tasks: 2,
        };
        run_collection(&lake, &cfg, 1, false, &|_, _| {}).unwrap();
        dir
    })
}

/// A private copy of the fixture for one test.
fn working_copy(name: &str) -> Lake {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let p = e.unwrap().path();
            let q = to.join(p.file_name().unwrap());
            if p.is_dir() { copy(&p, &q) } else { std::fs::copy(&p, &q).map(|_| ()).unwrap() }
        }
    }
    let to = std::env::temp_dir().join(format!("magma-fuzz-lake-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&to);
    copy(fixture(), &to);
    Lake::open(&to).unwrap()
}

/// Lake files matching `pred`, relative, sorted.
fn files(lake: &Lake, pred: impl Fn(&str) -> bool) -> Vec<String> {
    let mut out: Vec<String> = all_files(lake.root()).into_iter().filter(|rel| pred(rel)).collect();
    out.sort();
    assert!(!out.is_empty());
    out
}

fn all_files(root: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_string_lossy().into_owned());
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out
}

/// A truncation, or one to four bytes flipped.
#[derive(Clone, Debug)]
enum Damage {
    Truncate(prop::sample::Index),
    Flip(Vec<(prop::sample::Index, u8)>),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        1 => any::<prop::sample::Index>().prop_map(Damage::Truncate),
        3 => proptest::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..=4).prop_map(Damage::Flip),
    ]
}

fn apply(d: &Damage, bytes: &[u8]) -> Vec<u8> {
    match d {
        Damage::Truncate(at) => bytes[..at.index(bytes.len())].to_vec(),
        Damage::Flip(flips) => {
            let mut b = bytes.to_vec();
            for (at, mask) in flips {
                let i = at.index(b.len());
                b[i] ^= mask;
            }
            b
        }
    }
}

/// How a damaged file read back.
#[derive(Debug, PartialEq)]
enum Read {
    /// A one-line error naming the file.
    Reported,
    /// Exactly what was written (the damage did not matter to the reader).
    Same,
    /// Something else, without an error: only `lake check` can tell.
    Silent,
}

/// `Reported` for an error naming `name` on one line; anything else is a
/// failure of the property.
fn reported<E: std::fmt::Display>(e: E, name: &str) -> Result<Read, TestCaseError> {
    let m = e.to_string();
    prop_assert!(m.contains(name), "error {m:?} does not name {name}");
    prop_assert!(!m.contains('\n'), "error {m:?} is more than one line");
    Ok(Read::Reported)
}

fn same_or_silent(same: bool) -> Read {
    if same { Read::Same } else { Read::Silent }
}

/// Outcomes per kind, printed at the end of each test.
fn tally() -> &'static Mutex<BTreeMap<(String, String), u64>> {
    static T: OnceLock<Mutex<BTreeMap<(String, String), u64>>> = OnceLock::new();
    T.get_or_init(Default::default)
}

fn count(kind: &str, what: &str) {
    *tally().lock().unwrap().entry((kind.to_string(), what.to_string())).or_default() += 1;
}

fn print_tally(kind: &str) {
    let t = tally().lock().unwrap();
    let row: Vec<String> = t.iter().filter(|((k, _), _)| k == kind).map(|((_, w), n)| format!("{w} {n}")).collect();
    eprintln!("fuzz_lake {kind}: {}", row.join(", "));
}

/// Runs `cases` damages on the files `pick` selects: writes the damaged
/// bytes, asks `read`, then `lake check`; restores the file.
fn run_damage(
    name: &str,
    pick: impl Fn(&str) -> bool,
    read: impl Fn(&Lake, &str, &[u8]) -> Result<Read, TestCaseError>,
    committed: bool,
) {
    let lake = working_copy(name);
    let targets = files(&lake, pick);
    let originals: Vec<Vec<u8>> = targets.iter().map(|r| std::fs::read(lake.abs(r)).unwrap()).collect();
    let mut runner = TestRunner::new(config());
    let result = runner.run(&(any::<prop::sample::Index>(), damage()), |(which, d)| {
        let i = which.index(targets.len());
        let (rel, original) = (&targets[i], &originals[i]);
        let damaged = apply(&d, original);
        if damaged == *original {
            return Ok(());
        }
        let path = lake.abs(rel);
        std::fs::write(&path, &damaged).unwrap();
        let outcome = read(&lake, rel, original);
        let checked = if committed { Some(check(&lake)) } else { None };
        std::fs::write(&path, original).unwrap();
        let outcome = outcome?;
        count(name, &format!("{outcome:?}").to_lowercase());
        if let Some(c) = checked {
            let c = c.map_err(|e| TestCaseError::fail(format!("lake check failed outright: {e}")))?;
            let file = Path::new(rel).file_name().unwrap().to_string_lossy().into_owned();
            let named = c.problems.iter().any(|p| p.contains(&file) && !p.contains('\n'));
            if outcome == Read::Silent {
                prop_assert!(named, "{rel} {d:?} read silently and lake check says {:?}", c.problems);
                count(name, "silent, caught by lake check");
            } else if named {
                count(name, "named by lake check");
            }
        }
        Ok(())
    });
    print_tally(name);
    if let Err(e) = result {
        panic!("{e}");
    }
    std::fs::remove_dir_all(lake.root()).unwrap();
}

#[test]
fn damaged_mcap_logs_are_reported_or_caught_by_lake_check() {
    run_damage(
        "mcap",
        |r| r.ends_with(".mcap"),
        |lake, rel, original| {
            let path = lake.abs(rel);
            let name = Path::new(rel).file_name().unwrap().to_str().unwrap();
            let tmp = std::env::temp_dir().join(format!("magma-fuzz-orig-{}-{name}", std::process::id()));
            std::fs::write(&tmp, original).unwrap();
            let want = read_all(&tmp).unwrap();
            let want_counts = message_counts(&tmp).unwrap();
            let mut outcomes = Vec::new();
            outcomes.push(match read_all(&path) {
                Err(e) => reported(e, name)?,
                Ok(got) => same_or_silent(got == want),
            });
            outcomes.push(match message_counts(&path) {
                Err(e) => reported(e, name)?,
                Ok(got) => same_or_silent(got == want_counts),
            });
            for task in 0..4 {
                let (a, b) = task_time_range(task);
                let want_t: Vec<_> = want.iter().filter(|(t, _)| *t >= a && *t < b).cloned().collect();
                outcomes.push(match read_time_range(&path, a, b) {
                    Err(e) => reported(e, name)?,
                    Ok(got) => same_or_silent(got == want_t),
                });
            }
            // The recovery scan of an unfinished file keeps a prefix.
            let r = recover(&path).map_err(|e| TestCaseError::fail(e.to_string()))?;
            if !want.starts_with(&r.events) {
                outcomes.push(Read::Silent);
            }
            let _ = std::fs::remove_file(&tmp);
            Ok(worst(outcomes))
        },
        true,
    );
}

/// The outcome of several reads of one file: silent if any was.
fn worst(outcomes: Vec<Read>) -> Read {
    if outcomes.contains(&Read::Silent) {
        Read::Silent
    } else if outcomes.contains(&Read::Reported) {
        Read::Reported
    } else {
        Read::Same
    }
}

#[test]
fn damaged_parquet_tables_are_reported_or_caught_by_lake_check() {
    run_damage(
        "parquet",
        |r| r.ends_with(".parquet"),
        |lake, rel, original| {
            let name = Path::new(rel).file_name().unwrap().to_str().unwrap();
            let tmp =
                std::env::temp_dir().join(format!("magma-fuzz-orig-{}-{}", std::process::id(), rel.replace('/', "_")));
            std::fs::write(&tmp, original).unwrap();
            let want = read_table(&tmp).unwrap();
            let _ = std::fs::remove_file(&tmp);
            Ok(match read_table(&lake.abs(rel)) {
                Err(e) => reported(e, name)?,
                Ok(got) => same_or_silent(got == want),
            })
        },
        true,
    );
}

#[test]
fn damaged_lake_json_is_reported_or_harmless() {
    run_damage(
        "lake.json",
        |r| r == "lake.json",
        |lake, _, _| {
            Ok(match Lake::open(lake.root()) {
                Err(e) => reported(e, "lake.json")?,
                // Open checks the versions, the only fields read.
                Ok(_) => Read::Same,
            })
        },
        false,
    );
}

#[test]
fn damaged_run_json_is_reported_or_caught_by_lake_check() {
    run_damage(
        "run.json",
        |r| r.ends_with("r/run.json") && r.starts_with("runs/"),
        |lake, _, original| {
            let want: serde_json::Value = serde_json::from_slice(original).unwrap();
            Ok(match lake.read_run_config("r") {
                Err(e) => reported(e, "run.json")?,
                Ok(got) => same_or_silent(got == want),
            })
        },
        true,
    );
}

#[test]
fn damaged_commit_records_are_reported_or_caught_by_lake_check() {
    let commits = working_copy("commits-truth").commits("r").unwrap();
    run_damage(
        "commit",
        |r| r.contains("/commits/"),
        move |lake, rel, _| {
            let name = Path::new(rel).file_name().unwrap().to_str().unwrap();
            Ok(match lake.commits("r") {
                Err(e) => reported(e, name)?,
                Ok(got) => same_or_silent(got == commits),
            })
        },
        true,
    );
}

/// User-edited TOML: a one-line error naming the file, or a file that runs.
fn run_toml(kind: &str, sources: &[&str], parse: impl Fn(&str, &str) -> Result<(), String>) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let texts: Vec<(String, Vec<u8>)> =
        sources.iter().map(|s| (s.to_string(), std::fs::read(root.join(s)).unwrap())).collect();
    let mut runner = TestRunner::new(config());
    let result = runner.run(&(any::<prop::sample::Index>(), damage()), |(which, d)| {
        let (file, original) = &texts[which.index(texts.len())];
        let damaged = apply(&d, original);
        let Ok(text) = String::from_utf8(damaged) else {
            // Not UTF-8: the CLI's read_to_string refuses it, naming the file.
            count(kind, "reported");
            return Ok(());
        };
        match parse(file, &text) {
            Ok(()) => count(kind, "parsed"),
            Err(m) => {
                reported(m, file)?;
                count(kind, "reported");
            }
        }
        Ok(())
    });
    print_tally(kind);
    if let Err(e) = result {
        panic!("{e}");
    }
}

#[test]
fn damaged_plans_suites_and_prompts_are_one_line_errors_or_run() {
    let data = Data::embedded();
    run_toml("plan", &["data/plans/paper-180.toml", "data/plans/demo.toml"], |file, text| {
        let plan = Plan::parse(file, text).map_err(|e| e.to_string())?;
        // Validation is complete: a plan that parses builds its tasks.
        let mut first = 0;
        for b in &plan.blocks {
            if b.tasks > 0 {
                plan.task(first)
                    .spec(1, true, data)
                    .unwrap_or_else(|e| panic!("{file}: a parsed plan cannot build: {e}"));
            }
            first += b.tasks;
        }
        Ok(())
    });
    run_toml("suite", &["data/suites/held-out.toml", "data/suites/recovery.toml"], |file, text| {
        Suite::parse(file, text).map(|_| ()).map_err(|e| e.to_string())
    });
    let prompts =
        ["coach_correction", "coach_diagnosis", "policy", "simuser"].map(|p| format!("data/prompts/{p}.toml"));
    let prompts: Vec<&str> = prompts.iter().map(String::as_str).collect();
    run_toml("prompt", &prompts, |file, text| Template::parse(file, text).map(|_| ()).map_err(|e| e.to_string()));
}

/// The first chunk record of an MCAP file: its offset.
fn first_chunk(bytes: &[u8]) -> usize {
    let mut off = 8;
    while bytes[off] != 0x06 {
        off += 9 + u64::from_le_bytes(bytes[off + 1..off + 9].try_into().unwrap()) as usize;
    }
    off
}

/// Damage the fuzzer found, kept as data: each a one-line error naming
/// the file (the first aborted the process on a huge allocation; the others
/// read back silently wrong).
#[test]
fn regressions() {
    let lake = working_copy("regressions");
    let log = lake.abs("runs/r/log/batch-000000.mcap");
    let original = std::fs::read(&log).unwrap();
    let chunk = first_chunk(&original);
    // `check(byte offset, xor mask, expected error)` on the MCAP log.
    let check_mcap = |at: usize, mask: u8, want: &str| {
        let mut b = original.clone();
        b[at] ^= mask;
        std::fs::write(&log, &b).unwrap();
        let (a, z) = task_time_range(0);
        for e in [read_all(&log).unwrap_err(), read_time_range(&log, a, z).unwrap_err()] {
            let m = e.to_string();
            assert!(m.contains("batch-000000.mcap") && m.contains(want) && !m.contains('\n'), "{m}");
        }
        std::fs::write(&log, &original).unwrap();
    };
    // The chunk's uncompressed size, its top byte flipped.
    check_mcap(chunk + 9 + 16 + 7, 0x40, "claims");
    // A byte of its compressed records.
    check_mcap(chunk + 200, 0x01, "chunk at offset");
    // run.json: a digit of the seed.
    let run_json = lake.abs("runs/r/run.json");
    let text = std::fs::read_to_string(&run_json).unwrap();
    std::fs::write(&run_json, text.replacen("\"seed\": 3", "\"seed\": 7", 1)).unwrap();
    let e = lake.read_run_config("r").unwrap_err().to_string();
    assert!(e.contains("run.json: differs from the settings logged in"), "{e}");
    std::fs::write(&run_json, text).unwrap();
    // A commit record: another task, another batch name.
    let record = lake.abs("runs/r/commits/batch-000000.json");
    let text = std::fs::read_to_string(&record).unwrap();
    let tasks = text.replacen("\"tasks\":[0,1]", "\"tasks\":[0,3]", 1);
    assert_ne!(tasks, text);
    std::fs::write(&record, tasks).unwrap();
    let c = check(&lake).unwrap();
    assert!(
        c.problems.iter().any(|p| p.contains("batch-000000.json: lists tasks {0, 3}, its log")),
        "{:?}",
        c.problems
    );
    std::fs::write(&record, text.replacen("\"batch\":\"batch-000000\"", "\"batch\":\"batch-000001\"", 1)).unwrap();
    let e = lake.commits("r").unwrap_err().to_string();
    assert!(e.contains("batch-000000.json: names batch \"batch-000001\""), "{e}");
    std::fs::write(&record, text).unwrap();
    assert!(check(&lake).unwrap().problems.is_empty());
    std::fs::remove_dir_all(lake.root()).unwrap();
}

/// The fixed-point pick of proptest's `Index(raw)` among `size` items.
fn pick(raw: u64, size: usize) -> usize {
    ((size as u128 * raw as u128) >> 64) as usize
}

/// More inputs the fuzzer found: the parquet crate panicked on a damaged
/// column chunk offset, and a prompt whose `{{` was damaged gave an error
/// of several lines.
#[test]
fn regressions_parquet_panic_and_prompt_lines() {
    let lake = working_copy("regressions-2");
    let tables = files(&lake, |r| r.ends_with(".parquet"));
    let rel = &tables[pick(11936128518282651046, tables.len())];
    let path = lake.abs(rel);
    let mut bytes = std::fs::read(&path).unwrap();
    let at = pick(9616692806017026376, bytes.len());
    bytes[at] ^= 7;
    std::fs::write(&path, &bytes).unwrap();
    let e = read_table(&path).unwrap_err().to_string();
    assert!(e.contains(rel.as_str()) && e.contains("unreadable Parquet") && !e.contains('\n'), "{e}");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/prompts/simuser.toml");
    let mut text = std::fs::read(root).unwrap();
    let at = pick(15933265912007420768, text.len());
    text[at] ^= 3;
    let e = Template::parse("simuser.toml", std::str::from_utf8(&text).unwrap()).unwrap_err().to_string();
    assert!(e.starts_with("simuser.toml:") && e.contains("bad placeholder") && !e.contains('\n'), "{e}");
    std::fs::remove_dir_all(lake.root()).unwrap();
}

/// A flipped byte that turns a Parquet field name's letter into a newline
/// gave an error of two lines.
#[test]
fn regressions_a_damaged_name_stays_on_one_line() {
    let lake = working_copy("regressions-3");
    let path = lake.abs("tables/nodes/run=r/batch-000000.parquet");
    let original = std::fs::read(&path).unwrap();
    let names: Vec<usize> = original.windows(4).enumerate().filter(|(_, w)| w == b"node").map(|(i, _)| i).collect();
    let mut errors = 0;
    for at in names {
        let mut bytes = original.clone();
        bytes[at + 2] ^= b'd' ^ b'\n';
        std::fs::write(&path, &bytes).unwrap();
        if let Err(e) = read_table(&path) {
            let e = e.to_string();
            assert!(e.contains("batch-000000.parquet") && !e.contains('\n'), "{e}");
            errors += 1;
        }
    }
    assert!(errors > 0);
    std::fs::remove_dir_all(lake.root()).unwrap();
}
