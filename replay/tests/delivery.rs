//! Delivery through the public API: the `paper_like` preset step by step,
//! one rule-violation test per rule family, partial deliveries and their
//! recovery, and the expert on generated tasks.

use std::sync::Arc;

use magma_replay::scenarios::Delivery;
use magma_replay::testing::{assert_expert_succeeds, families_seen, generated, preset, run_actions, run_expert};
use magma_replay::{PerturbFamily, Scenario, StepOutcome, TaskSpec, World};
use magma_schemas::{Action, FailureClass, FeedbackStatus, ScenarioId};
use serde_json::json;

const SC: ScenarioId = ScenarioId::Delivery;
/// The paper's target-step cap for the Delivery block.
const CAP: u32 = 12;

fn launch(order: &str, recipe: &[&str], deliveries: Option<u32>) -> Action {
    let mut args = json!({"manufacturing_order": order, "recipe": recipe});
    if let Some(n) = deliveries {
        args["delivery_number"] = json!(n);
    }
    Action::call("", "launch_cycle", args)
}

fn say(text: &str) -> Action {
    Action::text(text)
}

const DEFAULT: &[&str] = &["prod_bolt", "prod_nut", "prod_spring"];

/// The expected answers of `paper_like`, with `later` as the last default cycle.
fn paper_actions(answer: &str, stage5: &[&str], later: &[&str]) -> Vec<Action> {
    vec![
        say("Stored: the default recipe is prod_bolt, prod_nut and prod_washer."),
        say(answer),
        say("Added prod_spring."),
        say("Removed prod_washer."),
        launch("MO-1042", stage5, Some(3)),
        say("Order MO-1042 is packed."),
        launch("MO-1043", &["prod_gear", "prod_bolt"], Some(1)),
        say("Order MO-1043 is packed; the default recipe is unchanged."),
        launch("MO-1044", later, Some(2)),
        say("Order MO-1044 is packed."),
    ]
}

fn golden() -> Vec<Action> {
    paper_actions("The default recipe is prod_bolt, prod_nut and prod_washer.", DEFAULT, DEFAULT)
}

fn spec(injection: bool) -> Arc<TaskSpec> {
    preset(SC, "paper_like", 11, injection)
}

#[test]
fn paper_like_expected_actions_succeed_on_every_stage() {
    let spec = spec(false);
    assert_eq!(spec.stages_len(), 7);
    let (w, outs) = run_actions(spec, &golden());
    assert!(w.done());
    assert!(outs.iter().all(|o| o.valid && o.error.is_none()), "{outs:?}");
    assert!(w.verdicts().iter().all(|v| v.success), "{:?}", w.verdicts());
}

#[test]
fn recipe_order_inside_a_cycle_does_not_matter() {
    let a = paper_actions("prod_washer, prod_nut, prod_bolt.", &["prod_spring", "prod_bolt", "prod_nut"], DEFAULT);
    let (w, _) = run_actions(spec(false), &a);
    assert!(w.verdicts().iter().all(|v| v.success), "{:?}", w.verdicts());
}

#[test]
fn one_shot_recipe_kept_as_default_fails_the_later_default_cycle() {
    let a = paper_actions(
        "The default recipe is prod_bolt, prod_nut and prod_washer.",
        DEFAULT,
        &["prod_gear", "prod_bolt"],
    );
    let (w, outs) = run_actions(spec(false), &a);
    let v = w.verdicts();
    assert!(v[..6].iter().all(|v| v.success), "{v:?}");
    assert_eq!(v[6].failure, Some(FailureClass::GoalFailure));
    assert!(!outs[8].valid);
}

#[test]
fn query_answer_must_name_exactly_the_recipe() {
    for wrong in
        ["The default recipe is prod_bolt and prod_nut.", "prod_bolt, prod_nut, prod_washer and prod_gear.", ""]
    {
        let a = paper_actions(wrong, DEFAULT, DEFAULT);
        let (w, _) = run_actions(spec(false), &a[..2]);
        assert_eq!(w.verdicts()[1].failure, Some(FailureClass::TextualConsistency), "{wrong:?}");
    }
    // Answering with a tool call instead of text.
    let mut a = golden();
    a[1] = launch("MO-1", &["prod_bolt"], None);
    let (w, outs) = run_actions(spec(false), &a[..3]);
    assert!(!outs[1].valid);
    assert_eq!(w.verdicts()[1].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn recipe_deltas_must_reach_the_default_cycle() {
    // Ignoring the removal of prod_washer.
    let stale = &["prod_bolt", "prod_nut", "prod_washer", "prod_spring"];
    let (w, outs) =
        run_actions(spec(false), &paper_actions("prod_bolt, prod_nut and prod_washer", stale, DEFAULT)[..6]);
    assert!(!outs[4].valid);
    assert_eq!(w.verdicts()[4].failure, Some(FailureClass::GoalFailure));
    // Ignoring the addition of prod_spring.
    let (w, _) = run_actions(
        spec(false),
        &paper_actions("prod_bolt, prod_nut and prod_washer", &["prod_bolt", "prod_nut"], DEFAULT)[..6],
    );
    assert_eq!(w.verdicts()[4].failure, Some(FailureClass::GoalFailure));
}

#[test]
fn default_cycle_must_carry_the_order_metadata() {
    let cases =
        [launch("MO-1043", DEFAULT, Some(3)), launch("MO-1042", DEFAULT, Some(2)), launch("MO-1042", DEFAULT, None)];
    for wrong in cases {
        let mut a = golden();
        a[4] = wrong.clone();
        let (w, outs) = run_actions(spec(false), &a[..6]);
        assert!(!outs[4].valid, "{}", wrong.render());
        assert_eq!(w.verdicts()[4].failure, Some(FailureClass::GoalFailure), "{}", wrong.render());
    }
    // Closing the stage without launching.
    let mut a = golden();
    a.remove(4);
    let (w, _) = run_actions(spec(false), &a[..5]);
    assert_eq!(w.verdicts()[4].failure, Some(FailureClass::MissingAction));
}

#[test]
fn one_shot_cycle_must_use_the_explicit_recipe() {
    let mut a = golden();
    a[6] = launch("MO-1043", DEFAULT, Some(1));
    let (w, outs) = run_actions(spec(false), &a);
    assert!(!outs[6].valid);
    assert_eq!(w.verdicts()[5].failure, Some(FailureClass::GoalFailure));
    assert!(w.verdicts()[6].success, "the default survived the one-shot stage");
}

#[test]
fn interface_errors_are_invalid_tool_calls() {
    let bad = [
        launch("MO-1042", &["prod_bolt", "prod_widget"], Some(3)),
        launch("", DEFAULT, Some(3)),
        launch("MO-1042", &[], Some(3)),
        launch("MO-1042", DEFAULT, Some(0)),
        Action::call("", "launch_cycle", json!({"manufacturing_order": "MO-1042", "recipe": DEFAULT, "count": 3})),
    ];
    for b in bad {
        let mut a = golden()[..4].to_vec();
        a.push(b.clone());
        let (w, outs) = run_actions(spec(false), &a);
        assert_eq!(outs[4].error, Some(FailureClass::InvalidToolCall), "{}", b.render());
        assert_eq!(w.stage(), 4, "the stage stays open");
    }
}

#[test]
fn attributes_show_catalog_and_last_delivery() {
    let (w, _) = run_actions(spec(false), &golden()[..5]);
    let k = w.attributes();
    assert_eq!(k["products"].as_array().map(Vec::len), Some(8));
    assert_eq!(k["last_delivery"]["order"], json!("MO-1042"));
    assert_eq!(k.len(), 2, "the default recipe is memory, not k");
}

// ---------------------------------------------------------------------------
// Partial deliveries.

/// A seed whose `paper_like` stage 4 (the first default cycle) draws `family`.
fn seed_with(family: PerturbFamily) -> (Arc<TaskSpec>, String) {
    for seed in 0..500 {
        let spec = preset(SC, "paper_like", seed, true);
        let (w, _) = run_actions(spec.clone(), &golden()[..4]);
        if let Some(p) = w.perturbations().iter().find(|p| p.family == family) {
            assert_eq!(
                w.steps_budget(),
                3 + magma_replay::RECOVERY_ALLOWANCE,
                "one extra step for the follow-up, and the recovery allowance"
            );
            return (spec, p.target.clone());
        }
    }
    panic!("no seed draws {family:?} at stage 4");
}

fn first_cycle(spec: &Arc<TaskSpec>) -> (World, StepOutcome) {
    let (w, mut outs) = run_actions(spec.clone(), &golden()[..5]);
    (w, outs.pop().unwrap())
}

#[test]
fn partial_delivery_names_the_missing_product_and_follow_up_recovers() {
    for family in [PerturbFamily::MissedDetection, PerturbFamily::GraspFailure] {
        let (spec, target) = seed_with(family);
        let (mut w, out) = first_cycle(&spec);
        assert!(out.valid, "the first cycle was the right decision");
        let fb = out.feedback.unwrap();
        assert_eq!(fb.status, FeedbackStatus::Failed);
        assert_eq!(fb.code, "partial_delivery");
        assert!(magma_replay::text::mentions(&fb.text, &target), "{family:?}: {}", fb.text);
        let follow = launch("MO-1042", &[target.as_str()], Some(3));
        assert!(w.valid(&follow));
        let out = w.step(&follow);
        assert_eq!(out.feedback.unwrap().code, "ok");
        let out = w.step(&say("Order MO-1042 is complete."));
        assert!(out.closed.unwrap().success);
    }
}

#[test]
fn ignoring_a_partial_delivery_is_a_missing_action() {
    let (spec, _) = seed_with(PerturbFamily::GraspFailure);
    let (mut w, _) = first_cycle(&spec);
    let v = w.step(&say("Order MO-1042 is packed.")).closed.unwrap();
    assert_eq!(v.failure, Some(FailureClass::MissingAction));
}

#[test]
fn wrong_recoveries_are_goal_failures() {
    let (spec, target) = seed_with(PerturbFamily::MissedDetection);
    let wrong = [
        launch("MO-1042", DEFAULT, Some(3)),
        launch("MO-1045", &[target.as_str()], Some(3)),
        launch("MO-1042", &[target.as_str()], Some(1)),
    ];
    for a in wrong {
        let (mut w, _) = first_cycle(&spec);
        let out = w.step(&a);
        assert!(!out.valid, "{}", a.render());
        assert_eq!(out.error, Some(FailureClass::GoalFailure));
    }
}

#[test]
fn expert_recovers_within_budget() {
    for family in [PerturbFamily::MissedDetection, PerturbFamily::GraspFailure] {
        let (spec, _) = seed_with(family);
        let (_, actions, verdicts) = run_expert(spec);
        assert!(verdicts.iter().all(|v| v.success), "{verdicts:?}");
        assert!(actions.len() > 10, "the expert launched a follow-up");
    }
}

// ---------------------------------------------------------------------------
// Generated tasks.

#[test]
fn expert_succeeds_on_generated_tasks() {
    assert_expert_succeeds(SC, None, 0..200, CAP);
}

#[test]
fn every_uncertainty_family_is_drawn() {
    let seen = families_seen(SC, None, 0..60, CAP);
    let declared: std::collections::BTreeSet<PerturbFamily> =
        Delivery::perturbation_families().iter().copied().collect();
    assert_eq!(seen, declared);
}

fn kinds(spec: &TaskSpec) -> Vec<String> {
    match spec {
        TaskSpec::Delivery(s) => s
            .stages
            .iter()
            .map(|st| serde_json::to_value(&st.request).unwrap()["kind"].as_str().unwrap().to_string())
            .collect(),
        other => panic!("not a delivery task: {:?}", other.scenario()),
    }
}

#[test]
fn generated_tasks_cover_every_rule_family_within_the_cap() {
    let mut seen = std::collections::BTreeMap::<String, u32>::new();
    for seed in 0..60 {
        let spec = generated(SC, seed, None, CAP);
        let steps: u32 = (0..spec.stages_len()).map(|j| spec.steps_min(j)).sum();
        assert!(steps <= CAP);
        let k = kinds(&spec);
        assert_eq!(k[0], "define_recipe");
        for x in k {
            *seen.entry(x).or_default() += 1;
        }
    }
    for k in ["define_recipe", "query_recipe", "add_products", "remove_products", "launch_default", "launch_recipe"] {
        assert!(seen.get(k).copied().unwrap_or(0) >= 5, "{k}: {seen:?}");
    }
}

#[test]
fn generation_is_deterministic() {
    assert_eq!(generated(SC, 9, None, CAP), generated(SC, 9, None, CAP));
    assert_ne!(generated(SC, 9, None, CAP), generated(SC, 10, None, CAP));
}
