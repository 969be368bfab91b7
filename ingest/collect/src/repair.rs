//! The correcting baselines of the paper's Appendix "Baseline
//! Implementations": they use the coach as a corrector but differ from
//! MAGMA-GEN in the context the corrector sees, in how the corrected step is
//! located, and in whether the correction is validated by re-execution.
//!
//! - `cleaner` (CLEANER-adapted): per stage, the policy runs from the
//!   stage-start node. At the first detectable error of an attempt (a step
//!   whose failure class is interface-level: format, invalid call, missing
//!   action, textual; decision errors that only the stage's end reveals are
//!   not detectable), the corrector immediately replaces the action at which
//!   the error became visible: it sees the executed prefix up to and
//!   including that step (no diagnosis call, one `coach_correction` call),
//!   its correction is executed from the same parent (origin `Replacement`)
//!   and the policy continues from there. The erroneous step stays in the
//!   tree as a dead-end child of that parent, in no rollout. One replacement
//!   per attempt (the first detectable error); if the stage still fails,
//!   generation relaunches from the stage start (origin `Retry`, own seeds,
//!   as `best-of-n`), at most `CLEANER_ATTEMPTS` attempts per subgoal,
//!   keeping the first successful attempt's prefix. Every replacement is an
//!   intervention whose one candidate is the executed correction (`child` =
//!   the replacement's node), `leaf` the node where the error became
//!   visible, `diagnosed_step` that step's index in the stage.
//! - `autotraj` (AutoTraj-adapted): one expert rollout per task (the
//!   `--policy`, `noisy-oracle:large` in the paper); when a stage fails, the
//!   coach repairs the completed failed trajectory once, post hoc, in one
//!   call (`Coach::repair`, role `coach_repair`): the diagnosed first faulty
//!   step `l` and "a complete corrected trajectory in one pass", the
//!   remainder of the stage from `l` on. Nothing is executed and the
//!   simulator is not restored: the repair is logged as an intervention whose
//!   one candidate is the remainder's first action, a correction at the
//!   parent of step `l` with no child (`leaf` the failed leaf,
//!   `diagnosed_step` = `l`), and each later action of the remainder as a
//!   `repair_step` event with the chat it would have been given, built by
//!   stepping the corrected actions through the coach's imagination of the
//!   state (`World::imagined`: nominal execution, no perturbation; so the
//!   imagined feedback always reports success, as an unvalidated repair
//!   assumes). The repaired trajectory, the failed one's prefix before `l`
//!   plus the remainder, becomes labels; the task stops at the failed stage.

use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_replay::rng::derive_seed;
use magma_schemas::chat::{render_raw, step_messages};
use magma_schemas::events::{Candidate, CandidateKind, Event, Intervention, Origin, RepairStep, Role};
use magma_schemas::{Action, FailureClass};
use serde_json::json;

use crate::collect::{NodeRef, StageAttempts, TaskRun, retry_stages};
use crate::consult::{consult_repair, log_call};
use crate::error::Result;
use crate::plan::PlannedTask;
use magma_models::coach::{Coach, Diagnosis, FailedStage, StageStep, correction_request, proposal_raw};

/// Attempts per subgoal in `cleaner` (the first plus up to nine relaunches),
/// each with at most one replacement.
pub const CLEANER_ATTEMPTS: u32 = 10;

/// One executed step, owned.
struct Step {
    parent: NodeRef,
    action: Action,
    outcome: StepOutcome,
    child: NodeRef,
}

fn stage_steps(steps: &[Step]) -> Vec<StageStep<'_>> {
    steps
        .iter()
        .map(|s| StageStep { parent: &s.parent, action: &s.action, outcome: &s.outcome, child: &s.child })
        .collect()
}

/// What `cleaner` did for one task.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CleanerReport {
    /// Per stage reached: (stage, attempts, whether one succeeded).
    pub stages: Vec<StageAttempts>,
    pub replacements: u64,
}

/// Whether the corrector can see this step's error as it happens.
fn detectable(outcome: &StepOutcome) -> bool {
    outcome.error.is_some_and(FailureClass::is_interface_level)
}

/// Replaces the last step of `steps` (the one whose error became visible)
/// by the coach's correction from its parent; logs the call and the
/// intervention. Returns the replacement's child and outcome, or `None`
/// when the coach proposed no usable correction (a served coach's answer
/// outside the tool schema is skipped; its call is logged all the same).
fn replace(
    tr: &mut TaskRun<'_, '_>,
    coach: &dyn Coach,
    steps: &[Step],
    report: &mut CleanerReport,
) -> Result<Option<(NodeRef, Action, StepOutcome)>> {
    let l = steps.len() - 1;
    let bad = &steps[l];
    let class = bad.outcome.error;
    // The corrector sees the prefix up to the error, not a closed stage: a
    // verdict of what is visible so far.
    let verdict = StageVerdict {
        stage: bad.parent.world.stage(),
        success: false,
        failure: class,
        steps: steps.len() as u32,
        steps_budget: bad.parent.world.steps_budget(),
        first_error_step: Some(l as u32),
        detail: format!("{} visible at step {l}", class.map_or("error", |c| c.name())),
    };
    let tools = tr.tools.clone();
    let stage = FailedStage { tools: &tools, steps: stage_steps(steps), verdict: &verdict, rates: tr.rates.clone() };
    let diagnosis = Diagnosis {
        failure_class: class,
        step: l as u32,
        diagnosis: format!(
            "{}: step {l} ({}) shows the error; it is replaced immediately.",
            class.map_or("error", |c| c.name()),
            bad.action.render()
        ),
    };
    let seed = derive_seed(tr.run_seed, "coach", bad.child.id);
    let model = coach.model();
    let request = correction_request(&model, &stage, &diagnosis);
    let (proposals, exchange) = coach.propose_logged(&stage, &diagnosis, seed);
    let proposal = proposals.into_iter().find(|p| p.kind == CandidateKind::Correction);
    let answer = json!({ "candidates": proposal.iter().collect::<Vec<_>>() });
    let call = log_call(tr, bad.parent.id, Role::CoachCorrection, &model, request, answer, exchange)?;
    let Some(proposal) = proposal else { return Ok(None) };
    let (child, outcome) =
        tr.step(&bad.parent, &proposal_raw(&proposal), &proposal.action, Origin::Replacement, Some(call))?;
    let id = tr.rec.next_intervention();
    tr.rec.emit(Event::Intervention(Intervention {
        run: tr.rec.run.clone(),
        task: tr.rec.task,
        intervention: id,
        leaf: bad.child.id,
        stage: verdict.stage,
        failure_class: class,
        diagnosed_step: l as u32,
        diagnosis: diagnosis.diagnosis.clone(),
        candidates: vec![Candidate {
            kind: CandidateKind::Correction,
            node: bad.parent.id,
            action: proposal.action.clone(),
            child: Some(child.id),
        }],
        model_calls: vec![call],
    }))?;
    report.replacements += 1;
    Ok(Some((child, proposal.action, outcome)))
}

/// One `cleaner` attempt of a stage from `start`; emits its rollout.
fn cleaner_attempt(
    tr: &mut TaskRun<'_, '_>,
    coach: &dyn Coach,
    start: &NodeRef,
    k: u32,
    report: &mut CleanerReport,
) -> Result<(NodeRef, bool)> {
    let mut cur = start.clone();
    let mut steps: Vec<Step> = Vec::new();
    let mut replaced = false;
    loop {
        let first = cur.id == start.id && k > 0;
        let (sample, call) = if first {
            let seed = derive_seed(derive_seed(tr.run_seed, "policy", start.id), "retry", k as u64);
            tr.sample_seeded(&cur, 1, seed)?.remove(0)
        } else {
            tr.sample(&cur, 1)?.remove(0)
        };
        let origin = if first { Origin::Retry } else { Origin::PolicySample };
        let (child, outcome) = tr.step(&cur, &sample.raw, &sample.action, origin, Some(call))?;
        steps.push(Step { parent: cur.clone(), action: sample.action, outcome, child });
        if !replaced && detectable(&steps[steps.len() - 1].outcome) {
            replaced = true;
            if let Some((child, action, outcome)) = replace(tr, coach, &steps, report)? {
                let bad = steps.pop().expect("the replaced step");
                steps.push(Step { parent: bad.parent, action, outcome, child });
            }
        }
        let last = steps.last().expect("a step");
        if let Some(v) = last.outcome.closed.clone() {
            let edges: Vec<(u64, u64)> = steps.iter().map(|s| (s.parent.id, s.child.id)).collect();
            let leaf = last.child.clone();
            tr.rollout(start.id, &edges, leaf.id, &v)?;
            return Ok((leaf, v.success));
        }
        cur = last.child.clone();
    }
}

/// The `cleaner` collector on one task.
pub fn collect_cleaner(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask, coach: &dyn Coach) -> Result<CleanerReport> {
    let mut report = CleanerReport::default();
    report.stages =
        retry_stages(tr, planned, CLEANER_ATTEMPTS, |tr, start, k| cleaner_attempt(tr, coach, start, k, &mut report))?;
    Ok(report)
}

/// What `autotraj` did for one task.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AutotrajReport {
    pub stages_succeeded: u32,
    /// Post-hoc repairs (one per failed trajectory, so 0 or 1).
    pub repairs: u64,
    /// Actions of the corrected remainder (the candidate and the repair steps).
    pub repaired_steps: u64,
}

/// Logs the repair of the failed stage `steps` as an intervention (its
/// first action the one candidate, never executed) and one `repair_step`
/// per later action, each with the chat the coach's imagination of the
/// state gives it. Returns the number of actions logged.
fn log_repair(tr: &mut TaskRun<'_, '_>, coach: &dyn Coach, steps: &[Step], verdict: &StageVerdict) -> Result<u64> {
    let tools = tr.tools.clone();
    let stage = FailedStage { tools: &tools, steps: stage_steps(steps), verdict, rates: tr.rates.clone() };
    let (repair, call) = consult_repair(tr, coach, &stage)?;
    let l = (repair.diagnosis.step as usize).min(steps.len() - 1);
    let from = &steps[l].parent;
    let candidates: Vec<Candidate> = repair
        .actions
        .first()
        .map(|a| Candidate { kind: CandidateKind::Correction, node: from.id, action: a.clone(), child: None })
        .into_iter()
        .collect();
    let id = crate::consult::intervention(tr, &stage, &repair.diagnosis, &[call], candidates)?;
    let mut imagined = from.world.imagined();
    let mut prompt = Vec::new();
    let mut logged = 0;
    for (k, action) in repair.actions.iter().enumerate() {
        if imagined.done() || imagined.stage() != verdict.stage {
            break;
        }
        let raw = render_raw(action);
        if k > 0 {
            tr.rec.emit(Event::RepairStep(RepairStep {
                run: tr.rec.run.clone(),
                task: tr.rec.task,
                intervention: id,
                stage: verdict.stage,
                position: k as u32,
                node: from.id,
                prompt: prompt.clone(),
                raw: raw.clone(),
                action: action.clone(),
            }))?;
        }
        logged += 1;
        let outcome = imagined.step(action);
        let obs = imagined.observation_after(&outcome);
        prompt.extend(step_messages(action, &raw, from.depth + k as u32, &obs, outcome.closed.is_some()));
    }
    Ok(logged)
}

/// The `autotraj` collector on one task.
pub fn collect_autotraj(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask, coach: &dyn Coach) -> Result<AutotrajReport> {
    let mut report = AutotrajReport::default();
    let mut cur = tr.start(planned)?;
    let mut steps: Vec<Step> = Vec::new();
    while !cur.world.done() {
        let (sample, call) = tr.sample(&cur, 1)?.remove(0);
        let (child, outcome) = tr.step(&cur, &sample.raw, &sample.action, Origin::PolicySample, Some(call))?;
        steps.push(Step { parent: cur.clone(), action: sample.action, outcome, child: child.clone() });
        if let Some(v) = steps.last().and_then(|s| s.outcome.closed.clone()) {
            let edges: Vec<(u64, u64)> = steps.iter().map(|s| (s.parent.id, s.child.id)).collect();
            tr.rollout(steps[0].parent.id, &edges, child.id, &v)?;
            if !v.success {
                report.repaired_steps += log_repair(tr, coach, &steps, &v)?;
                report.repairs += 1;
                break;
            }
            report.stages_succeeded += 1;
            steps.clear();
            if !child.world.done() {
                tr.stage_started(&child)?;
            }
        }
        cur = child;
    }
    Ok(report)
}
