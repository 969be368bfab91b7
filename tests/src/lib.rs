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
    let out = Command::new(bin)
        .args(args)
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

/// The workspace root (for reading ARCHITECTURE.md, sources, data).
pub fn workspace_root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}
