//! Checks on the codebase itself: every source file says what it is for,
//! ARCHITECTURE.md names every crate, crate dependencies point one way and
//! modules import each other one way (no cycle inside a crate), every crate
//! takes the workspace's lints, the world crate stays free of I/O, clocks
//! and hash-order iteration, and the binary never prints with a macro that
//! panics on a closed stream.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use magma_tests::workspace_root;

const CRATES: &[&str] = &["schemas", "replay", "ingest/lake", "ingest/models", "ingest/collect", "query", "tests"];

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

fn manifest(dir: &str) -> toml::Table {
    let path = workspace_root().join(dir).join("Cargo.toml");
    toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A workspace package as `cargo metadata` sees it.
struct Package {
    name: String,
    /// Its folder relative to the workspace root (`.` for the CLI).
    dir: String,
    /// The workspace packages it depends on, each with the dependency's
    /// kind: "normal", "dev" or "build".
    deps: Vec<(String, String)>,
}

fn workspace_packages() -> Vec<Package> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(workspace_root())
        .output()
        .unwrap();
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let root = workspace_root().canonicalize().unwrap();
    let names: BTreeSet<String> =
        meta["packages"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap().to_string()).collect();
    let mut packages = Vec::new();
    for p in meta["packages"].as_array().unwrap() {
        let manifest = Path::new(p["manifest_path"].as_str().unwrap()).canonicalize().unwrap();
        let dir = manifest.parent().unwrap().strip_prefix(&root).unwrap().display().to_string();
        let deps = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| names.contains(d["name"].as_str().unwrap()))
            .map(|d| (d["name"].as_str().unwrap().to_string(), d["kind"].as_str().unwrap_or("normal").to_string()))
            .collect();
        let dir = if dir.is_empty() { ".".into() } else { dir };
        packages.push(Package { name: p["name"].as_str().unwrap().to_string(), dir, deps });
    }
    packages
}

/// Which workspace crates each crate may depend on (normal and dev
/// dependencies alike), read from `cargo metadata`: schemas at the bottom,
/// the lake and the models side by side and unaware of each other, the
/// collectors on both, the SQL on the lake alone, the CLI at the top.
#[test]
fn dependencies_point_one_way() {
    let allowed: &[(&str, &[&str])] = &[
        ("magma-schemas", &[]),
        ("magma-replay", &["magma-schemas"]),
        ("magma-lake", &["magma-schemas", "magma-replay"]),
        ("magma-models", &["magma-schemas", "magma-replay"]),
        ("magma-collect", &["magma-schemas", "magma-replay", "magma-lake", "magma-models"]),
        ("magma-query", &["magma-schemas", "magma-replay", "magma-lake"]),
        // The test helpers sit at the top, beside the CLI.
        ("magma-tests", &["magma-schemas", "magma-lake"]),
    ];
    let packages = workspace_packages();
    let dirs: BTreeSet<&str> = packages.iter().map(|p| p.dir.as_str()).collect();
    assert_eq!(dirs, CRATES.iter().copied().chain(["."]).collect(), "the workspace's crates are not CRATES");
    for Package { name, dir, deps } in &packages {
        if dir == "." {
            continue; // the CLI, on top of everything
        }
        let ok = allowed.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("{name}: not in the table")).1;
        for (dep, kind) in deps {
            assert!(ok.contains(&dep.as_str()), "{dir}/ depends on {dep} ({kind}), which points up or sideways");
        }
    }
    // Not vacuous: cargo metadata does list the edges checked.
    let query = packages.iter().find(|p| p.name == "magma-query").unwrap();
    assert!(query.deps.iter().any(|(d, _)| d == "magma-lake"), "no workspace dependency of magma-query listed");
}

/// Every crate takes the workspace's lints (`[workspace.lints]`), so a
/// `dbg!` or an unaudited `unsafe` fails the build everywhere.
#[test]
fn every_crate_takes_the_workspace_lints() {
    let root = manifest(".");
    let lints = root.get("workspace").and_then(|w| w.get("lints")).and_then(|l| l.get("rust"));
    assert!(lints.and_then(|r| r.get("unsafe_code")).is_some(), "Cargo.toml: [workspace.lints.rust] unsafe_code");
    for dir in CRATES.iter().chain(&["."]) {
        let m = manifest(dir);
        let takes = m.get("lints").and_then(|l| l.get("workspace")).and_then(|w| w.as_bool());
        assert_eq!(takes, Some(true), "{dir}/Cargo.toml: [lints] workspace = true");
    }
}

/// The `crate::MODULE` names a file's code (its tests left out) uses.
fn module_imports(text: &str) -> BTreeSet<String> {
    let code = text.split("#[cfg(test)]").next().unwrap_or(text);
    let code = strip_comments_and_strings(code);
    let mut out = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        if code[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let rest = &code[at + "crate::".len()..];
        let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if !name.is_empty() {
            out.insert(name);
        }
    }
    out
}

/// A cycle in `graph`, as the modules along it, if there is one.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        done: &mut BTreeSet<String>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut cycle = path[i..].to_vec();
            cycle.push(m.to_string());
            return Some(cycle);
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.to_string());
        for next in graph.get(m).into_iter().flatten() {
            if let Some(c) = visit(next, graph, done, path) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(m.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph.keys().find_map(|m| visit(m, graph, &mut done, &mut Vec::new()))
}

/// Inside each crate, modules import each other one way: the top-level
/// modules (a folder counts as one) form no cycle.
#[test]
fn modules_import_each_other_one_way() {
    let mut checked = 0;
    for dir in CRATES.iter().map(|c| format!("{c}/src")).chain(["src".to_string()]) {
        let src = workspace_root().join(&dir);
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        // A folder's `tests.rs` is its `#[cfg(test)] mod tests`, left out as
        // a file's inline tests are.
        for f in files.into_iter().filter(|f| !f.ends_with("tests.rs")) {
            let rel = f.strip_prefix(&src).unwrap();
            let top =
                rel.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
            if top == "lib" || top == "main" {
                continue;
            }
            let imports = module_imports(&std::fs::read_to_string(&f).unwrap());
            graph.entry(top.clone()).or_default().extend(imports.into_iter().filter(|m| *m != top));
        }
        checked += graph.len();
        if let Some(cycle) = find_cycle(&graph) {
            panic!("{dir}: modules import each other in a cycle: {}", cycle.join(" -> "));
        }
    }
    assert!(checked > 40, "only {checked} modules found");
    // The check finds a cycle when there is one.
    let g = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
        }
        g
    };
    assert_eq!(
        find_cycle(&g(&[("a", "b"), ("b", "c"), ("c", "a")])),
        Some(["a", "b", "c", "a"].iter().map(|s| s.to_string()).collect())
    );
    assert_eq!(find_cycle(&g(&[("a", "b"), ("b", "c"), ("a", "c")])), None);
    assert_eq!(
        module_imports("use crate::x::Y; // crate::z\nfn f() { crate::w::g(\"crate::v\") }"),
        ["w", "x"].iter().map(|s| s.to_string()).collect()
    );
}

/// `text` with its comments and string literals blanked, so that a check for
/// a name sees only code (a comment may name what the code avoids).
fn strip_comments_and_strings(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            let end = text[i + 2..].find("*/").map_or(b.len(), |j| i + 2 + j + 2);
            i = end;
            out.push(' ');
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("\"\"");
        } else {
            let ch = text[i..].chars().next().unwrap();
            out.push(ch);
            i += ch.len_utf8();
        }
    }
    out
}

/// Whether `code` names `path` as a whole token (not as the tail of a
/// longer name: `MyHashMap` is not `HashMap`).
fn names(code: &str, path: &str) -> bool {
    code.match_indices(path).any(|(at, _)| {
        let before = code[..at].chars().next_back();
        let after = code[at + path.len()..].chars().next();
        !before.is_some_and(|c| c.is_alphanumeric() || c == '_')
            && !after.is_some_and(|c| c.is_alphanumeric() || c == '_')
    })
}

#[test]
fn the_world_has_no_io_no_clock_no_hash_order() {
    let mut files = Vec::new();
    rust_files(&workspace_root().join("replay/src"), &mut files);
    rust_files(&workspace_root().join("schemas/src"), &mut files);
    for f in files {
        let text = strip_comments_and_strings(&std::fs::read_to_string(&f).unwrap());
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
            assert!(!names(&text, banned), "{} uses {banned}", f.display());
        }
    }
}

/// The versions `run.json` records are the ones Cargo.lock pins.
#[test]
fn recorded_stack_versions_match_the_lock_file() {
    let lock = std::fs::read_to_string(workspace_root().join("Cargo.lock")).unwrap();
    for (name, version) in magma_lake::STACK {
        let entry = format!("name = \"{name}\"\nversion = \"{version}\"");
        assert!(lock.contains(&entry), "Cargo.lock does not pin {name} {version}; update magma_lake::STACK");
    }
}

/// The binary prints through `outln!`/`out!` (a closed pipe ends the
/// command with 141) and `errln!` (never fails), not `println!` and
/// friends, which panic when their stream is closed.
#[test]
fn the_binary_never_panics_on_a_closed_stream() {
    let mut files = Vec::new();
    rust_files(&workspace_root().join("src"), &mut files);
    assert!(files.len() > 3);
    for f in files {
        let code = strip_comments_and_strings(&std::fs::read_to_string(&f).unwrap());
        for banned in ["println!", "print!", "eprintln!", "eprint!", "dbg!"] {
            // `eprint!` holds `print!`: only whole names count.
            assert!(
                !names_macro(&code, banned),
                "{}: {banned} panics on a closed stream; use outln!/errln!",
                f.display()
            );
        }
    }
}

/// Whether `code` calls the macro `name!` (a whole name followed by `!`).
fn names_macro(code: &str, name: &str) -> bool {
    code.match_indices(name).any(|(at, _)| !code[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_'))
}
