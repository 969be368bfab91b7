//! `World::expert_with_rule_error`: the rule slips of each scenario (the
//! noisy oracle's persistent decision errors). Over generated tasks of every
//! task block, wherever a slip is offered: it passes the tool schema, it
//! differs from the expert's move, it is offered only at the first decision
//! of a stage that the rule governs, and taking it then letting the expert
//! finish fails the stage with a goal or textual failure (the rule is
//! really broken). Every kind a scenario lists must occur.

use std::collections::BTreeMap;
use std::sync::Arc;

use magma_replay::testing::{EXPERT_STEPS_MAX, generated};
use magma_replay::{RuleSlip, World, scenario_info};
use magma_schemas::{FailureClass, FeedbackStatus, ScenarioId};

/// Seeds searched per task block.
const SEEDS: std::ops::Range<u64> = 0..60;
/// Step cap of the generated tasks (long enough for several stages).
const STEPS_CAP: u32 = 40;

/// Takes `slip` in `w` and lets the expert close the stage; the verdict's
/// failure class, or `None` when the slipped call did not report success.
fn slip_then_expert(mut w: World, slip: RuleSlip, ctx: &str) -> Option<Option<FailureClass>> {
    let a = w.expert_with_rule_error(slip).expect("offered");
    assert_ne!(a, w.expert_action(), "{ctx}: the slip is the expert's move");
    let stage = w.stage();
    let out = w.step(&a);
    assert_ne!(out.error, Some(FailureClass::InvalidToolCall), "{ctx}: {a:?} fails the schema");
    assert_ne!(out.error, Some(FailureClass::FormatFailure), "{ctx}");
    // Once the slip has executed it is not offered again in the stage (a
    // slipped call that failed at execution, or whose report was lost, may
    // have changed nothing and may be offered again).
    let executed = out.feedback.as_ref().is_none_or(|f| f.status == FeedbackStatus::Ok);
    let mut verdict = out.closed;
    let mut n = 0;
    while verdict.is_none() {
        assert!(n < EXPERT_STEPS_MAX, "{ctx}: stage did not close");
        if executed {
            assert!(w.expert_with_rule_error(slip).is_none(), "{ctx}: {slip:?} offered twice in a stage");
        }
        let b = w.expert_action();
        verdict = w.step(&b).closed;
        n += 1;
    }
    let v = verdict.expect("closed");
    assert_eq!(v.stage, stage, "{ctx}");
    if !executed {
        // A slipped call whose execution failed (an unreachable pod, a
        // missed landing, maybe behind a lost report) may have left the
        // world as it was; the expert may recover.
        return None;
    }
    assert!(!v.success, "{ctx}: the stage succeeded after {a:?}");
    Some(v.failure)
}

/// How often each listed slip was offered (and checked) in `scenario`.
fn check_scenario(scenario: ScenarioId) -> BTreeMap<RuleSlip, usize> {
    let info = scenario_info(scenario);
    let slips = World::new(generated(scenario, 0, None, STEPS_CAP)).rule_slips();
    assert!(!slips.is_empty(), "{scenario} lists no rule slip");
    let mut seen: BTreeMap<RuleSlip, usize> = slips.iter().map(|s| (*s, 0)).collect();
    let mut blocks: Vec<Option<&str>> = vec![None];
    blocks.extend(info.variants.iter().map(|v| Some(*v)));
    for variant in blocks {
        for seed in SEEDS {
            let spec = Arc::new(generated(scenario, seed, variant, STEPS_CAP).with_identity_interface());
            let mut w = World::new(spec);
            let mut n = 0;
            while !w.done() && n < EXPERT_STEPS_MAX {
                for &slip in slips {
                    if w.expert_with_rule_error(slip).is_some() {
                        let ctx = format!("{scenario} {variant:?} seed {seed} stage {} {slip:?}", w.stage());
                        let Some(class) = slip_then_expert(w.clone(), slip, &ctx) else { continue };
                        assert!(
                            matches!(class, Some(FailureClass::GoalFailure | FailureClass::TextualConsistency)),
                            "{ctx}: stage failed with {class:?}"
                        );
                        *seen.get_mut(&slip).expect("listed") += 1;
                    }
                }
                let a = w.expert_action();
                w.step(&a);
                n += 1;
            }
        }
    }
    for (slip, k) in &seen {
        assert!(*k > 0, "{scenario}: {slip:?} never offered");
    }
    seen
}

#[test]
fn warehouse_sorting_slips_break_the_rules() {
    check_scenario(ScenarioId::WarehouseSorting);
}

#[test]
fn make_coffee_slips_break_the_rules() {
    check_scenario(ScenarioId::MakeCoffee);
}

#[test]
fn color_sorting_slips_break_the_rules() {
    check_scenario(ScenarioId::ColorSorting);
}

#[test]
fn laundry_slips_break_the_rules() {
    check_scenario(ScenarioId::Laundry);
}

#[test]
fn sorting_slips_break_the_rules() {
    check_scenario(ScenarioId::Sorting);
}

#[test]
fn delivery_slips_break_the_rules() {
    check_scenario(ScenarioId::Delivery);
}

#[test]
fn press_button_slips_break_the_rules() {
    check_scenario(ScenarioId::PressButton);
}
