//! Golden tests of the views: SQL in `golden/NAME.sql`, the table it must
//! return in `golden/NAME.csv`, over the hand-built lake below. Every
//! expected row is worked out by hand here, from the tree, not from a run.
//!
//! Run `mg` (magma-gen), task 0, three stages (ids are node numbers):
//!
//! ```text
//! stage 0, root 0                              rollouts (stage 0)
//!   0 -pick A-> 1 -place X-> 2   fail           r0 = 0,1,2   fail
//!   0 -pick A-> 3 -place Y-> 4   ok             r1 = 0,3,4   ok
//!   1 -place Y (coach correction)-> 5  ok       r2 = 0,1,5   ok
//!   0 -pick B-> 6 -place Y-> 7   ok             r3 = 0,6,7   ok
//!   0 -malformed-> 8 -"done"-> 9  fail          r4 = 0,8,9   fail
//! stage 1, root 7                              rollouts (stage 1)
//!   7 -pick C-> 10  ok                          r5 = 7,10    ok
//!   7 -pick D-> 11 -place Z-> 12  ok            r6 = 7,11,12 ok
//!   11 -place W (coach recovery)-> 13  ok       r7 = 7,11,13 ok
//! ```
//!
//! subtree_success (golden/subtree_success.csv):
//! - 0 / pick A: children 1 and 3 are one action. Rollouts through (0,1) are
//!   r0, r2 (1 success), through (0,3) r1 (1 success): 2/3, child 1.
//! - 0 / pick B: r3, 1/1. 0 / malformed: r4, 0/1.
//! - 1 / place X: r0, 0/1. 1 / place Y (correction): r2, 1/1.
//! - 3, 6: 1/1 each. 8 / done: 0/1.
//! - 7 / pick C: r5, 1/1. 7 / pick D: r6, r7, 2/2.
//! - 11 / place Z: r6, 1/1. 11 / place W (recovery): r7, 1/1.
//!
//! selected (golden/selected.csv): 0 -> 6 (1 beats 2/3), 1 -> 5 (the
//! correction), 3 -> 4, 6 -> 7, 7 -> 11 (both 1.0; two rollouts beat one),
//! 11 -> 12 (tie on succ and rollouts; the smaller child, a policy sample,
//! wins over the coach's recovery 13). 8 has only 0/1: dropped. Six rows.
//!
//! stage_progress: one row per planned stage, mg's stages 0 and 1 reached
//! and completed, stage 2 neither. stage_coverage: 3 stages planned, stages
//! 0 and 1 started and completed: 2/3. proposals: intervention i0 (leaf 2) proposed a correction at 1
//! (executed as 5, validated) and a recovery at 2 (not executed); i1 (leaf
//! 12) a recovery at 11 (executed as 13, validated): corrections 1/1/1,
//! recoveries 2 proposed, 1 executed, 1 validated (share 0.5). budget: 11
//! policy calls, 2 + 2 coach calls (10 prompt and 2 completion tokens each),
//! 13 transitions, 6 positive examples.
//!
//! Runs `nr` (no-reexec) and `at` (autotraj) share one tree, one stage:
//!
//! ```text
//!   0 -pick A-> 1 -place X-> 2 -place X-> 3   fail   r0 = 0,1,2,3
//!   0 -pick B-> 4 -place Y-> 5                ok     r1 = 0,4,5
//!   i0: leaf 3, step l = 2: correction at 2 (place Y), recovery at 1 (look),
//!       neither executed
//!   i1: leaf 3, step l = 0: correction at 0 (pick C), not executed
//! ```
//!
//! Validated in both: 0 -> 4 and 4 -> 5. `nr` adds i0's labels at 2 (the
//! correction) and 1 (the recovery); i1's label at 0 loses to the
//! validated selection. `at` also takes the prefix of r0 before step 2:
//! (0,1), dropped because 0 is validated, and (1,2), which wins at 1 over
//! i0's recovery (prefix first); and the correction at 2.

mod tiny;

use magma_query::format::{Format, render};
use magma_query::{LakeSession, SessionOptions};
use magma_schemas::Action;
use magma_schemas::events::{CandidateKind, Origin, Role};
use serde_json::json;
use tiny::{TaskBuilder, pick, scratch, write_run};

fn place(o: &str) -> Action {
    Action::call("", "place", json!({ "target": o }))
}

fn magma_gen_tree() -> TaskBuilder {
    use Origin::{CoachCorrection, CoachRecovery, PolicySample as P};
    let mut t = TaskBuilder::new("mg", 0, 3);
    t.step(0, 1, 0, pick("A"), P, None);
    t.step(1, 2, 1, place("X"), P, Some(false));
    t.step(0, 3, 0, pick("A"), P, None);
    t.step(3, 4, 1, place("Y"), P, Some(true));
    t.step(1, 5, 1, place("Y"), CoachCorrection, Some(true));
    t.step(0, 6, 0, pick("B"), P, None);
    t.step(6, 7, 1, place("Y"), P, Some(true));
    t.stage_started(1, 7);
    t.step(0, 8, 0, Action::Malformed { raw: "???".into() }, P, None);
    t.step(8, 9, 1, Action::text("done"), P, Some(false));
    t.step(7, 10, 0, pick("C"), P, Some(true));
    t.step(7, 11, 0, pick("D"), P, None);
    t.step(11, 12, 1, place("Z"), P, Some(true));
    t.step(11, 13, 1, place("W"), CoachRecovery, Some(true));
    for (c, node) in [0, 1, 0, 3, 0, 6, 0, 8, 7, 7, 11].into_iter().enumerate() {
        t.call(c as u64, node, Role::Policy, "tiny-4b");
    }
    t.call(11, 2, Role::CoachDiagnosis, "tiny-coach");
    t.call(12, 2, Role::CoachCorrection, "tiny-coach");
    t.call(13, 12, Role::CoachDiagnosis, "tiny-coach");
    t.call(14, 12, Role::CoachCorrection, "tiny-coach");
    t.rollout(0, 0, &[0, 1, 2], false);
    t.rollout(1, 0, &[0, 3, 4], true);
    t.rollout(2, 0, &[0, 1, 5], true);
    t.rollout(3, 0, &[0, 6, 7], true);
    t.rollout(4, 0, &[0, 8, 9], false);
    t.rollout(5, 1, &[7, 10], true);
    t.rollout(6, 1, &[7, 11, 12], true);
    t.rollout(7, 1, &[7, 11, 13], true);
    t.intervention(
        0,
        2,
        0,
        1,
        &[(CandidateKind::Correction, 1, Some(5), place("Y")), (CandidateKind::Recovery, 2, None, place("Y"))],
    );
    t.intervention(1, 12, 1, 1, &[(CandidateKind::Recovery, 11, Some(13), place("W"))]);
    t
}

fn label_tree(run: &str) -> TaskBuilder {
    use Origin::PolicySample as P;
    let mut t = TaskBuilder::new(run, 0, 1);
    t.step(0, 1, 0, pick("A"), P, None);
    t.step(1, 2, 1, place("X"), P, None);
    t.step(2, 3, 2, place("X"), P, Some(false));
    t.step(0, 4, 0, pick("B"), P, None);
    t.step(4, 5, 1, place("Y"), P, Some(true));
    t.rollout(0, 0, &[0, 1, 2, 3], false);
    t.rollout(1, 0, &[0, 4, 5], true);
    t.intervention(
        0,
        3,
        0,
        2,
        &[
            (CandidateKind::Correction, 2, None, place("Y")),
            (CandidateKind::Recovery, 1, None, Action::call("", "look", json!({}))),
        ],
    );
    t.intervention(1, 3, 0, 0, &[(CandidateKind::Correction, 0, None, pick("C"))]);
    t
}

fn tiny_lake(name: &str) -> LakeSession {
    let dir = scratch(name);
    write_run(&dir, "mg", "magma-gen", vec![magma_gen_tree()]);
    write_run(&dir, "nr", "no-reexec", vec![label_tree("nr")]);
    write_run(&dir, "at", "autotraj", vec![label_tree("at")]);
    LakeSession::open(&dir, &SessionOptions::default()).unwrap()
}

#[test]
fn every_view_matches_its_golden_table() {
    let session = tiny_lake("golden");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.unwrap().file_name().to_str()?.strip_suffix(".sql").map(String::from))
        .collect();
    names.sort();
    for v in magma_query::views::view_names() {
        assert!(names.iter().any(|n| n == v), "view {v} has no golden test");
    }
    let mut failures = Vec::new();
    for name in &names {
        let sql = std::fs::read_to_string(dir.join(format!("{name}.sql"))).unwrap();
        let want = std::fs::read_to_string(dir.join(format!("{name}.csv"))).unwrap();
        let (schema, batches) = session.query(&sql, false).unwrap_or_else(|e| panic!("{name}: {e}"));
        let got = render(&schema, &batches, Format::Csv).unwrap();
        if got != want {
            failures.push(format!("--- {name}: want\n{want}--- got\n{got}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn the_tables_have_their_explicit_schemas_and_the_run_partition() {
    let session = tiny_lake("schemas");
    for kind in magma_schemas::events::EventKind::ALL {
        let (schema, _) = session.query(&format!("SELECT * FROM {} LIMIT 0", kind.table()), false).unwrap();
        let want = magma_query::session::table_schema(kind);
        let names = |s: &arrow::datatypes::Schema| -> Vec<(String, String)> {
            s.fields().iter().map(|f| (f.name().clone(), f.data_type().to_string())).collect()
        };
        assert_eq!(names(&schema), names(&want), "{}", kind.table());
    }
}
