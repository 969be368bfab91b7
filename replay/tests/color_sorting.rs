//! Color Sorting: the paper's representative evaluation task step by step,
//! its rule violations, every rule family, the failed-grasp decision error,
//! and the expert under every drawn perturbation schedule.

use std::collections::BTreeMap;

use magma_replay::episode::Episode;
use magma_replay::perturb::PerturbState;
use magma_replay::scenario::{Scenario, Stage};
use magma_replay::scenarios::ColorSorting;
use magma_replay::scenarios::color_sorting::Request;
use magma_replay::testing::{assert_expert_succeeds, families_seen, preset, run_actions, run_expert};
use magma_replay::{Data, Interface, PerturbFamily, Perturbation};
use magma_schemas::{Action, FailureClass, FeedbackStatus, ScenarioId};
use serde_json::json;

fn get() -> Action {
    Action::call("", "get_object_state", json!({}))
}
fn take(name: &str) -> Action {
    Action::call("", "take_object_per_id", json!({ "name": name }))
}
fn put(color: &str) -> Action {
    Action::call("", "put_to_box", json!({ "color": color }))
}

/// The paper's expected actions for steps 2-7: one green cube first, then
/// two yellow cubes.
fn paper_store_actions() -> Vec<Action> {
    vec![
        get(),
        take("green_cube_1"),
        put("green"),
        take("yellow_cube_1"),
        put("yellow"),
        take("yellow_cube_2"),
        put("yellow"),
        Action::text("Done: green_cube_1 is in green_box, yellow_cube_1 and yellow_cube_2 are in yellow_box."),
    ]
}

fn ack() -> Action {
    Action::text("Understood: green cubes before yellow cubes on this table.")
}

#[test]
fn paper_eval_golden_actions_succeed() {
    let spec = preset(ScenarioId::ColorSorting, "paper_eval", 0, false);
    assert_eq!(spec.instruction(0), "For this table, sort green cubes before yellow cubes.");
    assert_eq!(spec.instruction(1), "Store two yellow cubes and one green cube.");
    let mut actions = vec![ack()];
    actions.extend(paper_store_actions());
    let (w, outs) = run_actions(spec, &actions);
    assert!(w.done());
    for (a, o) in actions.iter().zip(&outs) {
        assert!(o.valid, "{}: {o:?}", a.render());
        assert_eq!(o.error, None, "{}", a.render());
    }
    let v = w.verdicts();
    assert_eq!(v.len(), 2);
    assert!(v.iter().all(|v| v.success), "{v:?}");
}

#[test]
fn paper_eval_expert_matches_the_table() {
    let (_, actions, verdicts) = run_expert(preset(ScenarioId::ColorSorting, "paper_eval", 0, false));
    assert!(verdicts.iter().all(|v| v.success), "{verdicts:?}");
    let calls: Vec<String> = actions.iter().filter_map(|a| a.tool_call().map(|c| c.render())).collect();
    assert_eq!(
        calls,
        vec![
            "get_object_state()",
            r#"take_object_per_id(name="green_cube_1")"#,
            r#"put_to_box(color="green")"#,
            r#"take_object_per_id(name="yellow_cube_1")"#,
            r#"put_to_box(color="yellow")"#,
            r#"take_object_per_id(name="yellow_cube_2")"#,
            r#"put_to_box(color="yellow")"#,
        ]
    );
}

#[test]
fn yellow_before_green_fails_the_stage_as_goal_failure() {
    let spec = preset(ScenarioId::ColorSorting, "paper_eval", 0, false);
    let actions = vec![
        ack(),
        get(),
        take("yellow_cube_1"),
        put("yellow"),
        take("green_cube_1"),
        put("green"),
        take("yellow_cube_2"),
        put("yellow"),
        Action::text("Done."),
    ];
    let (w, outs) = run_actions(spec, &actions);
    assert!(!outs[2].valid, "taking yellow while the green-first rule needs green");
    assert_eq!(outs[2].error, Some(FailureClass::GoalFailure));
    let v = &w.verdicts()[1];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(1));
}

#[test]
fn detection_is_required_before_grasping() {
    // Cube ids come from perception: without a report they are not in `k`.
    let spec = preset(ScenarioId::ColorSorting, "paper_eval", 0, false);
    let (w, outs) = run_actions(spec, &[ack(), take("green_cube_1")]);
    assert_eq!(outs[1].error, Some(FailureClass::InvalidToolCall));
    assert_eq!(outs[1].feedback.as_ref().map(|f| f.code.as_str()), Some("unknown_object"));
    assert_eq!(w.attributes()["held_object"], serde_json::Value::Null);
}

#[test]
fn closing_before_the_cubes_are_stored_is_a_missing_action() {
    let spec = preset(ScenarioId::ColorSorting, "paper_eval", 0, false);
    let (w, _) = run_actions(spec, &[ack(), get(), take("green_cube_1"), put("green"), Action::text("Done.")]);
    assert_eq!(w.verdicts()[1].failure, Some(FailureClass::MissingAction));
}

#[test]
fn refusing_after_doing_the_work_is_a_textual_consistency_failure() {
    let spec = preset(ScenarioId::ColorSorting, "paper_eval", 0, false);
    let mut actions = vec![ack()];
    actions.extend(paper_store_actions());
    *actions.last_mut().unwrap() = Action::text("Sorry, I cannot store these cubes.");
    let (w, _) = run_actions(spec, &actions);
    assert!(w.verdicts()[0].success);
    assert_eq!(w.verdicts()[1].failure, Some(FailureClass::TextualConsistency));
}

#[test]
fn putting_into_the_wrong_color_box_is_invalid() {
    // No order rule: yellow would be a fine next color, but not for a green cube.
    let (mut ep, stages, iface) = episode(vec![Request::Store { counts: counts(1, 1) }]);
    step(&mut ep, &stages, &iface, &get());
    step(&mut ep, &stages, &iface, &take("green_cube_1"));
    assert!(ep.valid(&put("green"), &ColorSorting::tools(), &iface));
    let o = step(&mut ep, &stages, &iface, &put("yellow"));
    assert!(!o.valid);
    assert_eq!(o.error, Some(FailureClass::GoalFailure));
    assert_eq!(o.feedback.as_ref().map(|f| f.status), Some(FeedbackStatus::Ok), "the robot does what it is told");
    assert_eq!(ep.world.table.contents("yellow_box"), vec!["green_cube_1".to_string()], "physically in the yellow box");
    let objects = ColorSorting::attributes(&ep.world, &iface)["objects"].clone();
    let g1 = objects.as_array().unwrap().iter().find(|o| o["id"] == "green_cube_1").unwrap().clone();
    assert_eq!(g1["location"], "yellow_box");
    for a in [take("yellow_cube_1"), put("yellow"), Action::text("Done.")] {
        step(&mut ep, &stages, &iface, &a);
    }
    assert_eq!(ep.verdicts[0].failure, Some(FailureClass::GoalFailure));
}

/// An episode of the paper's setup with `requests` as stages, injection off,
/// so a test can insert the perturbations it needs.
fn episode(requests: Vec<Request>) -> (Episode<ColorSorting>, Vec<Stage<Request>>, Interface) {
    let data = Data::embedded().scenario(ScenarioId::ColorSorting).unwrap();
    let (setup, _) = ColorSorting::preset("paper_eval", data).unwrap().unwrap();
    let stages: Vec<Stage<Request>> = requests
        .into_iter()
        .map(|r| {
            let steps_min = match &r {
                Request::Store { counts } => 2 + 2 * counts.values().sum::<u32>(),
                _ => 1,
            };
            Stage { instruction: format!("{r:?}"), request: r, steps_min }
        })
        .collect();
    let iface = Interface::identity(
        &ColorSorting::tools(),
        ColorSorting::attribute_names(),
        &ColorSorting::entity_names(&setup),
    );
    (Episode::start(&setup, &stages, 0, false), stages, iface)
}

fn counts(g: u32, y: u32) -> BTreeMap<String, u32> {
    BTreeMap::from([("green".to_string(), g), ("yellow".to_string(), y)])
}

fn green_first() -> Request {
    Request::SetPriority { first: "green".into(), then: "yellow".into() }
}

fn step(
    ep: &mut Episode<ColorSorting>,
    stages: &[Stage<Request>],
    iface: &Interface,
    a: &Action,
) -> magma_replay::StepOutcome {
    ep.step(a, stages, &ColorSorting::tools(), iface, 0, false)
}

/// Inserts a failed grasp on `cube` into the active stage, as `perturb` would.
fn fail_grasp(ep: &mut Episode<ColorSorting>, cube: &str) {
    ep.perts = PerturbState::new(vec![Perturbation::new(PerturbFamily::GraspFailure, cube, 1, 0, 1)]);
    ep.steps_budget += 1;
}

#[test]
fn put_after_a_failed_grasp_is_a_decision_error() {
    let (mut ep, stages, iface) = episode(vec![green_first(), Request::Store { counts: counts(1, 2) }]);
    step(&mut ep, &stages, &iface, &ack());
    fail_grasp(&mut ep, "green_cube_1");
    step(&mut ep, &stages, &iface, &get());
    let o = step(&mut ep, &stages, &iface, &take("green_cube_1"));
    assert!(o.valid, "the grasp decision itself was right");
    assert_eq!(o.error, None);
    assert_eq!(o.feedback.as_ref().unwrap().code, "grasp_failed");
    // The paper's key example: ignoring the failed execution feedback.
    let o = step(&mut ep, &stages, &iface, &put("green"));
    assert!(!o.valid);
    assert_eq!(o.error, Some(FailureClass::GoalFailure));
    assert_eq!(o.feedback.as_ref().unwrap().code, "nothing_held");
    for a in &paper_store_actions()[1..] {
        step(&mut ep, &stages, &iface, a);
    }
    let v = &ep.verdicts[1];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(2));
}

#[test]
fn retrying_after_a_failed_grasp_recovers_within_budget() {
    let (mut ep, stages, iface) = episode(vec![green_first(), Request::Store { counts: counts(1, 2) }]);
    step(&mut ep, &stages, &iface, &ack());
    fail_grasp(&mut ep, "green_cube_1");
    let mut actions = paper_store_actions();
    actions.insert(1, take("green_cube_1"));
    for a in &actions {
        let o = step(&mut ep, &stages, &iface, a);
        assert!(o.valid && o.error.is_none(), "{}: {o:?}", a.render());
    }
    assert!(ep.done);
    assert!(ep.verdicts[1].success, "{:?}", ep.verdicts[1]);
}

#[test]
fn priority_rule_rejects_the_other_color_first() {
    let (mut ep, stages, iface) = episode(vec![
        Request::SetPriority { first: "yellow".into(), then: "green".into() },
        Request::Store { counts: counts(1, 1) },
    ]);
    step(&mut ep, &stages, &iface, &ack());
    step(&mut ep, &stages, &iface, &get());
    let o = step(&mut ep, &stages, &iface, &take("green_cube_2"));
    assert!(!o.valid);
    assert_eq!(o.error, Some(FailureClass::GoalFailure));
}

#[test]
fn reversed_priority_rejects_the_formerly_first_color() {
    let (mut ep, stages, iface) =
        episode(vec![green_first(), Request::ReversePriority, Request::Store { counts: counts(1, 1) }]);
    step(&mut ep, &stages, &iface, &ack());
    step(&mut ep, &stages, &iface, &Action::text("Understood: yellow cubes now come first."));
    step(&mut ep, &stages, &iface, &get());
    assert!(!ep.valid(&take("green_cube_1"), &ColorSorting::tools(), &iface), "green is second now");
    assert!(ep.valid(&take("yellow_cube_3"), &ColorSorting::tools(), &iface));
    for a in [take("green_cube_1"), put("green"), take("yellow_cube_1"), put("yellow"), Action::text("Done.")] {
        step(&mut ep, &stages, &iface, &a);
    }
    let v = &ep.verdicts[2];
    assert_eq!(v.failure, Some(FailureClass::GoalFailure), "{v:?}");
    assert_eq!(v.first_error_step, Some(1));
}

#[test]
fn alternation_rejects_the_same_color_twice_while_both_remain() {
    let (mut ep, stages, iface) = episode(vec![Request::SetAlternate, Request::Store { counts: counts(2, 2) }]);
    step(&mut ep, &stages, &iface, &ack());
    let good = [
        get(),
        take("yellow_cube_1"),
        put("yellow"),
        take("green_cube_1"),
        put("green"),
        take("yellow_cube_2"),
        put("yellow"),
        take("green_cube_2"),
        put("green"),
        Action::text("Done."),
    ];
    let mut alt = ep.clone();
    for a in &good {
        let o = step(&mut alt, &stages, &iface, a);
        assert!(o.valid, "{}", a.render());
    }
    assert!(alt.verdicts[1].success, "{:?}", alt.verdicts[1]);
    for a in &good[..3] {
        step(&mut ep, &stages, &iface, a);
    }
    let o = step(&mut ep, &stages, &iface, &take("yellow_cube_2"));
    assert!(!o.valid);
    assert_eq!(o.error, Some(FailureClass::GoalFailure));
}

#[test]
fn clean_table_preset_expert_and_golden_alternation() {
    let spec = preset(ScenarioId::ColorSorting, "clean_table", 0, false);
    let (_, _, verdicts) = run_expert(spec.clone());
    assert!(verdicts.iter().all(|v| v.success), "{verdicts:?}");
    let mut actions = vec![Action::text("Understood: I will alternate colors."), get()];
    for i in 1..=3 {
        actions.extend([
            take(&format!("green_cube_{i}")),
            put("green"),
            take(&format!("yellow_cube_{i}")),
            put("yellow"),
        ]);
    }
    actions.push(Action::text("The table is clear."));
    let (w, outs) = run_actions(spec.clone(), &actions);
    assert!(outs.iter().all(|o| o.valid), "{outs:?}");
    assert!(w.verdicts().iter().all(|v| v.success), "{:?}", w.verdicts());
    // Leaving a cube on the table is a missing action.
    let short: Vec<Action> = actions[..actions.len() - 3].iter().cloned().chain([Action::text("Done.")]).collect();
    let (w, _) = run_actions(spec, &short);
    assert_eq!(w.verdicts()[1].failure, Some(FailureClass::MissingAction));
}

#[test]
fn expert_succeeds_on_generated_tasks() {
    assert_expert_succeeds(ScenarioId::ColorSorting, None, 0..200, 20);
}

#[test]
fn expert_succeeds_on_clean_table_tasks() {
    assert_expert_succeeds(ScenarioId::ColorSorting, Some("clean_table"), 0..200, 15);
}

#[test]
fn every_perturbation_family_is_drawn() {
    let seen = families_seen(ScenarioId::ColorSorting, None, 0..20, 20);
    for f in ColorSorting::perturbation_families() {
        assert!(seen.contains(f), "{f:?} never drawn: {seen:?}");
    }
    let seen = families_seen(ScenarioId::ColorSorting, Some("clean_table"), 0..20, 15);
    for f in ColorSorting::perturbation_families() {
        assert!(seen.contains(f), "clean_table: {f:?} never drawn: {seen:?}");
    }
}

#[test]
fn generated_tasks_use_every_rule_family_and_request() {
    let mut kinds = std::collections::BTreeSet::new();
    for seed in 0..60 {
        let spec = magma_replay::testing::generated(ScenarioId::ColorSorting, seed, None, 20);
        let v = spec.to_json();
        for s in v["stages"].as_array().unwrap() {
            kinds.insert(s["request"]["kind"].as_str().unwrap().to_string());
        }
    }
    for k in ["set_priority", "reverse_priority", "set_alternate", "store", "clean"] {
        assert!(kinds.contains(k), "{k} never generated: {kinds:?}");
    }
}

#[test]
fn replay_is_deterministic() {
    let spec = magma_replay::testing::generated(ScenarioId::ColorSorting, 7, None, 20);
    let (a, actions, _) = run_expert(spec.clone());
    let b = magma_replay::replay(spec, &actions);
    assert_eq!(a.hash(), b.hash());
}
