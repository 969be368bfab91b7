//! `magma eval` through the CLI: the held-out and recovery suites with the
//! two noisy-oracle profiles. Identical tasks and schedules for both (the
//! same task seeds, perturbations and recovery items), the larger profile
//! scoring higher on CSR, CGC and recovery, the scores written beside the
//! run, a rerun reusing the committed run, and bad suites as one-line errors.

use magma_schemas::events::Event;
use magma_tests::{assert_one_line_error, run, run_events, scratch};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn eval(lake: &str, suite: &str, policy: &str) -> Value {
    let r = run(BIN, &["eval", "--lake", lake, "--suite", suite, "--policy", policy, "--jobs", "2", "--json"]);
    assert_eq!(r.code, 0, "{r:?}");
    serde_json::from_str(&r.stdout).unwrap()
}

/// (task, seed, stage perturbations) of every stage start: what must be
/// identical for every policy.
fn schedule(lake: &std::path::Path, run: &str) -> Vec<(u32, u64, String)> {
    let mut out: Vec<(u32, u64, String)> = run_events(lake, run)
        .into_iter()
        .filter_map(|e| match e {
            Event::StageStarted(s) => Some((s.task, s.stage_seed, s.perturbations.to_string())),
            _ => None,
        })
        .collect();
    out.sort();
    out.dedup();
    out
}

#[test]
fn the_large_profile_scores_higher_on_identical_schedules() {
    let dir = scratch("eval", "profiles");
    let l = dir.to_str().unwrap();
    let small = eval(l, "held-out", "noisy-oracle:small");
    let large = eval(l, "held-out", "noisy-oracle:large");
    assert_eq!(small["overall"]["tasks"], 279);
    for m in ["csr", "cgc"] {
        let (s, g) = (small["overall"][m].as_f64().unwrap(), large["overall"][m].as_f64().unwrap());
        assert!(g > s, "{m}: large {g} <= small {s}");
    }
    let rs = eval(l, "recovery", "noisy-oracle:small");
    let rl = eval(l, "recovery", "noisy-oracle:large");
    assert_eq!(rs["overall"]["items"], rl["overall"]["items"], "the same perturbed subgoals for every policy");
    assert!(rs["overall"]["items"].as_u64().unwrap() >= 40);
    let (s, g) = (rs["overall"]["recovery"].as_f64().unwrap(), rl["overall"]["recovery"].as_f64().unwrap());
    assert!(g > s, "recovery: large {g} <= small {s}");
    // Every item starts from the same expert-prefix state under the same
    // perturbations: the stage starts before the policy's first move match.
    let items = |run: &str| -> Vec<(u32, String)> {
        let evs = run_events(&dir, run);
        let mut v: Vec<(u32, String)> = evs
            .iter()
            .filter_map(|e| match e {
                Event::Rollout(r) => Some(r.root),
                _ => None,
            })
            .filter_map(|root| {
                evs.iter().find_map(|e| match e {
                    // Node ids differ (policy branches differ in length); states do not.
                    Event::Node(n) if n.node == root => Some((n.task, n.state_hash.clone())),
                    _ => None,
                })
            })
            .collect();
        v.sort();
        v
    };
    assert_eq!(items("eval-recovery-noisy-oracle_small"), items("eval-recovery-noisy-oracle_large"));
    let a = schedule(&dir, "eval-held-out-noisy-oracle_small");
    let b = schedule(&dir, "eval-held-out-noisy-oracle_large");
    // The larger profile reaches more stages; where both reach one, it is the same.
    let common: Vec<_> = a.iter().filter(|x| b.contains(x)).collect();
    assert!(common.len() >= 279, "every task's first stage at least");
    let tasks_a: std::collections::BTreeSet<(u32, u64)> = a.iter().map(|x| (x.0, x.1)).collect();
    for x in &b {
        if tasks_a.contains(&(x.0, x.1)) {
            assert!(a.contains(x), "stage {x:?} differs between policies");
        }
    }
    // Scores are beside the run, and a rerun reuses the committed run.
    let stored: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("runs/eval-recovery-noisy-oracle_large/eval.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(stored["overall"], rl["overall"]);
    let again = eval(l, "recovery", "noisy-oracle:large");
    assert_eq!(again["overall"], rl["overall"]);
    let r = run(BIN, &["replay", "verify", "--lake", l, "--run", "eval-recovery-noisy-oracle_small"]);
    assert_eq!(r.code, 0, "{r:?}");
}

#[test]
fn bad_suites_are_one_line_errors() {
    let dir = scratch("eval", "bad");
    let l = dir.to_str().unwrap();
    let r = run(BIN, &["eval", "--lake", l, "--suite", "nope", "--policy", "noisy-oracle:small"]);
    assert_one_line_error(&r, "unknown suite \"nope\"");
    let f = dir.with_extension("toml");
    std::fs::write(&f, "name = \"x\"\nkind = \"episodes\"\nseed = 1\n[[block]]\nname = \"b\"\nscenario = \"mars\"\ntasks = 1\nsteps_cap = 5\n").unwrap();
    let r = run(BIN, &["eval", "--lake", l, "--suite", f.to_str().unwrap(), "--policy", "noisy-oracle:small"]);
    assert_one_line_error(&r, "unknown scenario \"mars\"");
    let r = run(BIN, &["eval", "--lake", l, "--suite", "held-out", "--policy", "gpt"]);
    assert_one_line_error(&r, "unknown policy \"gpt\"");
}
