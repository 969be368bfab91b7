//! A coach consulted from a collection: the calls it makes logged as
//! model-call events of the task, and the consultation as an intervention
//! event with its candidates. The collector layer's side of the coach
//! (`coach` holds the trait and the oracle, which know nothing of tasks).

use magma_replay::rng::derive_seed;
use magma_schemas::events::{Candidate, Event, Intervention, Role};
use serde_json::{Value, json};

use crate::collect::{Call, TaskRun};
use crate::error::Result;
use magma_models::coach::{Coach, Diagnosis, FailedStage, Proposal, Repair, correction_request, diagnosis_request};
use magma_models::exchange::Exchange;

/// The diagnosis and candidates of one coach consultation, with the ids of
/// its two model calls.
#[derive(Clone, Debug, PartialEq)]
pub struct Coached {
    pub diagnosis: Diagnosis,
    pub proposals: Vec<Proposal>,
    /// `[coach_diagnosis, coach_correction]`.
    pub calls: [u64; 2],
}

impl Coached {
    /// The diagnosed step, clamped into the stage.
    pub fn step(&self, stage: &FailedStage<'_>) -> usize {
        (self.diagnosis.step as usize).min(stage.steps.len() - 1)
    }
}

/// Asks `coach` about a failed stage; logs both calls as model-call events.
/// The draws are seeded from (run seed, failed leaf).
pub fn consult(tr: &mut TaskRun<'_, '_>, coach: &dyn Coach, stage: &FailedStage<'_>) -> Result<Coached> {
    let leaf = stage.leaf().id;
    let seed = derive_seed(tr.run_seed, "coach", leaf);
    let model = coach.model();
    let request = diagnosis_request(&model, stage);
    let (diagnosis, exchange) = coach.diagnose_logged(stage, seed);
    let answer = serde_json::to_value(&diagnosis).expect("diagnosis serializes");
    let c0 = log_call(tr, leaf, Role::CoachDiagnosis, &model, request, answer, exchange)?;
    let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
    let request = correction_request(&model, stage, &diagnosis);
    let (proposals, exchange) = coach.propose_logged(stage, &diagnosis, seed);
    let answer = json!({ "candidates": proposals });
    let c1 = log_call(tr, stage.steps[l].parent.id, Role::CoachCorrection, &model, request, answer, exchange)?;
    Ok(Coached { diagnosis, proposals, calls: [c0, c1] })
}

/// Asks `coach` for AutoTraj's repair of a failed stage, one call, logged as
/// a `coach_repair` model call about the failed leaf; returns the repair
/// and the call's id. Seeded from (run seed, failed leaf), as `consult`.
pub fn consult_repair(tr: &mut TaskRun<'_, '_>, coach: &dyn Coach, stage: &FailedStage<'_>) -> Result<(Repair, u64)> {
    let leaf = stage.leaf().id;
    let seed = derive_seed(tr.run_seed, "coach", leaf);
    let model = coach.model();
    let mut request = diagnosis_request(&model, stage);
    request["prompt"] = json!("repair");
    let (repair, exchange) = coach.repair_logged(stage, seed);
    let answer = serde_json::to_value(&repair).expect("a repair serializes");
    let call = log_call(tr, leaf, Role::CoachRepair, &model, request, answer, exchange)?;
    Ok((repair, call))
}

/// Logs one coach model call about `node`; returns its id.
pub fn log_call(
    tr: &mut TaskRun<'_, '_>,
    node: u64,
    role: Role,
    model: &str,
    request: Value,
    answer: Value,
    exchange: Option<Exchange>,
) -> Result<u64> {
    tr.log_call(Call {
        node,
        role,
        model: model.to_string(),
        messages: vec![],
        request,
        response: serde_json::to_string(&answer).expect("answer serializes"),
        parsed: Some(answer),
        parse_error: exchange.as_ref().and_then(|e| e.parse_error.clone()),
        exchange: exchange.as_ref(),
    })
}

/// Logs a consultation as an intervention event, with its candidates (and
/// the child each executed candidate produced).
/// `calls` are the model calls the consultation made (diagnosis and
/// correction, or AutoTraj's one repair call).
pub fn intervention(
    tr: &mut TaskRun<'_, '_>,
    stage: &FailedStage<'_>,
    diagnosis: &Diagnosis,
    calls: &[u64],
    candidates: Vec<Candidate>,
) -> Result<u64> {
    let id = tr.rec.next_intervention();
    tr.rec.emit(Event::Intervention(Intervention {
        run: tr.rec.run.clone(),
        task: tr.rec.task,
        intervention: id,
        leaf: stage.leaf().id,
        stage: stage.verdict.stage,
        failure_class: diagnosis.failure_class,
        diagnosed_step: (diagnosis.step as usize).min(stage.steps.len() - 1) as u32,
        diagnosis: diagnosis.diagnosis.clone(),
        candidates,
        model_calls: calls.to_vec(),
    }))?;
    Ok(id)
}
