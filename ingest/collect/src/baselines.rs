//! The baseline collectors of the paper's Appendix "Baseline
//! Implementations" that re-execute in the simulator without a coach.
//!
//! - `best-of-n` (Best-of-N Distillation): per stage, the policy runs from
//!   the stage-start node until the stage closes; when it fails, generation
//!   restarts from the beginning of that subgoal (the same stage-start node:
//!   a clone of its `World`, so the stage's fixed perturbations hold), "up
//!   to N times" with N = `BEST_OF_N` = 10 (Appendix "Best-of-N
//!   Distillation": "retry a failed subgoal up to N times"; §5: "capped at
//!   N = 10 retries"): the first attempt plus up to ten retries,
//!   `BEST_OF_N_ATTEMPTS` = 11 in all. The first action of every retry has origin
//!   `Retry`, and each retry samples with its own seed (derived from the
//!   node's policy seed and the attempt), so attempts differ. The task
//!   continues from the first successful attempt's leaf (the successful
//!   prefix is kept); when every attempt of a stage fails, the task stops
//!   there and its later subgoals are not received. Every attempt is a
//!   rollout from the stage-start node to its leaf.
//! - `expert` (Expert Rollout Distillation): with `B = 1`, one rollout per
//!   task, stopping at the first failed stage, like `rollout` (keeping only
//!   successful rollouts is a selection done later over the lake; the lake
//!   keeps everything); with `B > 1`, the `magma-gen` expansion control
//!   (release, relaxation, bounds) with the coach off.
//! - `no-coach` (the "No Coaching" ablation): in the paper its row equals
//!   "Best-of-N Distill." with the 4B rollout policy (Table 4 against
//!   Table 1), so it is `best-of-n` with the small policy: the same retries,
//!   no coach whatever `--coach` says (`run.json` records `coach = "none"`).
//!
//! - `recovery` (`magma eval`'s recovery suite): the expert plays the task
//!   stage by stage, and the policy plays each perturbed stage once from
//!   its start.
//!
//! The policy is `--policy` (`noisy-oracle:large` for `expert` and
//! the expert best-of-n variant, `noisy-oracle:small` for on-policy
//! best-of-n and `no-coach`).

use magma_replay::rng::derive_seed;
use magma_schemas::chat::render_raw;
use magma_schemas::events::{Origin, Role};
use serde_json::json;

use crate::collect::{Call, NodeRef, StageAttempts, TaskRun, collect_rollout, retry_stages};
use crate::error::Result;
use crate::magma_gen::{TreeReport, collect_magma_gen};
use crate::plan::PlannedTask;

/// N of Best-of-N: retries of a failed subgoal in `best-of-n` and `no-coach`.
pub const BEST_OF_N: u32 = 10;
/// Attempts per subgoal: the first plus up to `BEST_OF_N` retries.
pub const BEST_OF_N_ATTEMPTS: u32 = 1 + BEST_OF_N;

/// What `best-of-n` did for one task.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BestOfNReport {
    /// Per stage reached: (stage, attempts, whether one succeeded).
    pub stages: Vec<StageAttempts>,
    /// Attempts after the first, over all stages.
    pub retries: u64,
}

/// One attempt of a stage from `start`: the policy until the stage closes.
/// Returns the leaf and whether the stage succeeded; emits the rollout.
fn attempt(tr: &mut TaskRun<'_, '_>, start: &NodeRef, k: u32) -> Result<(NodeRef, bool)> {
    let retry = (k > 0).then(|| derive_seed(derive_seed(tr.run_seed, "policy", start.id), "retry", k as u64));
    let (leaf, verdict) = tr.play_stage(start, retry)?;
    Ok((leaf, verdict.success))
}

/// The `best-of-n` collector on one task.
pub fn collect_best_of_n(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask) -> Result<BestOfNReport> {
    let stages = retry_stages(tr, planned, BEST_OF_N_ATTEMPTS, attempt)?;
    let retries = stages.iter().map(|&(_, k, _)| (k - 1) as u64).sum();
    Ok(BestOfNReport { stages, retries })
}

/// The `expert` collector on one task: `B = 1` is one rollout; `B > 1` the
/// magma-gen tree without a coach.
pub fn collect_expert(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask, branching: u32) -> Result<TreeReport> {
    if branching <= 1 {
        collect_rollout(tr, planned)?;
        return Ok(TreeReport::default());
    }
    collect_magma_gen(tr, planned, branching, None)
}

/// The `model` of the expert's logged moves (role `expert`).
pub const EXPERT_MODEL: &str = "expert";

/// Logs one expert move as a model call (role `expert`).
fn expert_call(tr: &mut TaskRun<'_, '_>, node: &NodeRef) -> Result<(magma_schemas::Action, String, u64)> {
    let action = node.world.expert_action();
    let raw = render_raw(&action);
    let call = tr.log_call(Call {
        node: node.id,
        role: Role::Expert,
        model: EXPERT_MODEL.into(),
        messages: node.message_ids.clone(),
        request: json!({ "node": node.id, "prefix": "recovery suite" }),
        response: raw.clone(),
        parsed: Some(serde_json::to_value(&action).expect("an action serializes")),
        parse_error: None,
        exchange: None,
    })?;
    Ok((action, raw, call))
}

/// The recovery-suite collector: the expert plays the task stage by stage
/// (a spine without rollouts); at the start of each perturbed stage the
/// policy plays that stage from the same node, one rollout per item. The
/// task ends where the expert itself fails a stage.
pub fn collect_recovery(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask) -> Result<()> {
    let mut start = tr.start(planned)?;
    while !start.world.done() {
        if !start.world.perturbations().is_empty() {
            tr.play_stage(&start, None)?;
        }
        let mut node = start;
        let verdict = loop {
            let (action, raw, call) = expert_call(tr, &node)?;
            let (child, out) = tr.step(&node, &raw, &action, Origin::PolicySample, Some(call))?;
            node = child;
            if let Some(v) = out.closed {
                break v;
            }
        };
        if !verdict.success || node.world.done() {
            break;
        }
        tr.stage_started(&node)?;
        start = node;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use magma_replay::Data;
    use magma_schemas::ScenarioId;
    use magma_schemas::events::Event;

    use super::*;
    use magma_lake::batch::VecSink;
    use magma_lake::record::Recorder;
    use magma_models::coach::OracleCoach;
    use magma_models::policy::{NoisyOracle, Profile};

    /// A large profile that slips on a rule in every stage and makes no other error.
    fn always_slipping() -> NoisyOracle {
        let mut profile = Profile::large();
        for p in Profile::PROBABILITIES {
            profile.set(p, 0.0);
        }
        profile.p_rule_slip = 1.0;
        NoisyOracle { profile }
    }

    fn planned(index: u32) -> PlannedTask {
        PlannedTask {
            index,
            block: "press".into(),
            scenario: ScenarioId::PressButton,
            variant: None,
            preset: None,
            steps_cap: 20,
        }
    }

    #[test]
    fn retries_repeat_a_rule_slip_and_a_correction_gets_past_it() {
        let policy = always_slipping();
        let coach = OracleCoach::infallible();
        let mut checked = 0;
        for index in 0..12 {
            let t = planned(index);
            let spec = Arc::new(t.spec(0, true, Data::embedded()).expect("a task"));
            let mut sink = VecSink(Vec::new());
            let mut rec = Recorder::new("t", index, &mut sink);
            let mut tr = TaskRun::new(&mut rec, spec.clone(), 0, &policy);
            let report = collect_best_of_n(&mut tr, &t).expect("collects");
            let &(stage, attempts, ok) = report.stages.last().expect("a stage");
            if ok {
                continue;
            }
            // Every attempt failed, and each began with the same slipped move.
            assert_eq!(attempts, BEST_OF_N_ATTEMPTS);
            let start = sink.0.iter().find_map(|(_, e)| match e {
                Event::StageStarted(s) if s.stage == stage => Some(s.node),
                _ => None,
            });
            let firsts: Vec<_> = sink
                .0
                .iter()
                .filter_map(|(_, e)| match e {
                    Event::Transition(x) if Some(x.node) == start => Some(x.action.clone()),
                    _ => None,
                })
                .collect();
            assert_eq!(firsts.len(), BEST_OF_N_ATTEMPTS as usize, "task {index}");
            assert!(firsts.iter().all(|a| *a == firsts[0]), "task {index}: attempts differ: {firsts:?}");
            // magma-gen's coach corrects the slipped step: the stage is covered.
            let mut sink = VecSink(Vec::new());
            let mut rec = Recorder::new("t", index, &mut sink);
            let mut tr = TaskRun::new(&mut rec, spec, 0, &policy);
            let tree = collect_magma_gen(&mut tr, &t, 1, Some(&coach)).expect("collects");
            assert!(tree.stages_completed > stage, "task {index}: magma-gen did not pass stage {stage}: {tree:?}");
            checked += 1;
        }
        assert!(checked >= 3, "only {checked} tasks had a stage best-of-n could not pass");
    }
}
