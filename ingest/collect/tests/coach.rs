//! The oracle coach on constructed failures: it blames the placement that
//! ignored a failed grasp and proposes another grasp; an invalid argument
//! name gets a correction at the flagged step; configured fallibility blames
//! other steps and proposes useless calls, but never mis-localizes an
//! interface-level failure; every consultation is two logged model calls.

use std::sync::Arc;

use magma_collect::collect::{NodeRef, TaskRun};
use magma_collect::consult::consult;
use magma_collect::plan::PlannedTask;
use magma_lake::batch::VecSink;
use magma_lake::record::Recorder;
use magma_models::coach::{Coach, FailedStage, ORACLE_MODEL, OracleCoach, StageStep};
use magma_models::models::parse_policy;
use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_replay::{Data, PerturbFamily, TaskSpec};
use magma_schemas::events::{CandidateKind, Event, Origin, Role};
use magma_schemas::{Action, FailureClass, ScenarioId};
use serde_json::json;

type Played = Vec<(NodeRef, Action, StepOutcome, NodeRef)>;

fn planned(scenario: ScenarioId) -> PlannedTask {
    PlannedTask { index: 0, block: scenario.name().into(), scenario, variant: None, preset: None, steps_cap: 20 }
}

fn preset(scenario: ScenarioId, name: &str, seed: u64) -> Arc<TaskSpec> {
    Arc::new(TaskSpec::preset(scenario, name, seed, true, Data::embedded()).unwrap().unwrap())
}

/// Plays `actions` of the stage active at `node`; stops when the stage closes.
fn play(tr: &mut TaskRun<'_, '_>, mut node: NodeRef, actions: &[Action]) -> Played {
    let mut out = Vec::new();
    for a in actions {
        let (child, o) = tr.step(&node, &magma_schemas::chat::render_raw(a), a, Origin::PolicySample, None).unwrap();
        let closed = o.closed.is_some();
        out.push((node, a.clone(), o, child.clone()));
        node = child;
        if closed {
            break;
        }
    }
    out
}

fn failed<'a>(tools: &'a [magma_schemas::ToolSpec], played: &'a Played, verdict: &'a StageVerdict) -> FailedStage<'a> {
    FailedStage {
        tools,
        steps: played.iter().map(|(p, a, o, c)| StageStep { parent: p, action: a, outcome: o, child: c }).collect(),
        verdict,
        rates: Default::default(),
    }
}

fn call_name(a: &Action) -> Option<&str> {
    a.tool_call().map(|c| c.name.as_str())
}

/// A Color Sorting task whose store stage fails the first grasp the expert
/// makes, played as: get state, take (fails), put (ignores the failure),
/// then closing text. Returns the stage's steps (stage start first).
fn failed_grasp_then_put(sink: &mut VecSink) -> (Played, Vec<magma_schemas::ToolSpec>) {
    let policy = parse_policy("noisy-oracle:small").unwrap();
    for seed in 0..400 {
        let spec = preset(ScenarioId::ColorSorting, "paper_eval", seed);
        let mut rec = Recorder::new("t", 0, sink);
        let mut tr = TaskRun::new(&mut rec, spec, 7, policy.as_ref());
        let root = tr.start(&planned(ScenarioId::ColorSorting)).unwrap();
        let ack = root.world.expert_action();
        let store = play(&mut tr, root, &[ack]).pop().unwrap().3;
        assert_eq!(store.world.stage(), 1);
        let get = store.world.expert_action();
        let after_get = play(&mut tr, store.clone(), std::slice::from_ref(&get)).pop().unwrap().3;
        let take = after_get.world.expert_action();
        let Some(cube) = take.tool_call().and_then(|c| c.arguments["name"].as_str()).map(str::to_string) else {
            continue;
        };
        let fails =
            store.world.perturbations().iter().any(|p| p.family == PerturbFamily::GraspFailure && p.target == cube);
        if !fails {
            continue;
        }
        let color = cube.split('_').next().unwrap().to_string();
        let put = Action::call("", "put_to_box", json!({ "color": color }));
        let done = Action::text("Done.");
        let played = play(&mut tr, store, &[get, take, put, done]);
        // Skip stages whose missing-feedback perturbation hides the put's report.
        if played[2].2.feedback.as_ref().is_none_or(|f| f.code != "nothing_held") {
            continue;
        }
        assert_eq!(played[1].2.feedback.as_ref().unwrap().code, "grasp_failed", "seed {seed}");
        assert!(played[1].2.valid, "the grasp decision was right");
        assert!(!played[2].2.valid, "placing after the failed grasp is the decision error");
        let tools = tr.tools.clone();
        return (played, tools);
    }
    panic!("no paper_eval seed below 400 fails the expert's first grasp");
}

#[test]
fn the_coach_blames_the_put_that_ignored_a_failed_grasp_and_proposes_another_grasp() {
    let mut sink = VecSink::default();
    let (played, tools) = failed_grasp_then_put(&mut sink);
    let verdict = played.last().unwrap().2.closed.clone().unwrap();
    assert!(!verdict.success);
    assert_eq!(verdict.failure, Some(FailureClass::GoalFailure));
    let stage = failed(&tools, &played, &verdict);
    let coach = OracleCoach::infallible();
    let d = coach.diagnose(&stage, 1);
    assert_eq!(d.failure_class, Some(FailureClass::GoalFailure));
    assert_eq!(d.step, 2, "the put after the failed take is the faulty decision: {d:?}");
    assert!(d.diagnosis.contains("ignored"), "{}", d.diagnosis);
    let props = coach.propose(&stage, &d, 1);
    assert_eq!(props[0].kind, CandidateKind::Correction);
    assert_eq!(call_name(&props[0].action), Some("take_object_per_id"), "a grasp retry: {:?}", props[0]);
    // The correction is valid where it is executed: the parent of the put.
    assert!(played[2].0.world.valid(&props[0].action));
    // The put ran and failed (empty gripper): a recovery reacts after it,
    // with another grasp from the state the put left.
    assert_eq!(props.len(), 2, "a correction and a recovery: {props:?}");
    assert_eq!(props[1].kind, CandidateKind::Recovery);
    assert_eq!(call_name(&props[1].action), Some("take_object_per_id"), "{:?}", props[1]);
    assert!(played[2].3.world.valid(&props[1].action));
}

#[test]
fn blaming_the_failed_grasp_itself_yields_a_recovery_after_it() {
    let mut sink = VecSink::default();
    let (played, tools) = failed_grasp_then_put(&mut sink);
    let verdict = played.last().unwrap().2.closed.clone().unwrap();
    let stage = failed(&tools, &played, &verdict);
    let coach = OracleCoach { p_wrong_step: 1.0, p_useless: 0.0 };
    let mut blamed = std::collections::BTreeSet::new();
    for seed in 0..64 {
        let d = coach.diagnose(&stage, seed);
        assert_ne!(d.step, 2, "p_wrong_step = 1 always blames another step");
        blamed.insert(d.step);
        if d.step == 1 {
            let props = coach.propose(&stage, &d, seed);
            let rec =
                props.iter().find(|p| p.kind == CandidateKind::Recovery).expect("a recovery after the failed grasp");
            assert_eq!(call_name(&rec.action), Some("take_object_per_id"));
            assert!(played[1].3.world.valid(&rec.action), "the recovery is valid after the failed grasp");
        }
    }
    assert!(blamed.contains(&1) && blamed.contains(&0), "wrong steps are drawn over the stage: {blamed:?}");
}

#[test]
fn useless_proposals_are_schema_valid_calls_not_the_experts() {
    let mut sink = VecSink::default();
    let (played, tools) = failed_grasp_then_put(&mut sink);
    let verdict = played.last().unwrap().2.closed.clone().unwrap();
    let stage = failed(&tools, &played, &verdict);
    let d = OracleCoach::infallible().diagnose(&stage, 0);
    let expert = played[2].0.world.expert_action();
    let coach = OracleCoach { p_wrong_step: 0.0, p_useless: 1.0 };
    let mut differs = 0;
    for seed in 0..16 {
        let p = coach.propose(&stage, &d, seed).remove(0);
        let c = p.action.tool_call().expect("a call");
        assert!(tools.iter().any(|t| t.name == c.name), "{c:?} is not one of the tools");
        differs += usize::from(p.action != expert);
    }
    assert!(differs > 8, "useless proposals are mostly not the expert's action ({differs}/16)");
}

#[test]
fn an_invalid_argument_name_gets_a_correction_at_that_step() {
    let mut sink = VecSink::default();
    let policy = parse_policy("noisy-oracle:small").unwrap();
    let spec = preset(ScenarioId::PressButton, "even_first", 0);
    let mut rec = Recorder::new("t", 0, &mut sink);
    let mut tr = TaskRun::new(&mut rec, spec, 7, policy.as_ref());
    let root = tr.start(&planned(ScenarioId::PressButton)).unwrap();
    let ack = root.world.expert_action();
    let press = play(&mut tr, root, &[ack]).pop().unwrap().3;
    let bad = Action::call("", "press_button", json!({ "button": "b2" }));
    let played =
        play(&mut tr, press, &[Action::call("", "press_button", json!({ "id": "b2" })), bad, Action::text("Done.")]);
    assert_eq!(played[1].2.error, Some(FailureClass::InvalidToolCall));
    let verdict = played.last().unwrap().2.closed.clone().unwrap();
    assert_eq!(verdict.failure, Some(FailureClass::InvalidToolCall));
    let tools = tr.tools.clone();
    let stage = failed(&tools, &played, &verdict);
    // Interface-level: the flagged step, even for a coach that always errs.
    for coach in [OracleCoach::infallible(), OracleCoach { p_wrong_step: 1.0, p_useless: 0.0 }] {
        for seed in 0..8 {
            let d = coach.diagnose(&stage, seed);
            assert_eq!(d.step, 1, "{d:?}");
            assert_eq!(d.failure_class, Some(FailureClass::InvalidToolCall));
            let props = coach.propose(&stage, &d, seed);
            assert_eq!(props.len(), 1);
            assert_eq!(props[0].kind, CandidateKind::Correction);
            assert_eq!(
                props[0].action,
                Action::call("", "press_button", json!({ "id": "b4" })),
                "the next even button"
            );
        }
    }
}

#[test]
fn a_consultation_is_two_logged_model_calls() {
    let mut sink = VecSink::default();
    let (played, tools) = failed_grasp_then_put(&mut sink);
    let verdict = played.last().unwrap().2.closed.clone().unwrap();
    let stage = failed(&tools, &played, &verdict);
    let before = sink.0.len();
    let policy = parse_policy("noisy-oracle:small").unwrap();
    let spec = played[0].0.world.spec().clone();
    let coached = {
        let mut rec = Recorder::new("t", 0, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, 7, policy.as_ref());
        consult(&mut tr, &OracleCoach::infallible(), &stage).unwrap()
    };
    let calls: Vec<_> = sink.0[before..]
        .iter()
        .filter_map(|(_, e)| match e {
            Event::ModelCall(m) => Some(m.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(calls.len(), 2);
    assert_eq!(calls[0].role, Role::CoachDiagnosis);
    assert_eq!(calls[1].role, Role::CoachCorrection);
    assert!(calls.iter().all(|c| c.model == ORACLE_MODEL));
    assert_eq!(calls[0].node, stage.leaf().id);
    assert_eq!(calls[1].node, played[2].0.id, "the correction call is about the parent of the faulty step");
    assert_eq!(calls[0].request["segment"].as_array().unwrap().len(), played.len());
    assert!(calls[0].request["privileged"].is_object());
    let parsed: serde_json::Value = serde_json::from_str(&calls[0].response).unwrap();
    assert_eq!(parsed["step"], 2);
    assert_eq!(parsed, calls[0].parsed.clone().unwrap());
    assert_eq!(calls[1].parsed.as_ref().unwrap()["candidates"][0]["kind"], "correction");
    assert_eq!(coached.calls, [calls[0].call, calls[1].call]);
}
