//! `magma reproduce table2` through the CLI, on a small plan so the seven
//! collectors run in seconds: every method and ordering is reported, the
//! fitted cells are marked, the lake is byte-identical whatever `--jobs`,
//! a second call reuses the runs it finds, and bad flags are one-line
//! errors that write nothing. `magma calibrate --lake` writes a profile
//! that `gen` reads back, and its bad input is one line too.

use std::path::PathBuf;

use magma_tests::{assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("reproduce", name)
}

/// Two tasks of each of three scenarios, short caps.
fn small_plan(dir: &std::path::Path) -> PathBuf {
    let plan = dir.join("plan.toml");
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        &plan,
        "name = \"small\"\n\
         [[block]]\nname = \"press\"\nscenario = \"press_button\"\ntasks = 2\nsteps_cap = 20\n\
         [[block]]\nname = \"coffee\"\nscenario = \"make_coffee\"\ntasks = 2\nsteps_cap = 20\n\
         [[block]]\nname = \"sorting\"\nscenario = \"sorting\"\ntasks = 2\nsteps_cap = 20\n",
    )
    .unwrap();
    plan
}

#[test]
fn table2_reports_every_method_and_ordering_and_does_not_depend_on_jobs() {
    let dir = scratch("table2");
    let plan = small_plan(&dir);
    let p = plan.to_str().unwrap();
    let (a, b) = (dir.join("a"), dir.join("b"));
    let go = |lake: &PathBuf, jobs: &str, json: bool| {
        let mut args = vec!["reproduce", "table2", "--plan", p, "--seed", "9", "--lake", lake.to_str().unwrap()];
        args.extend(["--jobs", jobs]);
        if json {
            args.push("--json");
        }
        let r = run(BIN, &args);
        assert_eq!(r.code, 0, "{r:?}");
        r.stdout
    };
    let md = go(&a, "1", false);
    go(&b, "2", false);
    assert_eq!(digests(&a), digests(&b), "the lake depends on --jobs");
    // Every method has a paper row and an ours row; the fitted cells are
    // Best-of-N's and Expert's only.
    for label in ["MAGMA-GEN", "Best-of-N", "CLEANER", "AutoTraj", "Expert", "No-Re-Execution", "No-Coaching"] {
        assert!(md.contains(&format!("| {label} | paper |")), "{label}\n{md}");
    }
    for collector in ["magma-gen", "best-of-n", "cleaner", "autotraj", "expert", "no-reexec", "no-coach"] {
        let row = md.lines().find(|l| l.starts_with(&format!("| `{collector}`"))).unwrap_or_else(|| panic!("{md}"));
        let fitted = row.contains('*');
        assert_eq!(fitted, collector == "best-of-n" || collector == "expert", "{row}");
    }
    assert!(md.contains("not this one"), "a plan other than the paper's is said to be so\n{md}");
    // The JSON agrees and names the plan; a second call reuses the runs.
    let before = digests(&a);
    let json: serde_json::Value = serde_json::from_str(&go(&a, "2", true)).unwrap();
    assert_eq!(digests(&a), before, "a second reproduction rewrote its lake");
    assert_eq!(json["plan"], p);
    assert_eq!(json["seeds"], serde_json::json!([9]));
    let methods = json["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 7);
    let claims: Vec<&str> =
        json["orderings"].as_array().unwrap().iter().map(|o| o["claim"].as_str().unwrap()).collect();
    assert_eq!(claims.len(), 9, "{claims:?}");
    assert!(claims.contains(&"MAGMA-GEN's validated share > CLEANER's"), "{claims:?}");
    let mg = methods.iter().find(|m| m["collector"] == "magma-gen").unwrap();
    assert_eq!(mg["paper"]["positives"], 3769.0);
    assert!(mg["ours"]["positives"]["mean"].as_f64().unwrap() > 0.0, "{mg}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_reproduce_flags_are_one_line_errors_that_write_nothing() {
    let dir = scratch("bad");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["reproduce", "table2", "--plan", "/nonexistent/plan.toml", "--seed", "1", "--lake", l]);
    assert_one_line_error(&r, "/nonexistent/plan.toml");
    assert!(!lake.exists(), "a refused reproduction created {}", lake.display());
    let r = run(BIN, &["reproduce", "table2", "--seeds", "0", "--lake", l]);
    assert_one_line_error(&r, "at least one seed");
    assert!(!lake.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_from_a_lake_writes_a_profile_gen_can_use_and_bad_input_is_one_line() {
    let dir = scratch("calibrate");
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let r = run(BIN, &["gen", "--lake", l, "--run", "b", "--collector", "best-of-n", "--tasks", "21", "--seed", "4"]);
    assert_eq!(r.code, 0, "{r:?}");
    let out = dir.join("fitted.toml");
    let o = out.to_str().unwrap();
    let r = run(BIN, &["calibrate", "--lake", l, "--run", "b", "--name", "mine", "--out", o]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("p_persist") && r.stdout.contains(&format!("profile -> {o}")), "{}", r.stdout);
    // The estimate is a profile the stand-in reads.
    let policy = format!("noisy-oracle:{o}");
    let r =
        run(BIN, &["gen", "--lake", l, "--run", "m", "--collector", "best-of-n", "--tasks", "3", "--policy", &policy]);
    assert_eq!(r.code, 0, "{r:?}");
    // Bad input: each a one-line error.
    let r = run(BIN, &["calibrate", "--lake", l, "--run", "nope", "--out", o]);
    assert_one_line_error(&r, "nope");
    let r = run(BIN, &["calibrate", "--profile", "medium"]);
    assert_one_line_error(&r, "no profile \"medium\"");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "plan = \"p\"\nseeds = [1\n").unwrap();
    let r = run(BIN, &["calibrate", "--targets", bad.to_str().unwrap()]);
    assert_one_line_error(&r, &format!("{}:", bad.display()));
    let r = run(BIN, &["calibrate", "--lake", l]);
    assert_ne!(r.code, 0, "{r:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
