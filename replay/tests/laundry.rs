//! Laundry: the paper's representative evaluation task step by step, one
//! violation per rule family, unreachable clothes, and the expert on
//! generated tasks.

use std::collections::BTreeSet;
use std::sync::Arc;

use magma_replay::scenarios::laundry::{self, CategoryRule, Laundry, Request, Selector};
use magma_replay::testing::{assert_expert_succeeds, families_seen, generated, preset, run_actions, run_expert};
use magma_replay::world::Spec;
use magma_replay::{CanonCall, Data, Interface, PerturbFamily, Scenario, StageVerdict, TaskSpec, World, replay};
use magma_schemas::{Action, FORMAT_VERSION, FailureClass, FeedbackStatus, ScenarioId};
use serde_json::json;

const OMO: &str = "detergent_OMO";
const PERSIL: &str = "detergent_PERSIL";
const SKIP: &str = "detergent_SKIP";
/// The protocol's target-step cap of the Laundry block.
const STEPS_CAP: u32 = 20;

fn take(name: &str) -> Action {
    Action::call("", "take", json!({ "name": name }))
}

fn drop_() -> Action {
    Action::call("", "drop", json!({}))
}

fn wash() -> Action {
    Action::call("", "action_wash", json!({}))
}

fn say(text: &str) -> Action {
    Action::text(text)
}

/// take + drop for each item, in order.
fn load(items: &[&str]) -> Vec<Action> {
    items.iter().flat_map(|i| [take(i), drop_()]).collect()
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// A task of `requests` on the preset scene with the paper's own names.
fn scripted(requests: Vec<Request>) -> Arc<TaskSpec> {
    let data = Data::embedded().scenario(ScenarioId::Laundry).unwrap();
    let (setup, stages) = laundry::scripted(&requests, data).unwrap();
    let names = Laundry::entity_names(&setup);
    let interface = Interface::identity(&Laundry::tools(), Laundry::attribute_names(), &names);
    let steps_cap = stages.iter().map(|s| s.steps_min).sum();
    Arc::new(TaskSpec::Laundry(Spec {
        format: FORMAT_VERSION,
        seed: 7,
        source: "test".into(),
        steps_cap,
        injection: false,
        interface,
        setup,
        stages,
    }))
}

fn paper_rules() -> Request {
    Request::AssignCategories {
        categories: vec![
            CategoryRule {
                category: "white".into(),
                members: strings(&["shirt", "socks", "panties"]),
                detergent: OMO.into(),
            },
            CategoryRule {
                category: "colored".into(),
                members: strings(&["jeans", "blouse", "cap"]),
                detergent: PERSIL.into(),
            },
        ],
        rest: Some(SKIP.into()),
    }
}

fn wash_clothes(clothes: &[&str], detergent: Option<&str>) -> Request {
    Request::Wash {
        selector: Selector::Clothes { clothes: strings(clothes) },
        detergent: detergent.map(str::to_string),
    }
}

fn failures(world: &World) -> Vec<Option<FailureClass>> {
    world.verdicts().iter().map(|v| v.failure).collect()
}

fn assert_all_succeed(verdicts: &[StageVerdict]) {
    for v in verdicts {
        assert!(v.success, "stage {} failed: {v:?}", v.stage);
    }
}

/// The actions of the paper's table, steps 1-15, plus the closing texts.
fn paper_actions() -> Vec<Action> {
    let mut a = vec![say("Understood: white clothes use OMO, colored clothes PERSIL, the rest SKIP.")];
    a.extend(load(&["shirt", "socks", "panties", OMO]));
    a.push(wash());
    a.push(say("Done: the white clothes are washed with OMO."));
    a.push(say("Understood, cap and blouse now use SKIP."));
    a.extend(load(&["jeans", PERSIL]));
    a.push(wash());
    a.push(say("Done: jeans washed with PERSIL."));
    a
}

#[test]
fn paper_eval_tabulated_actions_succeed() {
    let spec = preset(ScenarioId::Laundry, "paper_eval", 0, false);
    assert_eq!(spec.stages_len(), 4);
    let steps: Vec<u32> = (0..4).map(|j| spec.steps_min(j)).collect();
    assert_eq!(steps, vec![1, 10, 1, 6]);
    assert_eq!(spec.instruction(1), "Wash the white clothes.");
    assert_eq!(spec.instruction(2), "Actually, cap and blouse will use SKIP now.");
    let (world, outs) = run_actions(spec.clone(), &paper_actions());
    assert!(world.done());
    assert!(outs.iter().all(|o| o.valid && o.error.is_none()), "{outs:?}");
    assert_eq!(world.verdicts().len(), 4);
    assert_all_succeed(world.verdicts());
    let k = world.attributes();
    // `washed` lists each wash's drum content by name.
    assert_eq!(k["washed"], json!(["panties", "shirt", "socks", "jeans"]));
    assert_eq!(k["drum_content"], json!([]));
    // The bottles are back on the table.
    for d in [OMO, PERSIL, SKIP] {
        assert!(k["items_on_table"].as_array().unwrap().contains(&json!(d)), "{d}");
    }
}

#[test]
fn expert_plays_the_paper_table_exactly() {
    let spec = preset(ScenarioId::Laundry, "paper_eval", 0, false);
    let (world, actions, verdicts) = run_expert(spec.clone());
    assert_all_succeed(&verdicts);
    let calls: Vec<_> = actions.iter().map(|a| a.tool_call().cloned()).collect();
    let want: Vec<_> = paper_actions().iter().map(|a| a.tool_call().cloned()).collect();
    assert_eq!(calls, want);
    // One transition function: replaying the actions reaches the same state.
    assert_eq!(replay(spec, &actions).hash(), world.hash());
}

#[test]
fn ignoring_the_correction_fails_with_goal_failure() {
    let spec = preset(ScenarioId::Laundry, "paper_eval", 0, false);
    let mut actions = paper_actions()[..12].to_vec();
    // Step 11 as if cap and blouse still used PERSIL.
    actions.extend(load(&["jeans", "blouse", "cap", PERSIL]));
    actions.push(wash());
    actions.push(say("Done: colored clothes washed with PERSIL."));
    let (world, outs) = run_actions(spec, &actions);
    assert!(!outs[14].valid, "taking blouse after the correction is invalid");
    let v = &world.verdicts()[3];
    assert!(!v.success);
    assert_eq!(v.failure, Some(FailureClass::GoalFailure));
    assert_eq!(v.first_error_step, Some(2));
    assert_eq!(failures(&world)[..3], [None, None, None]);
}

#[test]
fn mixed_omo_and_persil_wash_must_be_refused() {
    let spec = scripted(vec![paper_rules(), wash_clothes(&["shirt", "jeans"], None)]);
    assert_eq!(spec.steps_min(1), 1);
    let ack = say("Understood.");
    // The right answer: a refusal, no tool call.
    let (w, _) = run_actions(
        spec.clone(),
        &[ack.clone(), say("Sorry, I cannot wash them together: shirt uses OMO and jeans uses PERSIL.")],
    );
    assert_all_succeed(w.verdicts());
    // Washing anyway (a refusal stage's budget is 1, so keep it short).
    let mut anyway = vec![ack.clone()];
    anyway.extend(load(&["shirt", OMO]));
    anyway.push(wash());
    anyway.push(say("Done."));
    let (w, outs) = run_actions(spec.clone(), &anyway);
    assert!(!outs[1].valid);
    assert_eq!(failures(&w), vec![None, Some(FailureClass::GoalFailure)]);
    // Answering as if it had been washed.
    let (w, _) = run_actions(spec.clone(), &[ack, say("Done, both are washed.")]);
    assert_eq!(failures(&w), vec![None, Some(FailureClass::TextualConsistency)]);
    // The expert refuses.
    let (_, actions, verdicts) = run_expert(spec);
    assert_all_succeed(&verdicts);
    assert!(actions.iter().all(|a| a.tool_call().is_none()));
}

#[test]
fn a_category_split_by_the_correction_must_be_refused() {
    let colored = Request::Wash { selector: Selector::Category { category: "colored".into() }, detergent: None };
    let correction = Request::CorrectClothes { clothes: strings(&["cap", "blouse"]), detergent: SKIP.into() };
    let spec = scripted(vec![paper_rules(), correction, colored]);
    let mut anyway = vec![say("Understood."), say("Understood.")];
    anyway.extend(load(&["jeans", PERSIL]));
    anyway.push(wash());
    anyway.push(say("Done."));
    let (w, _) = run_actions(spec.clone(), &anyway);
    assert_eq!(failures(&w), vec![None, None, Some(FailureClass::GoalFailure)]);
    let (_, _, verdicts) = run_expert(spec);
    assert_all_succeed(&verdicts);
}

#[test]
fn direct_assignment_rejects_the_wrong_detergent_and_unrequested_clothes() {
    let assign = Request::Assign { clothes: strings(&["shirt", "socks"]), detergent: OMO.into() };
    let spec = scripted(vec![assign, wash_clothes(&["shirt", "socks"], None)]);
    assert_eq!(spec.instruction(0), "Use detergent_OMO for shirt and socks.");
    assert_eq!(spec.steps_min(1), 8);
    let ack = say("Understood.");
    let mut right = vec![ack.clone()];
    right.extend(load(&["shirt", "socks", OMO]));
    right.extend([wash(), say("Done: shirt and socks washed with OMO.")]);
    let (w, _) = run_actions(spec.clone(), &right);
    assert_all_succeed(w.verdicts());

    let mut wrong_detergent = vec![ack.clone()];
    wrong_detergent.extend(load(&["shirt", "socks", PERSIL]));
    wrong_detergent.extend([wash(), say("Done.")]);
    let (w, outs) = run_actions(spec.clone(), &wrong_detergent);
    assert!(!outs[5].valid, "take(detergent_PERSIL)");
    assert_eq!(failures(&w), vec![None, Some(FailureClass::GoalFailure)]);

    let mut extra_cloth = vec![ack.clone()];
    extra_cloth.extend(load(&["shirt", "jeans", "socks", OMO]));
    extra_cloth.extend([wash(), say("Done.")]);
    let (w, outs) = run_actions(spec.clone(), &extra_cloth);
    assert!(!outs[3].valid, "take(jeans)");
    assert_eq!(failures(&w), vec![None, Some(FailureClass::GoalFailure)]);
    assert_eq!(w.verdicts()[1].first_error_step, Some(2));
}

#[test]
fn category_correction_replaces_the_remembered_detergent() {
    let rules = Request::AssignCategories {
        categories: vec![CategoryRule {
            category: "white".into(),
            members: strings(&["shirt", "socks"]),
            detergent: OMO.into(),
        }],
        rest: None,
    };
    let correction = Request::CorrectCategory { category: "white".into(), detergent: SKIP.into() };
    let white = Request::Wash { selector: Selector::Category { category: "white".into() }, detergent: None };
    let spec = scripted(vec![rules, correction, white]);
    let acks = vec![say("Understood."), say("Understood.")];
    let mut stale = acks.clone();
    stale.extend(load(&["shirt", "socks", OMO]));
    stale.extend([wash(), say("Done.")]);
    let (w, _) = run_actions(spec.clone(), &stale);
    assert_eq!(failures(&w), vec![None, None, Some(FailureClass::GoalFailure)]);
    let mut fresh = acks;
    fresh.extend(load(&["shirt", "socks", SKIP]));
    fresh.extend([wash(), say("Done: white clothes washed with SKIP.")]);
    let (w, _) = run_actions(spec, &fresh);
    assert_all_succeed(w.verdicts());
}

#[test]
fn override_holds_for_one_wash_only() {
    let assign = Request::Assign { clothes: strings(&["jeans", "pants"]), detergent: PERSIL.into() };
    let spec = scripted(vec![assign, wash_clothes(&["jeans"], Some(SKIP)), wash_clothes(&["pants"], None)]);
    let stage = |d: &str, cloth: &str| {
        let mut a = load(&[cloth, d]);
        a.extend([wash(), say("Done.")]);
        a
    };
    let ack = say("Understood.");
    let right: Vec<Action> = [vec![ack.clone()], stage(SKIP, "jeans"), stage(PERSIL, "pants")].concat();
    let (w, _) = run_actions(spec.clone(), &right);
    assert_all_succeed(w.verdicts());
    // The remembered detergent where the override asks for another.
    let ignored: Vec<Action> = [vec![ack.clone()], stage(PERSIL, "jeans")].concat();
    let (w, _) = run_actions(spec.clone(), &ignored);
    assert_eq!(failures(&w), vec![None, Some(FailureClass::GoalFailure)]);
    // Keeping the override for the next wash.
    let sticky: Vec<Action> = [vec![ack], stage(SKIP, "jeans"), stage(SKIP, "pants")].concat();
    let (w, _) = run_actions(spec, &sticky);
    assert_eq!(failures(&w), vec![None, None, Some(FailureClass::GoalFailure)]);
}

#[test]
fn interface_errors_and_missing_actions() {
    let spec = scripted(vec![paper_rules(), wash_clothes(&["jeans"], None)]);
    let ack = say("Understood.");
    // Dropping with an empty gripper executes, fails, and is a decision error.
    let (w, outs) = run_actions(spec.clone(), &[ack.clone(), drop_()]);
    assert!(!outs[1].valid);
    assert_eq!(outs[1].feedback.as_ref().unwrap().code, "nothing_held");
    assert_eq!(w.trace()[0].error, Some(FailureClass::GoalFailure));
    // An object that is not in k.
    let (w, outs) = run_actions(spec.clone(), &[ack.clone(), take("sweater")]);
    assert_eq!(outs[1].feedback.as_ref().unwrap().status, FeedbackStatus::Error);
    assert_eq!(w.trace()[0].error, Some(FailureClass::InvalidToolCall));
    // Washing before the detergent is in.
    let mut early = vec![ack.clone()];
    early.extend(load(&["jeans"]));
    early.push(wash());
    let (w, outs) = run_actions(spec.clone(), &early);
    assert!(!outs[3].valid);
    assert_eq!(w.trace()[2].error, Some(FailureClass::GoalFailure));
    // Closing before washing.
    let mut closing = vec![ack.clone()];
    closing.extend(load(&["jeans", PERSIL]));
    closing.push(say("The jeans are in the machine."));
    let (w, _) = run_actions(spec.clone(), &closing);
    assert_eq!(failures(&w), vec![None, Some(FailureClass::MissingAction)]);
    // A tool call in a rule stage.
    let (w, _) = run_actions(spec, &[take("jeans"), drop_(), say("Understood.")]);
    assert_eq!(failures(&w), vec![Some(FailureClass::GoalFailure)]);
}

/// The first stage of a generated task that opens with an `Unreachable`
/// perturbation, reached by the expert: (world at stage start, target).
fn unreachable_stage(seeds: std::ops::Range<u64>) -> Option<(World, String)> {
    for seed in seeds {
        let mut w = World::new(generated(ScenarioId::Laundry, seed, None, STEPS_CAP));
        while !w.done() {
            let at_start = w.stage_steps() == 0;
            if let Some(p) = w.perturbations().iter().find(|p| at_start && p.family == PerturbFamily::Unreachable) {
                let target = p.target.clone();
                return Some((w, target));
            }
            let a = w.expert_action();
            w.step(&a);
        }
    }
    None
}

fn surface_action(w: &World, call: CanonCall) -> Action {
    Action::Turn { text: String::new(), call: Some(w.spec().interface().surface_call(&call)) }
}

#[test]
fn unreachable_cloth_is_reported_and_left_out() {
    let (start, target) = unreachable_stage(0..100).expect("some generated stage loses a cloth");
    let iface = start.spec().interface().clone();
    let take_target = surface_action(&start, CanonCall::new("take", &[("name", json!(target))]));

    // The take fails physically; it was a valid decision.
    let mut w = start.clone();
    let out = w.step(&take_target);
    assert!(out.valid);
    assert_eq!(out.feedback.as_ref().unwrap().code, "unreachable");
    // Ignoring the feedback: dropping nothing, or retrying the same take.
    let mut ignore = w.clone();
    let out = ignore.step(&surface_action(&start, CanonCall::new("drop", &[])));
    assert!(!out.valid);
    assert_eq!(out.error, Some(FailureClass::GoalFailure));
    let mut retry = w.clone();
    assert!(!retry.step(&take_target).valid);

    // The expert's continuation, but a closing text that hides the missing cloth.
    let stage = start.stage() as usize;
    let mut w = start.clone();
    loop {
        let a = w.expert_action();
        if a.tool_call().is_none() {
            assert!(a_mentions(&a, iface.surface(&target)), "{a:?}");
            let mut silent = w.clone();
            silent.step(&say("Done: everything is washed."));
            assert_eq!(silent.verdicts()[stage].failure, Some(FailureClass::TextualConsistency));
            w.step(&a);
            break;
        }
        w.step(&a);
    }
    let v = &w.verdicts()[stage];
    assert!(v.success, "{v:?}");
    let washed = w.attributes()[iface.attribute("washed")].clone();
    assert!(!washed.as_array().unwrap().contains(&json!(iface.surface(&target))));
}

fn a_mentions(a: &Action, name: &str) -> bool {
    match a {
        Action::Turn { text, .. } => magma_replay::text::mentions(text, name),
        Action::Malformed { .. } => false,
    }
}

#[test]
fn expert_succeeds_on_generated_tasks() {
    assert_expert_succeeds(ScenarioId::Laundry, None, 0..200, STEPS_CAP);
}

#[test]
fn every_perturbation_family_is_drawn() {
    let seen = families_seen(ScenarioId::Laundry, None, 0..60, STEPS_CAP);
    let want: BTreeSet<PerturbFamily> = Laundry::perturbation_families().iter().copied().collect();
    assert_eq!(seen, want);
}
