//! Helpers shared by the scenario tests and the property tests: drive a
//! world with the privileged expert or with a scripted list of actions.

use std::collections::BTreeSet;
use std::sync::Arc;

use magma_schemas::{Action, ScenarioId};

use crate::data::Data;
use crate::episode::{StageVerdict, StepOutcome};
use crate::perturb::PerturbFamily;
use crate::scenario::GenOptions;
use crate::world::{TaskSpec, World};

/// Hard bound on expert steps per task in tests.
pub const EXPERT_STEPS_MAX: usize = 2_000;

/// A generated task of `scenario` from `seed`.
pub fn generated(scenario: ScenarioId, seed: u64, variant: Option<&str>, steps_cap: u32) -> Arc<TaskSpec> {
    let opts = GenOptions { steps_cap, variant: variant.map(str::to_string) };
    Arc::new(
        TaskSpec::generate(scenario, seed, &opts, true, Data::embedded())
            .unwrap_or_else(|e| panic!("generate {scenario} seed {seed}: {e}")),
    )
}

/// A preset task with injection as given.
pub fn preset(scenario: ScenarioId, name: &str, seed: u64, injection: bool) -> Arc<TaskSpec> {
    Arc::new(
        TaskSpec::preset(scenario, name, seed, injection, Data::embedded())
            .unwrap_or_else(|| panic!("no preset {name} for {scenario}"))
            .unwrap_or_else(|e| panic!("preset {name}: {e}")),
    )
}

/// Runs the expert to the end of the task; returns the world, the actions
/// taken and every stage verdict.
pub fn run_expert(spec: Arc<TaskSpec>) -> (World, Vec<Action>, Vec<StageVerdict>) {
    let mut w = World::new(spec);
    let mut actions = Vec::new();
    while !w.done() {
        assert!(actions.len() < EXPERT_STEPS_MAX, "expert did not finish");
        let a = w.expert_action();
        w.step(&a);
        actions.push(a);
    }
    let v = w.verdicts().to_vec();
    (w, actions, v)
}

/// Steps `actions` from the start; returns every outcome.
pub fn run_actions(spec: Arc<TaskSpec>, actions: &[Action]) -> (World, Vec<StepOutcome>) {
    let mut w = World::new(spec);
    let outs = actions.iter().map(|a| w.step(a)).collect();
    (w, outs)
}

/// Asserts the expert completes every stage of every seeded task: a valid
/// continuation always remains under the drawn perturbations.
pub fn assert_expert_succeeds(
    scenario: ScenarioId,
    variant: Option<&str>,
    seeds: std::ops::Range<u64>,
    steps_cap: u32,
) {
    for seed in seeds {
        let spec = generated(scenario, seed, variant, steps_cap);
        let (_, _, verdicts) = run_expert(spec.clone());
        assert_eq!(verdicts.len(), spec.stages_len(), "seed {seed}");
        for v in verdicts {
            assert!(v.success, "{scenario} seed {seed} variant {variant:?}: stage {} failed: {v:?}", v.stage);
        }
    }
}

/// The perturbation families drawn at some stage start over `seeds`, when
/// the expert plays.
pub fn families_seen(
    scenario: ScenarioId,
    variant: Option<&str>,
    seeds: std::ops::Range<u64>,
    steps_cap: u32,
) -> BTreeSet<PerturbFamily> {
    let mut seen = BTreeSet::new();
    for seed in seeds {
        let mut w = World::new(generated(scenario, seed, variant, steps_cap));
        let mut n = 0;
        while !w.done() && n < EXPERT_STEPS_MAX {
            seen.extend(w.perturbations().iter().map(|p| p.family));
            let a = w.expert_action();
            w.step(&a);
            n += 1;
        }
    }
    seen
}
