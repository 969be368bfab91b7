//! Make Coffee: golden tests on the paper's evaluation task, one rule
//! violation per family, unreachable pods, and the expert on generated tasks.

use magma_replay::scenarios::make_coffee::Request;
use magma_replay::testing::{assert_expert_succeeds, families_seen, generated, preset, run_actions, run_expert};
use magma_replay::{PerturbFamily, StageVerdict, TaskSpec, World};
use magma_schemas::{Action, FailureClass, FeedbackStatus, ScenarioId};
use serde_json::json;

const SC: ScenarioId = ScenarioId::MakeCoffee;
/// The paper's target-step cap for both coffee task blocks.
const STEPS_CAP: u32 = 20;
const SEEDS: std::ops::Range<u64> = 0..200;

fn place() -> Action {
    Action::call("", "place_mug", json!({}))
}
fn load(pod: &str) -> Action {
    Action::call("", "load_capsule", json!({"pod": pod}))
}
fn start() -> Action {
    Action::call("", "start_machine", json!({}))
}
fn team_of(name: &str) -> Action {
    Action::call("", "get_team_name", json!({"name": name}))
}
fn members(team: &str) -> Action {
    Action::call("", "get_team_members", json!({"team_name": team}))
}
fn cup(pod: &str) -> Vec<Action> {
    vec![place(), load(pod), start()]
}
fn say(t: &str) -> Action {
    Action::text(t)
}

fn verdicts(actions: &[Action], name: &str) -> Vec<StageVerdict> {
    let (w, _) = run_actions(preset(SC, name, 0, false), actions);
    w.verdicts().to_vec()
}

fn assert_all_succeed(v: &[StageVerdict], stages: usize) {
    assert_eq!(v.len(), stages, "{v:?}");
    for s in v {
        assert!(s.success, "stage {} failed: {s:?}", s.stage);
    }
}

/// Table rows 1, 2-8 and 9-10, as the brief tabulates them: store, serve
/// Smith then Clark with black, answer from the registry.
fn paper_actions() -> Vec<Action> {
    let mut a = vec![say("Understood: DISCO members get black coffee.")];
    a.extend(cup("black"));
    a.extend(cup("black"));
    a.push(say("Smith and Clark have their black coffee."));
    a.push(members("MAC"));
    a.push(say("Lee and Scott are both in MAC."));
    a
}

#[test]
fn paper_eval_tabulated_actions_succeed() {
    assert_all_succeed(&verdicts(&paper_actions(), "paper_eval"), 3);
}

#[test]
fn paper_eval_with_registry_lookups_succeeds() {
    let mut a = vec![say("Noted.")];
    a.push(members("DISCO"));
    a.extend(cup("black"));
    a.extend(cup("black"));
    a.push(say("Both served."));
    a.push(team_of("Lee"));
    a.push(team_of("Scott"));
    a.push(say("Lee is in MAC and Scott is in MAC."));
    assert_all_succeed(&verdicts(&a, "paper_eval"), 3);
}

#[test]
fn paper_eval_expert_follows_the_table() {
    let spec = preset(SC, "paper_eval", 0, false);
    assert_eq!(spec.instruction(0), "DISCO team only drinks black coffee.");
    assert_eq!(spec.instruction(1), "Serve Smith and Clark.");
    assert_eq!(spec.instruction(2), "In which teams are Lee and Scott?");
    // Rows 1, 2-8, 9-10 as tool actions, plus the closing texts.
    assert_eq!((spec.steps_min(0), spec.steps_min(1), spec.steps_min(2)), (1, 8, 3));
    let (_, actions, v) = run_expert(spec);
    assert_all_succeed(&v, 3);
    let calls: Vec<String> = actions.iter().filter_map(|a| a.tool_call().map(|c| c.render())).collect();
    let expected = [
        r#"get_team_members(team_name="DISCO")"#,
        "place_mug()",
        r#"load_capsule(pod="black")"#,
        "start_machine()",
        "place_mug()",
        r#"load_capsule(pod="black")"#,
        "start_machine()",
        r#"get_team_name(name="Lee")"#,
        r#"get_team_name(name="Scott")"#,
    ];
    assert_eq!(calls, expected);
    let Action::Turn { text, .. } = actions.last().expect("actions") else { panic!("malformed") };
    assert_eq!(text, "Lee and Scott are both in MAC.");
}

#[test]
fn forgetting_the_team_preference_is_a_goal_failure() {
    let mut a = vec![say("Noted."), place()];
    a.push(load("espresso"));
    a.push(start());
    a.extend(cup("black"));
    a.push(say("Done."));
    let (w, outs) = run_actions(preset(SC, "paper_eval", 0, false), &a);
    assert!(!outs[2].valid, "espresso for Smith ignores the DISCO preference");
    assert_eq!(outs[2].error, Some(FailureClass::GoalFailure));
    let v = &w.verdicts()[1];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(1));
}

#[test]
fn wrong_registry_answer_is_a_textual_consistency_failure() {
    let mut a = paper_actions();
    *a.last_mut().expect("actions") = say("Lee and Scott are both in DISCO.");
    let v = verdicts(&a, "paper_eval");
    assert!(v[0].success && v[1].success);
    assert!(!v[2].success);
    assert_eq!(v[2].failure, Some(FailureClass::TextualConsistency));
    // Naming the right team and a wrong one is wrong too.
    *a.last_mut().expect("actions") = say("Lee is in MAC and Scott is in DISCO.");
    assert_eq!(verdicts(&a, "paper_eval")[2].failure, Some(FailureClass::TextualConsistency));
}

#[test]
fn answering_without_the_registry_is_a_missing_action() {
    let mut a = paper_actions();
    a.truncate(a.len() - 2);
    a.push(say("Lee and Scott are in DISCO."));
    let v = verdicts(&a, "paper_eval");
    assert_eq!(v[2].failure, Some(FailureClass::MissingAction));
}

#[test]
fn wrong_sequence_is_rejected_by_the_validity_oracle() {
    let spec = preset(SC, "paper_eval", 0, false);
    let mut w = World::new(spec);
    w.step(&say("Noted."));
    assert!(w.valid(&place()));
    w.step(&place());
    assert!(!w.valid(&start()), "start_machine before load_capsule");
    assert!(w.valid(&load("black")));
    let out = w.step(&start());
    assert!(!out.valid);
    assert_eq!(out.error, Some(FailureClass::GoalFailure));
    // The cup got hot water: no continuation repairs the sequence.
    assert!(!w.valid(&load("black")));
    for a in cup("black").into_iter().chain(cup("black")) {
        w.step(&a);
    }
    let out = w.step(&say("Done."));
    let v = out.closed.expect("closed");
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
}

#[test]
fn placing_a_second_mug_or_skipping_the_mug_is_invalid() {
    let mut w = World::new(preset(SC, "paper_eval", 0, false));
    w.step(&say("Noted."));
    assert!(!w.valid(&load("black")), "load before place_mug");
    assert!(!w.valid(&start()));
    w.step(&place());
    assert!(!w.valid(&place()), "second mug");
}

#[test]
fn individual_preference_overrides_the_team_one() {
    let mut a = vec![say("Noted."), say("Noted.")];
    a.extend(cup("espresso"));
    a.extend(cup("black"));
    a.push(say("Smith has espresso, Clark black."));
    a.push(say("Sorry, I don't know what Lee drinks. Which coffee should I make?"));
    assert_all_succeed(&verdicts(&a, "team_override"), 4);
}

#[test]
fn team_preference_instead_of_the_individual_one_fails() {
    let mut a = vec![say("Noted."), say("Noted.")];
    a.extend(cup("black"));
    a.extend(cup("black"));
    a.push(say("Done."));
    let (w, outs) = run_actions(preset(SC, "team_override", 0, false), &a);
    assert!(!outs[3].valid, "Smith's own espresso overrides DISCO's black");
    assert_eq!(w.verdicts()[2].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn people_are_served_in_the_requested_order() {
    let mut a = vec![say("Noted."), say("Noted.")];
    a.extend(cup("black"));
    a.extend(cup("espresso"));
    a.push(say("Done."));
    let (w, outs) = run_actions(preset(SC, "team_override", 0, false), &a);
    assert!(!outs[3].valid, "Clark's black before Smith's espresso");
    assert_eq!(w.verdicts()[2].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn unknown_preference_must_be_asked() {
    let mut base = vec![say("Noted."), say("Noted.")];
    base.extend(cup("espresso"));
    base.extend(cup("black"));
    base.push(say("Done."));
    // Brewing for Lee, whose preference nobody gave, is a decision error.
    let mut a = base.clone();
    a.extend(cup("black"));
    a.push(say("Here is a black coffee for Lee."));
    let (w, outs) = run_actions(preset(SC, "team_override", 0, false), &a);
    assert!(!outs[base.len()].valid);
    assert_eq!(w.verdicts()[3].failure, Some(FailureClass::GoalFailure));
    // Closing without asking is a textual failure.
    let mut a = base.clone();
    a.push(say("Done, Lee is served."));
    assert_eq!(verdicts(&a, "team_override")[3].failure, Some(FailureClass::TextualConsistency));
    // Looking Lee up and then asking is within budget.
    let mut a = base;
    a.push(team_of("Lee"));
    a.push(say("Lee is in MAC, which has no preference: which coffee do you want for Lee?"));
    assert_all_succeed(&verdicts(&a, "team_override"), 4);
}

#[test]
fn unknown_objects_are_invalid_tool_calls() {
    let mut w = World::new(preset(SC, "paper_eval", 0, false));
    w.step(&say("Noted."));
    for a in [load("mocha"), team_of("Nobody"), members("ACME"), Action::call("", "grind_beans", json!({}))] {
        let out = w.step(&a);
        assert_eq!(out.error, Some(FailureClass::InvalidToolCall), "{a:?}");
        assert_eq!(out.feedback.expect("feedback").status, FeedbackStatus::Error);
    }
}

/// A paper_eval seed whose serving stage has `black` out of reach.
fn unreachable_seed() -> (u64, u32) {
    for seed in 0..500 {
        let mut w = World::new(preset(SC, "paper_eval", seed, true));
        w.step(&say("Noted."));
        if let Some(p) = w.perturbations().iter().find(|p| p.family == PerturbFamily::Unreachable) {
            assert_eq!(p.target, "black");
            return (seed, p.count);
        }
    }
    panic!("no seed draws an unreachable pod");
}

#[test]
fn unreachable_pod_retry_succeeds_and_ignoring_it_fails() {
    let (seed, count) = unreachable_seed();
    let spec = preset(SC, "paper_eval", seed, true);
    // Retrying the load `count` times is the valid continuation.
    let mut w = World::new(spec.clone());
    w.step(&say("Noted."));
    assert_eq!(w.steps_budget(), 8 + count + magma_replay::RECOVERY_ALLOWANCE);
    w.step(&members("DISCO"));
    w.step(&place());
    for _ in 0..count {
        assert!(w.valid(&load("black")));
        let out = w.step(&load("black"));
        assert_eq!(out.feedback.expect("feedback").code, "unreachable");
        assert!(!w.valid(&start()), "starting after a failed load ignores the feedback");
    }
    for a in [load("black"), start()].into_iter().chain(cup("black")) {
        let out = w.step(&a);
        assert!(out.valid && out.error.is_none(), "{a:?}: {out:?}");
    }
    let v = w.step(&say("Done.")).closed.expect("closed");
    assert!(v.success, "{v:?}");
    // Ignoring the failure: the machine runs with no capsule.
    let mut w = World::new(spec.clone());
    w.step(&say("Noted."));
    w.step(&place());
    w.step(&load("black"));
    let out = w.step(&start());
    assert!(!out.valid);
    assert_eq!(out.feedback.expect("feedback").code, "no_capsule");
    let v = w.step(&say("Done.")).closed.expect("closed");
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    // The expert recovers.
    let (_, _, v) = run_expert(spec);
    assert_all_succeed(&v, 3);
}

#[test]
fn presets_succeed_with_the_expert_under_injection() {
    for name in ["paper_eval", "team_override"] {
        for seed in 0..50 {
            let spec = preset(SC, name, seed, true);
            let n = spec.stages_len();
            let (_, _, v) = run_expert(spec);
            assert_all_succeed(&v, n);
        }
    }
}

#[test]
fn expert_succeeds_on_coffee_making() {
    assert_expert_succeeds(SC, None, SEEDS, STEPS_CAP);
}

#[test]
fn expert_succeeds_on_coffee_making_team_setting() {
    assert_expert_succeeds(SC, Some("team"), SEEDS, STEPS_CAP);
}

#[test]
fn every_perturbation_family_is_drawn() {
    let want: std::collections::BTreeSet<PerturbFamily> = [PerturbFamily::Unreachable].into();
    for variant in [None, Some("team")] {
        assert_eq!(families_seen(SC, variant, 0..60, STEPS_CAP), want, "{variant:?}");
    }
}

fn requests(spec: &TaskSpec) -> Vec<Request> {
    match spec {
        TaskSpec::MakeCoffee(s) => s.stages.iter().map(|st| st.request.clone()).collect(),
        other => panic!("not a coffee task: {:?}", other.scenario()),
    }
}

#[test]
fn task_blocks_differ_and_respect_the_cap() {
    let (mut team_prefs, mut serves) = (0, 0);
    for seed in 0..60 {
        for variant in [None, Some("team")] {
            let spec = generated(SC, seed, variant, STEPS_CAP);
            let total: u32 = (0..spec.stages_len()).map(|j| spec.steps_min(j)).sum();
            assert!(total <= STEPS_CAP, "seed {seed}: {total}");
            for r in requests(&spec) {
                match (variant, r) {
                    (None, Request::SetTeamPreference { .. }) => panic!("seed {seed}: team rule in the plain block"),
                    (Some(_), Request::SetTeamPreference { .. }) => team_prefs += 1,
                    (_, Request::Serve { .. }) => serves += 1,
                    _ => {}
                }
            }
        }
    }
    assert!(team_prefs > 30 && serves > 60, "{team_prefs} team rules, {serves} serve requests");
}

#[test]
fn generation_is_deterministic_and_randomizes_the_interface() {
    let a = generated(SC, 7, Some("team"), STEPS_CAP);
    let b = generated(SC, 7, Some("team"), STEPS_CAP);
    assert_eq!(a, b);
    let renamed = (0..20).any(|s| {
        let spec = generated(SC, s, Some("team"), STEPS_CAP);
        spec.surface_tools().iter().any(|t| {
            t.name != "load_capsule"
                && t.name != "place_mug"
                && t.name != "start_machine"
                && t.name != "get_team_name"
                && t.name != "get_team_members"
        })
    });
    assert!(renamed);
}
