//! Press Button: the preset played as tabulated, each rule family's
//! violation rejected, and the expert completing generated tasks.

use magma_replay::testing::{assert_expert_succeeds, generated, preset, run_actions, run_expert};
use magma_schemas::{Action, FailureClass, ScenarioId};
use serde_json::json;

fn press(id: &str) -> Action {
    Action::call("", "press_button", json!({ "id": id }))
}

fn ok() -> Action {
    Action::text("Understood.")
}

#[test]
fn preset_as_tabulated_succeeds() {
    let spec = preset(ScenarioId::PressButton, "even_first", 0, false);
    // Even before odd; then b8 as prefix before 5 and 6 (even first: 6 then 5).
    let actions = vec![
        ok(),
        press("b2"),
        press("b4"),
        press("b1"),
        press("b3"),
        ok(),
        ok(),
        press("b8"),
        press("b6"),
        press("b5"),
        ok(),
    ];
    let (w, _) = run_actions(spec, &actions);
    assert!(w.done());
    let v: Vec<bool> = w.verdicts().iter().map(|v| v.success).collect();
    assert_eq!(v, vec![true, true, true, true], "{:?}", w.verdicts());
}

#[test]
fn parity_violation_is_a_goal_failure() {
    let spec = preset(ScenarioId::PressButton, "even_first", 0, false);
    let (w, outs) = run_actions(spec, &[ok(), press("b1"), press("b2"), press("b3"), press("b4"), ok()]);
    assert!(!outs[1].valid, "odd before even must be invalid");
    let v = &w.verdicts()[1];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(0));
}

#[test]
fn forgotten_prefix_is_rejected() {
    let spec = preset(ScenarioId::PressButton, "even_first", 0, false);
    let mut actions = vec![ok(), press("b2"), press("b4"), press("b1"), press("b3"), ok(), ok()];
    actions.extend([press("b6"), press("b5"), ok()]);
    let (w, outs) = run_actions(spec, &actions);
    assert!(!outs[7].valid, "the prefix b8 must come first");
    assert_eq!(w.verdicts()[3].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn stopping_early_is_a_missing_action_and_refusing_a_rule_is_textual() {
    let spec = preset(ScenarioId::PressButton, "even_first", 0, false);
    let (w, _) = run_actions(spec.clone(), &[ok(), press("b2"), Action::text("Done.")]);
    assert_eq!(w.verdicts()[1].failure, Some(FailureClass::MissingAction));
    let (w, _) = run_actions(spec, &[Action::text("Sorry, I cannot follow that rule.")]);
    assert_eq!(w.verdicts()[0].failure, Some(FailureClass::TextualConsistency));
}

#[test]
fn format_and_invalid_calls_are_classified() {
    let spec = preset(ScenarioId::PressButton, "even_first", 0, false);
    let bad_name = Action::call("", "push", json!({"id": "b2"}));
    let bad_arg = Action::call("", "press_button", json!({"button": "b2"}));
    let bad_obj = press("b42");
    for (a, class) in [
        (Action::Malformed { raw: "{{".into() }, FailureClass::FormatFailure),
        (bad_name, FailureClass::InvalidToolCall),
        (bad_arg, FailureClass::InvalidToolCall),
        (bad_obj, FailureClass::InvalidToolCall),
    ] {
        let (w, outs) = run_actions(spec.clone(), &[ok(), a, Action::text("Done.")]);
        assert_eq!(outs[1].error, Some(class));
        assert_eq!(w.verdicts()[1].failure, Some(class));
    }
}

#[test]
fn expert_completes_generated_tasks() {
    assert_expert_succeeds(ScenarioId::PressButton, None, 0..200, 20);
}

#[test]
fn generated_tasks_use_every_rule_family() {
    let mut kinds = std::collections::BTreeSet::new();
    for seed in 0..100 {
        let spec = generated(ScenarioId::PressButton, seed, None, 20);
        for s in spec.to_json()["stages"].as_array().unwrap() {
            kinds.insert(s["request"]["kind"].as_str().unwrap().to_string());
        }
    }
    for k in ["set_before", "set_parity", "set_prefix", "forget_all", "forget", "press", "press_exact"] {
        assert!(kinds.contains(k), "no {k} request in 100 tasks: {kinds:?}");
    }
    let (_, _, v) = run_expert(generated(ScenarioId::PressButton, 1, None, 20));
    assert!(v.iter().all(|v| v.success));
}
