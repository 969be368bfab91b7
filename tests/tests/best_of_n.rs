//! `magma gen --collector best-of-n` through the CLI: failed subgoals are
//! retried from their stage-start node (first action `Retry`), every stage
//! reached either has a successful attempt (the last one) or exactly
//! `BEST_OF_N_ATTEMPTS` (the first and `BEST_OF_N` retries) failed ones (and then is the task's last), the next stage
//! starts at the successful leaf; `lake check` and `replay verify` pass; the
//! lake is byte-identical for `--jobs 1` and `--jobs 2`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magma_collect::baselines::{BEST_OF_N, BEST_OF_N_ATTEMPTS};
use magma_schemas::events::{Event, Origin};
use magma_tests::{assert_one_line_error, digests, run};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("bon", name)
}

fn gen_bon(lake: &Path, jobs: &str) {
    let l = lake.to_str().unwrap();
    let args =
        ["gen", "--lake", l, "--run", "t", "--collector", "best-of-n", "--tasks", "42", "--seed", "5", "--jobs", jobs];
    let r = run(BIN, &args);
    assert_eq!(r.code, 0, "{r:?}");
}

fn events(lake: &Path) -> Vec<Event> {
    magma_tests::run_events(lake, "t")
}

#[test]
fn best_of_n_retries_failed_subgoals_from_their_start_and_does_not_depend_on_jobs() {
    let a = scratch("jobs1");
    let b = scratch("jobs2");
    std::thread::scope(|s| {
        s.spawn(|| gen_bon(&a, "1"));
        s.spawn(|| gen_bon(&b, "2"));
    });
    assert_eq!(digests(&a), digests(&b), "the lake depends on --jobs");
    let l = a.to_str().unwrap();
    let r = run(BIN, &["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = run(BIN, &["replay", "verify", "--lake", l, "--run", "t"]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("every state hash matches"), "{}", r.stdout);

    let evs = events(&a);
    let mut origin: BTreeMap<u64, Origin> = BTreeMap::new();
    let mut parent: BTreeMap<u64, u64> = BTreeMap::new();
    for e in &evs {
        if let Event::Node(n) = e {
            origin.insert(n.node, n.origin);
            if let Some(p) = n.parent {
                parent.insert(n.node, p);
            }
        }
    }
    assert!(origin.values().any(|&o| o == Origin::Retry), "no retry in the run");
    // Stage starts per task, in order, and the rollouts (root, stage, leaf,
    // success, first child) per stage-start node, in emission order.
    let mut starts: BTreeMap<u32, Vec<(u32, u64)>> = BTreeMap::new();
    let mut attempts: BTreeMap<u64, Vec<(u32, u64, bool, u64)>> = BTreeMap::new();
    let mut first_child: BTreeMap<u64, u64> = BTreeMap::new();
    for e in &evs {
        match e {
            Event::StageStarted(s) => starts.entry(s.task).or_default().push((s.stage, s.node)),
            Event::RolloutEdge(x) => {
                first_child.entry(x.rollout).or_insert(x.child);
            }
            _ => {}
        }
    }
    for e in &evs {
        if let Event::Rollout(r) = e {
            attempts.entry(r.root).or_default().push((r.stage, r.leaf, r.success, first_child[&r.rollout]));
        }
    }
    let (mut exhausted, mut retried_then_ok) = (0, 0);
    for (task, stages) in &starts {
        for (i, &(stage, node)) in stages.iter().enumerate() {
            let tries = attempts.get(&node).unwrap_or_else(|| panic!("task {task} stage {stage}: no attempt"));
            assert!(
                !tries.is_empty() && tries.len() <= BEST_OF_N_ATTEMPTS as usize,
                "task {task} stage {stage}: {tries:?}"
            );
            for (k, &(s, _, _, child)) in tries.iter().enumerate() {
                assert_eq!(s, stage);
                assert_eq!(parent[&child], node, "every attempt starts at the stage-start node");
                let want = if k == 0 { Origin::PolicySample } else { Origin::Retry };
                assert_eq!(origin[&child], want, "task {task} stage {stage} attempt {k}");
            }
            let ok: Vec<usize> = (0..tries.len()).filter(|&k| tries[k].2).collect();
            if ok.is_empty() {
                assert_eq!(tries.len(), BEST_OF_N_ATTEMPTS as usize, "task {task} stage {stage}: gave up early");
                assert_eq!(i + 1, stages.len(), "task {task}: a stage after an exhausted one");
                exhausted += 1;
            } else {
                assert_eq!(ok, vec![tries.len() - 1], "task {task} stage {stage}: attempts after a success");
                if tries.len() > 1 {
                    retried_then_ok += 1;
                }
                if let Some(&(next, start)) = stages.get(i + 1) {
                    assert_eq!(next, stage + 1);
                    assert_eq!(start, tries.last().unwrap().1, "the next stage starts at the successful leaf");
                }
            }
        }
    }
    assert!(retried_then_ok > 0, "no stage succeeded after a retry");
    eprintln!("stages exhausted: {exhausted}, recovered by a retry: {retried_then_ok}");

    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("runs/t/run.json")).unwrap()).unwrap();
    let cfg = cfg.get("config").unwrap_or(&cfg);
    assert_eq!(cfg["collector"], "best-of-n", "{cfg}");
    assert_eq!(cfg["best_of_n"], BEST_OF_N);
    assert_eq!(cfg["coach"], "none");
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}

#[test]
fn best_of_n_takes_no_branching_and_no_coach() {
    let lake = scratch("bad");
    let l = lake.to_str().unwrap();
    let base = ["gen", "--lake", l, "--run", "x", "--tasks", "2", "--collector", "best-of-n"];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        run(BIN, &a)
    };
    assert_one_line_error(&with(&["--branching", "2"]), "best-of-n");
    assert_one_line_error(&with(&["--coach", "oracle"]), "best-of-n");
    assert!(!lake.exists(), "a refused gen created {}", lake.display());
}
