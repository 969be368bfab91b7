//! Helpers for the end-to-end tests: run the `magma` binary and capture its
//! exit code, stdout and stderr.

use std::path::Path;
use std::process::Command;

/// What one invocation of the binary produced.
#[derive(Debug)]
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

/// Runs `bin` with `args` and no stdin.
pub fn run(bin: &str, args: &[&str]) -> Run {
    run_env(bin, args, &[])
}

/// Runs `bin` with `args`, no stdin, and `env` added to the environment.
pub fn run_env(bin: &str, args: &[&str], env: &[(&str, &str)]) -> Run {
    let out = Command::new(bin)
        .args(args)
        .envs(env.iter().copied())
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {bin}: {e}"));
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Asserts a failed run printed exactly one line of error naming `needle`.
pub fn assert_one_line_error(r: &Run, needle: &str) {
    assert_ne!(r.code, 0, "expected failure: {r:?}");
    let lines: Vec<&str> = r.stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one line of error, got {:?}", r.stderr);
    assert!(lines[0].contains(needle), "error {:?} does not mention {needle:?}", lines[0]);
}

/// blake3 of every file under `root`, by relative path: what "byte-identical
/// lakes" means in the tests.
pub fn digests(root: &Path) -> std::collections::BTreeMap<String, String> {
    fn walk(root: &Path, dir: &Path, out: &mut std::collections::BTreeMap<String, String>) {
        let mut entries: Vec<_> =
            std::fs::read_dir(dir).expect("readable dir").map(|e| e.expect("entry").path()).collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).expect("under root").to_string_lossy().into_owned();
                out.insert(rel, blake3::hash(&std::fs::read(&p).expect("readable file")).to_hex().to_string());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(root, root, &mut out);
    out
}

/// A fresh, empty scratch directory for test `suite`'s `name`, unique to
/// this process.
pub fn scratch(suite: &str, name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("magma-{suite}-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Every event of run `run`, read back from its MCAP files in batch order.
pub fn run_events(lake: &Path, run: &str) -> Vec<magma_schemas::events::Event> {
    let mut files: Vec<std::path::PathBuf> = std::fs::read_dir(lake.join("runs").join(run).join("log"))
        .expect("a run's log directory")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    files.iter().flat_map(|f| magma_lake::mcap_log::read_all(f).expect("readable MCAP")).map(|(_, e)| e).collect()
}

/// The workspace root (for reading ARCHITECTURE.md, sources, data).
pub fn workspace_root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// The interpreter of the virtual environment that `scripts/setup.sh`
/// installed for `tests/python/REQUIREMENTS` (the pinned packages, under
/// the cache outside the clone), or why there is none. Tests never install
/// anything themselves.
pub fn python_env_for(requirements: &str) -> Result<std::path::PathBuf, String> {
    let reqs_path = workspace_root().join("tests/python").join(requirements);
    let reqs = std::fs::read(&reqs_path).map_err(|e| format!("{}: {e}", reqs_path.display()))?;
    let name = requirements.trim_end_matches(".txt");
    let dir = cache_dir().join("pyenv").join(name);
    match std::fs::read(dir.join(".installed")) {
        Ok(marker) if marker == reqs => Ok(dir.join("bin/python")),
        Ok(_) => Err(format!("{} holds other versions than {requirements}; run scripts/setup.sh", dir.display())),
        Err(_) => Err(format!("no Python environment for {requirements} at {}; run scripts/setup.sh", dir.display())),
    }
}

/// The cache outside the clone that `scripts/setup.sh` installs into.
pub fn cache_dir() -> std::path::PathBuf {
    match std::env::var_os("MAGMA_CACHE_DIR") {
        Some(d) => d.into(),
        None => Path::new(&std::env::var("HOME").unwrap_or_else(|_| "/root".into())).join(".cache/magma-lake"),
    }
}

/// `python_env_for`, or `None` after printing that `test` is skipped and why.
pub fn python_or_skip(requirements: &str, test: &str) -> Option<std::path::PathBuf> {
    match python_env_for(requirements) {
        Ok(p) => Some(p),
        Err(why) => {
            eprintln!("skipped: {test}: {why}");
            None
        }
    }
}

/// Runs `magma query --format json` and returns its rows; panics on failure.
pub fn query_json(bin: &str, lake: &str, sql: &str) -> Vec<serde_json::Value> {
    let r = run(bin, &["query", "--lake", lake, "--format", "json", sql]);
    assert_eq!(r.code, 0, "{r:?}");
    serde_json::from_str(&r.stdout).expect("JSON rows")
}

/// Runs `magma gen` with `args` into run `run` of `lake`, then `lake check`
/// and `replay verify` on it, asserting each succeeds; returns the run's
/// events.
pub fn gen_checked(bin: &str, lake: &Path, run_name: &str, args: &[&str]) -> Vec<magma_schemas::events::Event> {
    let l = lake.to_str().expect("UTF-8 path");
    let mut all = vec!["gen", "--lake", l, "--run", run_name];
    all.extend_from_slice(args);
    let r = run(bin, &all);
    assert_eq!(r.code, 0, "{r:?}");
    let r = run(bin, &["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = run(bin, &["replay", "verify", "--lake", l, "--run", run_name]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("every state hash matches"), "{}", r.stdout);
    run_events(lake, run_name)
}

/// Debian's Chromium and its chromedriver, which `scripts/setup.sh`
/// installs, or why they are missing.
pub fn browser() -> Result<(std::path::PathBuf, std::path::PathBuf), String> {
    let chromium = Path::new("/usr/bin/chromium");
    let driver = Path::new("/usr/bin/chromedriver");
    for p in [chromium, driver] {
        if !p.exists() {
            return Err(format!("no {}; run scripts/setup.sh (apt-get install chromium chromium-driver)", p.display()));
        }
    }
    Ok((chromium.to_path_buf(), driver.to_path_buf()))
}

/// `browser`, or `None` after printing that `test` is skipped and why.
pub fn browser_or_skip(test: &str) -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    match browser() {
        Ok(b) => Some(b),
        Err(why) => {
            eprintln!("skipped: {test}: {why}");
            None
        }
    }
}
