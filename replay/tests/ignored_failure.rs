//! `World::expert_ignoring_failure`: the paper's most frequent decision
//! error ("following a failed grasp with a placement command ignores the
//! execution outcome"), in every scenario whose tools fail at execution.
//! For each, a generated task where the expert's own call fails: the move
//! that ignores the failure is offered right after it (and never after a
//! successful call), it is invalid and tagged as a decision error. A
//! perturbed stage's budget absorbs one wasted step
//! (`RECOVERY_ALLOWANCE`), so ignoring once and letting the expert take
//! over still completes it; ignoring twice does not, nor does an ignoring
//! move that closes the stage.

use std::sync::Arc;

use magma_replay::World;
use magma_replay::testing::{EXPERT_STEPS_MAX, generated};
use magma_schemas::{Action, FailureClass, FeedbackStatus, ScenarioId};

/// Seeds searched for a failed expert call.
const SEEDS: std::ops::Range<u64> = 0..200;

/// The seed and the state right after the expert's call failed with `code`
/// (the stage still open), searched over generated tasks (identity
/// interface, so surface names are canonical). Along the way, checks that
/// no step without a `Failed` report (ok, silent, error) offers an ignoring
/// move.
fn failed_state(scenario: ScenarioId, variant: Option<&str>, steps_cap: u32, code: &str) -> (u64, World) {
    for seed in SEEDS {
        let spec = Arc::new(generated(scenario, seed, variant, steps_cap).with_identity_interface());
        let mut w = World::new(spec);
        assert!(w.expert_ignoring_failure().is_none(), "{scenario} seed {seed}: offered before any call");
        let mut n = 0;
        while !w.done() && n < EXPERT_STEPS_MAX {
            let a = w.expert_action();
            let out = w.step(&a);
            n += 1;
            let status = out.feedback.as_ref().filter(|_| out.closed.is_none()).map(|f| f.status);
            if status != Some(FeedbackStatus::Failed) {
                assert!(
                    w.expert_ignoring_failure().is_none(),
                    "{scenario} seed {seed}: ignoring move offered after {a:?} -> {:?}",
                    out.feedback
                );
            }
            if out.feedback.as_ref().is_some_and(|f| f.code == code) && out.closed.is_none() {
                return (seed, w);
            }
        }
    }
    panic!("{scenario}: no expert call failed with {code} over seeds {SEEDS:?}");
}

/// Steps the ignoring move `times` times (asserting it is the expected
/// tool, or a closing text when `tool` is `None`), then the expert to the
/// stage's close, whose first error must be the ignoring step; returns that
/// step's error and whether the stage still succeeded.
fn ignore_then_expert(
    scenario: ScenarioId,
    seed: u64,
    mut w: World,
    tool: Option<&str>,
    times: usize,
) -> (FailureClass, bool) {
    let ctx = format!("{scenario} seed {seed}");
    let a = w.expert_ignoring_failure().unwrap_or_else(|| panic!("{ctx}: no ignoring move after a failed call"));
    assert_eq!(a.tool_call().map(|c| c.name.as_str()), tool, "{ctx}: {a:?}");
    assert!(!w.valid(&a), "{ctx}: {a:?} is valid");
    let k = w.stage_steps();
    let stage = w.stage();
    let out = w.step(&a);
    assert!(!out.valid, "{ctx}");
    let error = out.error.unwrap_or_else(|| panic!("{ctx}: ignoring step {a:?} carries no error"));
    assert!(
        matches!(error, FailureClass::GoalFailure | FailureClass::MissingAction),
        "{ctx}: ignoring step tagged {error:?}"
    );
    // Right after the ignoring step itself, nothing more is offered unless it failed too.
    if out.closed.is_none() && out.feedback.as_ref().is_some_and(|f| f.status != FeedbackStatus::Failed) {
        assert!(w.expert_ignoring_failure().is_none(), "{ctx}");
    }
    let mut verdict = out.closed;
    for _ in 1..times {
        if verdict.is_some() {
            break;
        }
        let again = w.step(&a);
        assert!(!again.valid, "{ctx}: ignoring again is valid");
        verdict = again.closed;
    }
    let mut n = 0;
    while verdict.is_none() {
        assert!(n < EXPERT_STEPS_MAX, "{ctx}: stage did not close");
        let b = w.expert_action();
        verdict = w.step(&b).closed;
        n += 1;
    }
    let v = verdict.expect("closed");
    assert_eq!(v.stage, stage, "{ctx}");
    assert_eq!(v.first_error_step, Some(k), "{ctx}: {v:?}");
    if !v.success {
        assert_eq!(v.failure, Some(error), "{ctx}: {v:?}");
    }
    (error, v.success)
}

/// The ignoring step is a decision error. A call that ignores the failure
/// wastes one step, which the perturbed stage's recovery allowance absorbs
/// when the expert recovers right after it; a second wasted step fails the
/// stage. A text that ignores it closes the stage as a failure.
fn assert_fails(scenario: ScenarioId, seed: u64, w: World, tool: Option<&str>, class: FailureClass) {
    let (error, success) = ignore_then_expert(scenario, seed, w.clone(), tool, 1);
    assert_eq!(error, class, "{scenario} seed {seed}");
    if tool.is_none() {
        assert!(!success, "{scenario} seed {seed}: the stage succeeded after ignoring the failure");
        return;
    }
    assert!(success, "{scenario} seed {seed}: one wasted step exceeded the recovery allowance");
    let (error, success) = ignore_then_expert(scenario, seed, w, tool, 2);
    assert_eq!(error, class, "{scenario} seed {seed}");
    assert!(!success, "{scenario} seed {seed}: the stage succeeded after ignoring the failure twice");
}

#[test]
fn color_sorting_put_after_a_failed_grasp() {
    let sc = ScenarioId::ColorSorting;
    let (seed, w) = failed_state(sc, None, 20, "grasp_failed");
    assert_fails(sc, seed, w, Some("put_to_box"), FailureClass::GoalFailure);
}

/// An unreachable cube is left out of the stage, so the expert spends less
/// than the stage budget (its perturbation adds one step for the failed
/// take); the wasted put can fit in it and the stage can still succeed
/// (seed 10: 16 steps of 17). The put is still an invalid, tagged step.
#[test]
fn color_sorting_put_after_an_unreachable_take() {
    let sc = ScenarioId::ColorSorting;
    let (seed, w) = failed_state(sc, Some("clean_table"), 15, "unreachable");
    // The ignoring put names the box of the cube's color.
    let cube = match &w.trace().last().and_then(|r| r.call.clone()) {
        Some(c) => c.str_arg("name").expect("take names a cube").to_string(),
        None => panic!("the failed step is a call"),
    };
    let a = w.expert_ignoring_failure().expect("offered");
    let color = a.tool_call().and_then(|c| c.arguments.get("color")).and_then(|v| v.as_str()).expect("color");
    assert!(cube.starts_with(color), "{cube} vs {color}");
    let (error, _) = ignore_then_expert(sc, seed, w, Some("put_to_box"), 1);
    assert_eq!(error, FailureClass::GoalFailure);
}

/// As in Color Sorting, the unreachable cloth's stage may have room for the
/// wasted drop (seed 2: 10 steps of 11).
#[test]
fn laundry_drop_after_an_unreachable_take() {
    let sc = ScenarioId::Laundry;
    let (seed, w) = failed_state(sc, None, 20, "unreachable");
    let (error, _) = ignore_then_expert(sc, seed, w, Some("drop"), 1);
    assert_eq!(error, FailureClass::GoalFailure);
}

#[test]
fn sorting_put_after_a_failed_grasp() {
    let sc = ScenarioId::Sorting;
    let (seed, w) = failed_state(sc, None, 20, "grasp_failed");
    assert_fails(sc, seed, w, Some("put"), FailureClass::GoalFailure);
}

/// Starting the machine with no capsule is not only a wasted step: the
/// machine calls must be exactly the goal's, so the stage fails even within
/// the recovery allowance.
#[test]
fn make_coffee_start_after_a_failed_load() {
    let sc = ScenarioId::MakeCoffee;
    let (seed, w) = failed_state(sc, None, 20, "unreachable");
    let (error, success) = ignore_then_expert(sc, seed, w, Some("start_machine"), 1);
    assert_eq!(error, FailureClass::GoalFailure);
    assert!(!success, "{sc} seed {seed}: the stage succeeded after a start with no capsule");
}

#[test]
fn delivery_done_after_a_partial_delivery() {
    let sc = ScenarioId::Delivery;
    let (seed, w) = failed_state(sc, None, 12, "partial_delivery");
    assert_fails(sc, seed, w, None, FailureClass::MissingAction);
}

/// Scenarios without execution failures never offer an ignoring move (a
/// lost report, `Silent`, is covered by `failed_state`'s check after every
/// step that did not report `Failed`).
#[test]
fn nothing_offered_without_a_failed_report() {
    for sc in [ScenarioId::PressButton, ScenarioId::WarehouseSorting] {
        for seed in 0..20 {
            let mut w = World::new(generated(sc, seed, None, 20));
            let mut n = 0;
            while !w.done() && n < EXPERT_STEPS_MAX {
                let a: Action = w.expert_action();
                w.step(&a);
                assert!(w.expert_ignoring_failure().is_none(), "{sc} seed {seed}");
                n += 1;
            }
        }
    }
}
