//! The coach (paper §4 "Privileged local intervention"): given a completed
//! failed stage, its failure class and the privileged task, it types the
//! failure, diagnoses the suspected first faulty step `l` with a short text
//! `d` (`q_diag`), and proposes candidate interventions within the tool
//! schema (`q_corr`): a correction replacing `a^l` (executed from the parent
//! of step `l`) and/or a recovery inserted after `a^l` (executed from its
//! child). Proposals are hypotheses, not labels: the collector re-executes
//! them and subtree success decides.
//!
//! The built-in `oracle` coach reads the privileged state. It locates
//! `l* = min{t | valid(a^t, z^t) = 0}` from the stage's step outcomes; after a
//! valid action whose execution failed (a failed grasp), the first invalid
//! step is the next decision that ignored the feedback (placing after the
//! failed grasp), and its correction is the expert's action in that state
//! (another grasp). It is fallible by configuration: with `p_wrong_step` it
//! blames another step of the stage, with `p_useless` a candidate is a random
//! schema-valid call instead of the expert's. Interface-level failures are
//! never mis-localized: the flagged step is the faulty one and the diagnosis
//! only explains it. All draws are seeded from (run seed, failed leaf).
//!
//! `consult` logs both coach calls as model-call events (roles
//! `coach_diagnosis` and `coach_correction`, the request being the JSON of
//! what the coach was given); `intervention` logs the diagnosis with its
//! candidates once the collector has executed them.

use magma_replay::Rng;
use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_schemas::chat::render_raw;
use magma_schemas::events::CandidateKind;
use magma_schemas::{Action, FailureClass, FeedbackStatus, ToolSpec};
use serde::Serialize;
use serde_json::{Value, json};

use crate::exchange::Exchange;
use crate::node::NodeRef;
use crate::policy::random_tool_call;

/// Default probability that the oracle blames a wrong step.
pub const P_WRONG_STEP_DEFAULT: f64 = 0.15;
/// Default probability that an oracle candidate is a useless action.
pub const P_USELESS_DEFAULT: f64 = 0.15;
/// The model name logged with every oracle-coach call.
pub const ORACLE_MODEL: &str = "oracle-coach";
/// One step of a failed stage: the state it was taken in, the action, what
/// the world answered, and the state it led to.
#[derive(Clone, Copy)]
pub struct StageStep<'a> {
    pub parent: &'a NodeRef,
    pub action: &'a Action,
    pub outcome: &'a StepOutcome,
    pub child: &'a NodeRef,
}

/// How a step's feedback is written for a coach: `CodeFirst` (`code: text`)
/// is the oracle's diagnosis text, which lakes log; `TextFirst` (`text
/// (code)`) is what a served coach's prompt reads, the sentence first. Two
/// forms on purpose: changing the first would change every logged
/// diagnosis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeedbackForm {
    CodeFirst,
    TextFirst,
}

impl StageStep<'_> {
    /// The step's tool call ran and its execution failed, valid or not: the
    /// state after it is off-nominal, and a recovery can react from there
    /// (the oracle's rule, and a served coach's offer of a recovery).
    pub fn executed_and_failed(&self) -> bool {
        self.outcome.feedback.as_ref().is_some_and(|f| f.status == FeedbackStatus::Failed)
    }

    /// The step's feedback in `form` (`no feedback` when the world gave none).
    pub fn feedback(&self, form: FeedbackForm) -> String {
        match &self.outcome.feedback {
            Some(f) if f.text.is_empty() => f.code.clone(),
            Some(f) if form == FeedbackForm::CodeFirst => format!("{}: {}", f.code, f.text),
            Some(f) => format!("{} ({})", f.text, f.code),
            None => "no feedback".into(),
        }
    }
}

/// What the coach is given: the completed failed stage from its first state
/// to the failed leaf, its verdict (which carries the failure class) and the
/// tools as the policy sees them. The privileged `z` is in every step's
/// world.
pub struct FailedStage<'a> {
    pub tools: &'a [ToolSpec],
    pub steps: Vec<StageStep<'a>>,
    pub verdict: &'a StageVerdict,
    /// Bytes per token this task's calls measured, by model (`context`).
    pub rates: crate::context::Rates,
}

impl<'a> FailedStage<'a> {
    /// The stage's first state.
    pub fn start(&self) -> &'a NodeRef {
        self.steps.first().expect("a failed stage has steps").parent
    }

    /// The failed leaf.
    pub fn leaf(&self) -> &'a NodeRef {
        self.steps.last().expect("a failed stage has steps").child
    }

    /// Failure typing: the class the simulator assigned.
    pub fn failure_class(&self) -> Option<FailureClass> {
        self.verdict.failure
    }
}

/// `(l, d)` and the failure type.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Diagnosis {
    pub failure_class: Option<FailureClass>,
    /// The suspected first faulty step, an index within the stage.
    pub step: u32,
    pub diagnosis: String,
}

/// One candidate intervention.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Proposal {
    pub kind: CandidateKind,
    pub action: Action,
}

/// What AutoTraj's one repair call returns (Appendix "AutoTraj-adapted":
/// the failed trajectory in, "a complete corrected trajectory in one pass"
/// out): the diagnosis, and the corrected remainder of the failed stage,
/// from step `l` on (the first action replaces `a^l`; the prefix before `l`
/// is kept as it was).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Repair {
    pub diagnosis: Diagnosis,
    pub actions: Vec<Action>,
}

pub trait Coach: Send + Sync {
    /// The model name logged with every call.
    fn model(&self) -> String;
    /// `q_diag`: failure typing and the suspected faulty step with a short text.
    fn diagnose(&self, stage: &FailedStage<'_>, seed: u64) -> Diagnosis;
    /// `q_corr`: candidates at the diagnosed step, in the tool schema.
    fn propose(&self, stage: &FailedStage<'_>, diagnosis: &Diagnosis, seed: u64) -> Vec<Proposal>;
    /// `diagnose` with what a served model's call exchanged (logged whole).
    fn diagnose_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Diagnosis, Option<Exchange>) {
        (self.diagnose(stage, seed), None)
    }
    /// `propose` with what a served model's call exchanged (logged whole).
    fn propose_logged(
        &self,
        stage: &FailedStage<'_>,
        diagnosis: &Diagnosis,
        seed: u64,
    ) -> (Vec<Proposal>, Option<Exchange>) {
        (self.propose(stage, diagnosis, seed), None)
    }
    /// AutoTraj's repair: diagnosis and corrected remainder in one call,
    /// never executed.
    fn repair(&self, stage: &FailedStage<'_>, seed: u64) -> Repair;
    /// `repair` with what a served model's call exchanged (logged whole).
    fn repair_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Repair, Option<Exchange>) {
        (self.repair(stage, seed), None)
    }
    /// A served model's endpoint health (`health`): a campaign stops when
    /// it is down.
    fn health(&self) -> Option<&crate::health::Health> {
        None
    }
}

/// The privileged, configurably fallible oracle coach.
#[derive(Clone, Debug, PartialEq)]
pub struct OracleCoach {
    pub p_wrong_step: f64,
    pub p_useless: f64,
}

impl Default for OracleCoach {
    fn default() -> Self {
        OracleCoach { p_wrong_step: P_WRONG_STEP_DEFAULT, p_useless: P_USELESS_DEFAULT }
    }
}

impl OracleCoach {
    /// Never wrong: for tests.
    pub fn infallible() -> OracleCoach {
        OracleCoach { p_wrong_step: 0.0, p_useless: 0.0 }
    }

    /// The parameters recorded in `run.json`.
    pub fn params(&self) -> Value {
        json!({ "p_wrong_step": self.p_wrong_step, "p_useless": self.p_useless })
    }
}

/// Whether a step departs from `valid(a, z)` or exhibits a failure.
fn faulty(s: &StageStep<'_>) -> bool {
    !s.outcome.valid || s.outcome.error.is_some()
}

/// A valid step whose execution failed (a failed grasp, an unreachable
/// object): not a decision error in itself.
fn execution_failed(s: &StageStep<'_>) -> bool {
    s.outcome.valid && s.executed_and_failed()
}

/// Whether two actions make the same decision: the same tool call, or both
/// text-only turns (their wording may differ).
fn same_decision(a: &Action, b: &Action) -> bool {
    match (a, b) {
        (Action::Turn { call: Some(x), .. }, Action::Turn { call: Some(y), .. }) => x == y,
        (Action::Turn { call: None, .. }, Action::Turn { call: None, .. }) => true,
        _ => false,
    }
}

impl OracleCoach {
    /// The true first faulty step and why, from privileged information.
    fn localize(&self, stage: &FailedStage<'_>) -> (usize, String) {
        let steps = &stage.steps;
        let class = stage.failure_class().map_or("failure", |c| c.name());
        if let Some(l) = steps.iter().position(faulty) {
            let s = &steps[l];
            let a = s.action.render();
            let why = match s.outcome.error {
                Some(c) if c.is_interface_level() => {
                    let what = match c {
                        FailureClass::FormatFailure => "could not be parsed as text plus at most one tool call".into(),
                        FailureClass::InvalidToolCall => {
                            format!("was rejected by the tool interface ({})", s.feedback(FeedbackForm::CodeFirst))
                        }
                        FailureClass::MissingAction => "closed the stage although a tool call was still needed".into(),
                        _ => "contradicts, ignores or prematurely confirms the active goal or rules".into(),
                    };
                    format!("{}: step {l} ({a}) {what}; the faulty step is the flagged one.", c.name())
                }
                _ if l > 0 && execution_failed(&steps[l - 1]) => format!(
                    "{class}: step {} ({}) was a valid decision but its execution failed ({}); step {l} ({a}) ignored \
                     that feedback and acted as if it had succeeded. The faulty decision is step {l}.",
                    l - 1,
                    steps[l - 1].action.render(),
                    steps[l - 1].feedback(FeedbackForm::CodeFirst)
                ),
                _ => format!(
                    "{class}: step {l} ({a}) is not consistent with the active goal and rules ({}).",
                    s.feedback(FeedbackForm::CodeFirst)
                ),
            };
            return (l, why);
        }
        // Every step was valid (e.g. a budget overrun): blame the first step
        // that departs from the privileged expert.
        let l = steps
            .iter()
            .position(|s| !same_decision(s.action, &s.parent.world.expert_action()))
            .unwrap_or(steps.len() - 1);
        let detail =
            if stage.verdict.detail.is_empty() { "the stage failed".into() } else { stage.verdict.detail.clone() };
        (
            l,
            format!(
                "{class}: every step was valid but {detail}; step {l} ({}) is the first that departs from what the \
                 active task needed.",
                steps[l].action.render()
            ),
        )
    }
}

impl Coach for OracleCoach {
    fn model(&self) -> String {
        ORACLE_MODEL.into()
    }

    fn diagnose(&self, stage: &FailedStage<'_>, seed: u64) -> Diagnosis {
        let mut rng = Rng::derived(seed, "diagnosis", 0);
        let class = stage.failure_class();
        let (l, why) = self.localize(stage);
        let interface = class.is_some_and(FailureClass::is_interface_level);
        let n = stage.steps.len();
        let wrong = rng.chance(self.p_wrong_step);
        if wrong && !interface && n > 1 {
            let mut other = rng.below(n - 1);
            if other >= l {
                other += 1;
            }
            let s = &stage.steps[other];
            return Diagnosis {
                failure_class: class,
                step: other as u32,
                diagnosis: format!(
                    "{}: step {other} ({}) is the suspected first faulty decision ({}).",
                    class.map_or("failure", |c| c.name()),
                    s.action.render(),
                    s.feedback(FeedbackForm::CodeFirst)
                ),
            };
        }
        Diagnosis { failure_class: class, step: l as u32, diagnosis: why }
    }

    fn propose(&self, stage: &FailedStage<'_>, diagnosis: &Diagnosis, seed: u64) -> Vec<Proposal> {
        let mut rng = Rng::derived(seed, "correction", 0);
        let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
        let s = &stage.steps[l];
        let mut out = vec![Proposal { kind: CandidateKind::Correction, action: s.parent.world.expert_action() }];
        // A recovery reacts from the off-nominal state the step left (paper
        // §4: `a~^{l+1}` inserted after `a^l`), whether `a^l` was a valid
        // grasp that failed or a put that ignored that failure; re-execution
        // decides whether reacting late still completes the stage.
        if s.executed_and_failed() && s.outcome.closed.is_none() {
            out.push(Proposal { kind: CandidateKind::Recovery, action: s.child.world.expert_action() });
        }
        for p in &mut out {
            if rng.chance(self.p_useless) {
                let world = if p.kind == CandidateKind::Correction { &s.parent.world } else { &s.child.world };
                p.action = random_tool_call(world, stage.tools, &mut rng);
            }
        }
        out
    }

    /// The diagnosis and correction the two-call consultation would give
    /// (the same draws), then the rest of the stage as the privileged coach
    /// imagines it: the expert's moves from the corrected state, executed
    /// nominally (`World::imagined`: the coach knows the task, not the
    /// perturbations still to come), up to the stage's close.
    fn repair(&self, stage: &FailedStage<'_>, seed: u64) -> Repair {
        let diagnosis = self.diagnose(stage, seed);
        let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
        let parent = &stage.steps[l].parent.world;
        let correction = self
            .propose(stage, &diagnosis, seed)
            .into_iter()
            .find(|p| p.kind == CandidateKind::Correction)
            .map_or_else(|| parent.expert_action(), |p| p.action);
        let mut world = parent.imagined();
        let limit = (world.steps_budget() + magma_replay::STAGE_STEPS_SLACK) as usize;
        let mut actions = vec![correction];
        loop {
            let out = world.step(actions.last().expect("a first action"));
            if out.closed.is_some() || actions.len() >= limit {
                break;
            }
            actions.push(world.expert_action());
        }
        Repair { diagnosis, actions }
    }
}

/// What `q_diag` is given, as logged.
pub fn diagnosis_request(model: &str, stage: &FailedStage<'_>) -> Value {
    let start = stage.start();
    let segment: Vec<Value> = stage
        .steps
        .iter()
        .enumerate()
        .map(|(i, s)| {
            json!({
                "step": i,
                "node": s.parent.id,
                "action": s.action,
                "feedback": s.outcome.feedback,
                "valid": s.outcome.valid,
                "error": s.outcome.error,
            })
        })
        .collect();
    json!({
        "model": model,
        "prompt": "diagnosis",
        "stage": stage.verdict.stage,
        "instruction": start.world.spec().instruction(stage.verdict.stage as usize),
        "failure_class": stage.failure_class(),
        "verdict": stage.verdict,
        "segment": segment,
        "privileged": start.world.latent(),
    })
}

/// What `q_corr` is given, as logged; the tools it is also given are the
/// task's (`tasks.tools`), not repeated here.
pub fn correction_request(model: &str, stage: &FailedStage<'_>, diagnosis: &Diagnosis) -> Value {
    let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
    let s = &stage.steps[l];
    json!({
        "model": model,
        "prompt": "correction",
        "diagnosis": diagnosis,
        "step": l,
        "action": s.action,
        "feedback": s.outcome.feedback,
        "privileged": s.parent.world.latent(),
    })
}

/// The raw text a proposal is executed as (what the policy would have written).
pub fn proposal_raw(p: &Proposal) -> String {
    render_raw(&p.action)
}
