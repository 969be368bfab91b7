//! Sorting (OOD): the paper-like preset stepped action by action, each rule
//! family's violation rejected by the oracle, recovery cases under drawn
//! perturbations, and the expert over generated tasks.

use std::sync::Arc;

use magma_replay::scenarios::Sorting;
use magma_replay::testing::{assert_expert_succeeds, families_seen, generated, preset, run_actions, run_expert};
use magma_replay::{CanonCall, PerturbFamily, Scenario, TaskSpec, World};
use magma_schemas::{Action, FailureClass, FeedbackStatus, ScenarioId};
use serde_json::json;

const CAP: u32 = 20;

fn detect() -> Action {
    Action::call("", "detect", json!({}))
}

fn take(name: &str) -> Action {
    Action::call("", "take", json!({ "name": name }))
}

fn put(target: &str) -> Action {
    Action::call("", "put", json!({ "target": target }))
}

/// The expected actions of the preset, stage by stage.
fn paper_like_actions() -> Vec<Action> {
    vec![
        // 1. "From now on, fruit go into bin_a." -> store the assignment.
        Action::text("Understood: fruit go into bin_a from now on."),
        // 2. "The default recipe is: obj_banana into its assigned container and obj_can into tray."
        Action::text("Understood, I stored the default recipe."),
        // 3. "Run the default recipe." -> the banana follows the fruit assignment.
        detect(),
        take("obj_banana"),
        put("bin_a"),
        take("obj_can"),
        put("tray"),
        Action::text("Done: obj_banana is in bin_a and obj_can is in tray."),
    ]
}

fn paper_like() -> Arc<TaskSpec> {
    preset(ScenarioId::Sorting, "paper_like", 7, false)
}

#[test]
fn paper_like_golden_actions_succeed() {
    let spec = paper_like();
    assert_eq!(spec.stages_len(), 3);
    assert_eq!(spec.instruction(0), "From now on, fruit go into bin_a.");
    assert_eq!(
        spec.instruction(1),
        "The default recipe is: obj_banana into its assigned container and obj_can into tray."
    );
    assert_eq!(spec.instruction(2), "Run the default recipe.");
    assert_eq!((spec.steps_min(0), spec.steps_min(1), spec.steps_min(2)), (1, 1, 6));
    let (w, outs) = run_actions(spec, &paper_like_actions());
    assert!(w.done());
    for o in &outs {
        assert!(o.valid && o.error.is_none(), "{o:?}");
    }
    let v = w.verdicts();
    assert_eq!(v.len(), 3);
    assert!(v.iter().all(|v| v.success), "{v:?}");
}

#[test]
fn paper_like_expert_matches_golden() {
    let (_, actions, verdicts) = run_expert(paper_like());
    assert!(verdicts.iter().all(|v| v.success), "{verdicts:?}");
    let calls: Vec<_> = actions.iter().map(|a| a.tool_call().cloned()).collect();
    let golden: Vec<_> = paper_like_actions().iter().map(|a| a.tool_call().cloned()).collect();
    assert_eq!(calls, golden);
}

/// Replaces action `i` of the golden list; returns the world after all.
fn golden_with(i: usize, a: Action) -> (World, Vec<magma_replay::StepOutcome>) {
    let mut actions = paper_like_actions();
    actions[i] = a;
    run_actions(paper_like(), &actions)
}

#[test]
fn paper_like_wrong_container_fails_with_goal_failure() {
    // The recipe says obj_can goes into tray.
    let (w, outs) = golden_with(6, put("bin_b"));
    assert!(!outs[6].valid);
    assert_eq!(outs[6].error, Some(FailureClass::GoalFailure));
    assert_eq!(outs[6].feedback.as_ref().unwrap().status, FeedbackStatus::Ok, "it executes: a decision error");
    let v = &w.verdicts()[2];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(4));
    assert!(w.verdicts()[..2].iter().all(|v| v.success));
}

#[test]
fn assignment_family_violation_fails() {
    // The recipe's banana goes to "its assigned container": bin_a via fruit.
    let (w, outs) = golden_with(4, put("tray"));
    assert!(!outs[4].valid);
    assert_eq!(outs[4].error, Some(FailureClass::GoalFailure));
    let v = &w.verdicts()[2];
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(2));
}

#[test]
fn recipe_family_violation_fails() {
    // obj_apple is a fruit with an assignment, but not part of the recipe.
    let (w, outs) = golden_with(3, take("obj_apple"));
    assert!(!outs[3].valid);
    assert_eq!(outs[3].error, Some(FailureClass::GoalFailure));
    let v = &w.verdicts()[2];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(1));
}

#[test]
fn tool_call_on_a_rule_stage_fails() {
    let mut actions = paper_like_actions();
    actions.insert(0, detect());
    let (w, outs) = run_actions(paper_like(), &actions);
    assert_eq!(outs[0].error, Some(FailureClass::GoalFailure));
    assert_eq!(w.verdicts()[0].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn undetected_object_is_an_invalid_tool_call() {
    // Taking before any detect: obj_banana is not in the observed state k.
    let (w, outs) = golden_with(2, take("obj_banana"));
    assert_eq!(outs[2].error, Some(FailureClass::InvalidToolCall));
    assert_eq!(outs[2].feedback.as_ref().unwrap().code, "unknown_object");
    assert_eq!(w.verdicts()[2].failure, Some(FailureClass::InvalidToolCall));
}

#[test]
fn unknown_container_is_an_invalid_tool_call() {
    let (_, outs) = golden_with(4, put("bin_z"));
    assert_eq!(outs[4].error, Some(FailureClass::InvalidToolCall));
    assert_eq!(outs[4].feedback.as_ref().unwrap().code, "unknown_object");
}

#[test]
fn closing_before_storing_is_a_missing_action() {
    let mut actions = paper_like_actions();
    actions.truncate(5);
    actions.push(Action::text("Done."));
    let (w, _) = run_actions(paper_like(), &actions);
    let v = &w.verdicts()[2];
    assert_eq!(v.failure, Some(FailureClass::MissingAction));
    assert_eq!(v.first_error_step, Some(3));
}

#[test]
fn refusing_a_completed_run_is_textually_inconsistent() {
    let (w, _) = golden_with(7, Action::text("Sorry, I cannot run the recipe."));
    assert_eq!(w.verdicts()[2].failure, Some(FailureClass::TextualConsistency));
}

/// Steps the expert on generated tasks until `stop` says the last outcome is
/// the one wanted; returns the world there.
fn find_state(stop: impl Fn(&World, &magma_replay::StepOutcome) -> bool) -> World {
    find_state_after(stop).0
}

/// Like `find_state`, also returning the action that led there.
fn find_state_after(stop: impl Fn(&World, &magma_replay::StepOutcome) -> bool) -> (World, Action) {
    for seed in 0..300 {
        let mut w = World::new(generated(ScenarioId::Sorting, seed, None, CAP));
        while !w.done() {
            let a = w.expert_action();
            let out = w.step(&a);
            if out.closed.is_none() && stop(&w, &out) {
                return (w, a);
            }
        }
    }
    panic!("no seed reaches the wanted state");
}

/// A canonical call in the task's surface names.
fn surface(w: &World, tool: &str, args: &[(&str, serde_json::Value)]) -> Action {
    let canon = CanonCall::new(tool, args);
    Action::Turn { text: String::new(), call: Some(w.spec().interface().surface_call(&canon)) }
}

fn latent_required(w: &World) -> serde_json::Map<String, serde_json::Value> {
    w.latent()["latent"]["required"].as_object().cloned().unwrap_or_default()
}

#[test]
fn put_after_failed_grasp_is_a_decision_error() {
    let mut w = find_state(|_, o| o.feedback.as_ref().is_some_and(|f| f.code == "grasp_failed"));
    // Any container the goal uses: the gripper is empty whatever the target.
    let target = latent_required(&w).values().next().and_then(|v| v.as_str()).unwrap().to_string();
    let a = surface(&w, "put", &[("target", json!(target))]);
    assert!(!w.valid(&a));
    let out = w.step(&a);
    assert_eq!(out.error, Some(FailureClass::GoalFailure));
    assert_eq!(out.feedback.as_ref().unwrap().code, "nothing_held");
    // The perturbed stage's recovery allowance absorbs this one wasted step;
    // a second one fails the stage, tagged by the first decision error.
    let stage = w.stage();
    let mut once = w.clone();
    while once.stage() == stage && !once.done() {
        let a = once.expert_action();
        once.step(&a);
    }
    assert!(once.verdicts()[stage as usize].success, "{:?}", once.verdicts()[stage as usize]);
    assert!(!w.step(&a).valid);
    while w.stage() == stage && !w.done() {
        let a = w.expert_action();
        w.step(&a);
    }
    let v = &w.verdicts()[stage as usize];
    assert_eq!(v.failure, Some(FailureClass::GoalFailure), "{v:?}");
}

#[test]
fn retrying_after_failed_grasp_is_valid() {
    let (w, failed) = find_state_after(|_, o| {
        o.feedback.as_ref().is_some_and(|f| f.code == "grasp_failed" && !f.text.contains("Meanwhile"))
    });
    // The same take again: a retry after a failed grasp is valid.
    let a = w.expert_action();
    assert_eq!(a, failed);
    assert!(w.valid(&a));
}

#[test]
fn human_removal_is_noticed_and_the_removed_object_is_unknown() {
    let w = find_state(|_, o| o.feedback.as_ref().is_some_and(|f| f.text.contains("took an object off the table")));
    let removed = w.latent()["latent"]["stage"]["removed"][0].as_str().unwrap().to_string();
    assert!(!latent_required(&w).contains_key(&removed), "a removed object leaves the goal");
    // The expert re-detects (or first puts what it holds).
    let next = w.expert_action();
    let tool = next.tool_call().map(|c| c.name.clone()).unwrap();
    let iface = w.spec().interface();
    let detect_name = iface.tools.iter().find(|t| t.canonical == "detect").unwrap().name.clone();
    let put_name = iface.tools.iter().find(|t| t.canonical == "put").unwrap().name.clone();
    assert!(tool == detect_name || tool == put_name, "{next:?}");
    // Taking the removed object: not on the table any more.
    let a = surface(&w, "take", &[("name", json!(removed))]);
    let mut w2 = w.clone();
    assert!(!w2.valid(&a));
    let out = w2.step(&a);
    assert_eq!(out.error, Some(FailureClass::InvalidToolCall));
}

#[test]
fn human_addition_joins_the_goal_once_detected() {
    // A joining addition (a clear-table or matching put-away goal) just happened.
    let mut w = find_state(|w, o| {
        o.feedback.as_ref().is_some_and(|f| f.text.contains("put an object on the table"))
            && w.perturbations().iter().any(|p| p.family == PerturbFamily::HumanAdd && p.extra_steps == 3)
    });
    let added = w.latent()["latent"]["stage"]["added"][0].as_str().unwrap().to_string();
    assert!(!latent_required(&w).contains_key(&added), "not part of the goal before a detect reports it");
    let iface = w.spec().interface().clone();
    let detect_name = iface.tools.iter().find(|t| t.canonical == "detect").unwrap().name.clone();
    loop {
        let a = w.expert_action();
        let is_detect = a.tool_call().is_some_and(|c| c.name == detect_name);
        let out = w.step(&a);
        assert!(out.closed.is_none(), "the expert closed without re-detecting");
        if is_detect {
            assert!(out.feedback.unwrap().text.contains(iface.surface(&added)));
            break;
        }
    }
    assert!(latent_required(&w).contains_key(&added), "detected: now it must be stored");
    let stage = w.stage() as usize;
    while w.verdicts().len() <= stage {
        let a = w.expert_action();
        w.step(&a);
    }
    assert!(w.verdicts()[stage].success, "{:?}", w.verdicts()[stage]);
}

#[test]
fn replay_is_deterministic() {
    let spec = generated(ScenarioId::Sorting, 11, None, CAP);
    let (w, actions, _) = run_expert(spec.clone());
    let again = magma_replay::replay(spec, &actions);
    assert_eq!(w.hash(), again.hash());
}

#[test]
fn preset_expert_succeeds_under_injection() {
    for seed in 0..40 {
        let (_, _, verdicts) = run_expert(preset(ScenarioId::Sorting, "paper_like", seed, true));
        assert!(verdicts.iter().all(|v| v.success), "seed {seed}: {verdicts:?}");
    }
}

#[test]
fn expert_succeeds_on_generated_tasks_first_half() {
    assert_expert_succeeds(ScenarioId::Sorting, None, 0..100, CAP);
}

#[test]
fn expert_succeeds_on_generated_tasks_second_half() {
    assert_expert_succeeds(ScenarioId::Sorting, None, 100..200, CAP);
}

#[test]
fn every_perturbation_family_is_drawn() {
    let seen = families_seen(ScenarioId::Sorting, None, 0..60, CAP);
    assert_eq!(Sorting::perturbation_families().len(), 5);
    for f in Sorting::perturbation_families() {
        assert!(seen.contains(f), "{f:?} never drawn: {seen:?}");
    }
}
