//! `magma calibrate`: the paper's targets are baseline statistics only and
//! parse; a fit is deterministic and lowers its loss; and the estimator
//! recovers, within stated tolerances, the parameters of a profile from a
//! lake collected with it.

use magma_collect::calibrate::{LABEL_FREE, Targets, achieved, estimate, fit, loss};
use magma_collect::generate::{GenConfig, run_collection};
use magma_collect::plan::Plan;
use magma_lake::Lake;
use magma_models::policy::Profile;

fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("magma-calibrate-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn the_paper_targets_are_baseline_rows_with_their_lines() {
    let t = Targets::paper();
    assert_eq!(t.seeds, [1, 2, 3, 4]);
    let mut collectors = std::collections::BTreeSet::new();
    for p in t.profiles.values() {
        assert!(!p.fit.is_empty());
        // Every fitted parameter has its start written down, so a rerun
        // starts where the first fit did (not from the fitted file).
        let keys: Vec<&String> = p.start.keys().collect();
        let mut fit: Vec<&String> = p.fit.iter().collect();
        fit.sort();
        assert_eq!(keys, fit, "{}", p.profile);
        let start = Targets::start_profile(p, &Profile::large());
        for (k, v) in &p.start {
            assert_eq!(start.get(k), *v);
        }
        for target in &p.targets {
            assert!(target.line > 200, "{target:?}");
            if let Some(c) = &target.collector {
                collectors.insert(c.name());
            }
        }
    }
    // Only the baselines: nothing of MAGMA-GEN, CLEANER, AutoTraj's repairs
    // or the ablations is fitted.
    assert_eq!(collectors.into_iter().collect::<Vec<_>>(), ["best-of-n", "expert"]);
    assert!(LABEL_FREE.contains(&magma_collect::collector::Collector::BestOfN));
    let e = Targets::parse("t.toml", "plan = \"p\"\nseeds = [1]\n[x]\nprofile = \"x\"\nfit = [\"p_nope\"]\n[[x.target]]\ncollector = \"best-of-n\"\nstat = \"coverage\"\nvalue = 0.5\nscale = 0.1\nline = 1\n")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("t.toml: [x] fit names \"p_nope\""), "{e}");
    let e = Targets::parse("t.toml", "plan = \"p\"\nseeds = [1]\n[x]\nprofile = \"x\"\nfit = [\"p_error\"]\nstart = { p_blind = 0.5 }\n[[x.target]]\ncollector = \"best-of-n\"\nstat = \"coverage\"\nvalue = 0.5\nscale = 0.1\nline = 1\n")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("t.toml: [x] start \"p_blind\""), "{e}");
}

/// A targets file over a small plan, one seed: Best-of-N coverage only.
fn tiny_targets(dir: &std::path::Path, coverage: f64) -> Targets {
    let plan = dir.join("plan.toml");
    std::fs::write(
        &plan,
        "name = \"tiny\"\n[[block]]\nname = \"press\"\nscenario = \"press_button\"\ntasks = 12\nsteps_cap = 20\n\
         [[block]]\nname = \"coffee\"\nscenario = \"make_coffee\"\ntasks = 12\nsteps_cap = 20\n",
    )
    .unwrap();
    let text = format!(
        "plan = {:?}\nseeds = [3]\n[large]\nprofile = \"large\"\nfit = [\"p_persist\"]\n\
         [[large.target]]\ncollector = \"best-of-n\"\nstat = \"coverage\"\nvalue = {coverage}\nscale = 0.01\nline = 292\n",
        plan.display().to_string()
    );
    Targets::parse("tiny.toml", &text).unwrap()
}

#[test]
fn a_fit_is_deterministic_and_lowers_its_loss() {
    let dir = scratch("fit");
    let t = tiny_targets(&dir, 0.5);
    let p = &t.profiles["large"];
    let mut start = Profile::large();
    start.p_persist = 0.0;
    let a = fit(&t, p, &start, &|_, _| {}).unwrap();
    let b = fit(&t, p, &start, &|_, _| {}).unwrap();
    assert_eq!(a, b, "the same targets and start give the same profile");
    assert!(a.loss < a.start_loss, "{} !< {}", a.loss, a.start_loss);
    // Only the fitted parameter moved, and it moved the right way: more
    // persistent errors, less coverage.
    assert!(a.profile.p_persist > 0.0);
    let mut moved = a.profile.clone();
    moved.p_persist = start.p_persist;
    assert_eq!(moved, start);
    let got = achieved(&t, p, &a.profile).unwrap();
    assert_eq!(loss(p, &got), a.loss);
    assert!((got[0] - 0.5).abs() < 0.08, "coverage {}", got[0]);
}

/// A profile with every mechanism on, at rates the estimator should find.
fn known() -> Profile {
    let mut p = Profile::large();
    p.name = "known".into();
    p.p_rule_slip = 0.2;
    p.p_blind = 0.3;
    p.p_persist = 0.08;
    p.p_persist_per_stage = 0.0;
    p.p_ignore_failure = 0.3;
    p.p_error = 0.06;
    p.p_error_derailed = 0.3;
    p
}

#[test]
fn the_estimator_recovers_a_known_profile_from_a_best_of_n_lake() {
    let dir = scratch("estimate");
    let truth = known();
    let file = dir.join("known.toml");
    std::fs::write(&file, truth.to_toml("a profile the test knows")).unwrap();
    let lake = Lake::create_or_open(&dir.join("lake")).unwrap();
    let cfg = GenConfig {
        run: "k".into(),
        collector: magma_collect::collector::Collector::BestOfN,
        plan: Plan::round_robin(560),
        seed: 11,
        policy: format!("noisy-oracle:{}", file.display()),
        injection: true,
        branching: 1,
        coach: "none".into(),
        simuser: "template".into(),
        concurrency: 1,
        batch_tasks: 140,
    };
    run_collection(&lake, &cfg, 2, false, &|_, _| {}).unwrap();
    let est = estimate(&lake, "k", "fitted").unwrap();
    let got = &est.profile;
    eprintln!("{}", est.summary());
    // Tolerances: absolute, from the sampling error of 560 tasks: some
    // 30,000 decisions and 900 a slip bears on, but only about 160 stages
    // with a failed call, which blindness and one-off ignoring share (the
    // least identified pair: at 140 tasks p_blind came out 0 for 0.3).
    for (name, tol) in [
        ("p_persist", 0.04),
        ("p_error", 0.03),
        ("p_error_derailed", 0.12),
        ("p_blind", 0.12),
        ("p_ignore_failure", 0.12),
        ("p_rule_slip", 0.1),
    ] {
        let (want, have) = (truth.get(name), got.get(name));
        assert!((want - have).abs() <= tol, "{name}: {have} estimated, {want} true (±{tol})\n{}", est.summary());
    }
    assert!(est.decisions > 1000, "{}", est.decisions);
    // The estimate is itself a profile a run can use.
    let back = Profile::parse("fitted.toml", &got.to_toml(&est.header())).unwrap();
    assert_eq!(&back, got);
}
