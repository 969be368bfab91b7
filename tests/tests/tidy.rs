//! Checks on the codebase itself: every source file says what it is for,
//! ARCHITECTURE.md names every crate, crate dependencies point one way, and
//! the world crate stays free of I/O, clocks and hash-order iteration.

use std::path::{Path, PathBuf};

use magma_tests::workspace_root;

const CRATES: &[&str] = &["schemas", "replay", "ingest", "query", "tests"];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn every_file_starts_with_a_doc_line() {
    let mut files = Vec::new();
    for c in CRATES.iter().chain(&["src"]) {
        rust_files(&workspace_root().join(c), &mut files);
    }
    assert!(files.len() > 10);
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(text.starts_with("//!"), "{} does not start with a //! line", f.display());
    }
}

#[test]
fn architecture_names_every_crate() {
    let arch = std::fs::read_to_string(workspace_root().join("ARCHITECTURE.md")).unwrap();
    for c in CRATES.iter().chain(&["data"]) {
        assert!(arch.contains(&format!("`{c}/`")), "ARCHITECTURE.md does not name `{c}/`");
    }
}

/// Which workspace crates each crate may depend on: schemas at the bottom,
/// the CLI at the top.
#[test]
fn dependencies_point_one_way() {
    let allowed: &[(&str, &[&str])] = &[
        ("schemas", &[]),
        ("replay", &["magma-schemas"]),
        ("ingest", &["magma-schemas", "magma-replay"]),
        ("query", &["magma-schemas", "magma-replay", "magma-ingest"]),
        // The test helpers sit at the top, beside the CLI.
        ("tests", &["magma-schemas", "magma-ingest"]),
    ];
    for (dir, ok) in allowed {
        let manifest = std::fs::read_to_string(workspace_root().join(dir).join("Cargo.toml")).unwrap();
        let deps = manifest.split("[dependencies]").nth(1).unwrap_or("");
        let deps = deps.split("\n[").next().unwrap_or("");
        for line in deps.lines() {
            let name = line.split(['=', '.', ' ']).next().unwrap_or("").trim();
            if name.starts_with("magma-") {
                assert!(ok.contains(&name), "{dir}/ depends on {name}, which points up or sideways");
            }
        }
    }
}

#[test]
fn the_world_has_no_io_no_clock_no_hash_order() {
    let mut files = Vec::new();
    rust_files(&workspace_root().join("replay/src"), &mut files);
    rust_files(&workspace_root().join("schemas/src"), &mut files);
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        // Comments may name what the code avoids.
        let code: String = text.lines().filter(|l| !l.trim_start().starts_with("//")).collect::<Vec<_>>().join("\n");
        let text = code;
        for banned in [
            "std::fs",
            "std::time",
            "SystemTime",
            "Instant::now",
            "std::env",
            "HashMap",
            "HashSet",
            "thread_rng",
            "getrandom",
            "DefaultHasher",
        ] {
            assert!(!text.contains(banned), "{} uses {banned}", f.display());
        }
    }
}

/// The versions `run.json` records are the ones Cargo.lock pins.
#[test]
fn recorded_stack_versions_match_the_lock_file() {
    let lock = std::fs::read_to_string(workspace_root().join("Cargo.lock")).unwrap();
    for (name, version) in magma_ingest::STACK {
        let entry = format!("name = \"{name}\"\nversion = \"{version}\"");
        assert!(lock.contains(&entry), "Cargo.lock does not pin {name} {version}; update magma_ingest::STACK");
    }
}

/// The binary prints through `outln!`/`out!` (a closed pipe ends the
/// command with 141) and `errln!`/`err!` (never fail), not `println!` and
/// friends, which panic when their stream is closed.
#[test]
fn the_binary_never_panics_on_a_closed_stream() {
    let text = std::fs::read_to_string(workspace_root().join("src/main.rs")).unwrap();
    for (i, line) in text.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        for banned in ["println!", "print!(", "eprintln!", "eprint!(", "dbg!("] {
            let hit = code.match_indices(banned).any(|(at, _)| {
                // `eprint!(` contains `print!(`: only whole names count.
                !code[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_')
            });
            assert!(!hit, "src/main.rs:{}: {banned} panics on a closed stream; use outln!/errln!", i + 1);
        }
    }
}
