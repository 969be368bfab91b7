//! The one transition function. `Episode<S>` runs the turn chronology of
//! Appendix A for any scenario: execute the tool call (`T_w`), emit the event
//! (`Omega`), update `z` only on instructions (`T_z`), update `k`
//! deterministically (`T_k`). Live runs and replay both go through `step`.

use std::sync::Arc;

use magma_schemas::{Action, FailureClass, Feedback, FeedbackStatus, ToolSpec};
use serde::{Deserialize, Serialize};

use crate::interface::{CanonCall, Interface};
use crate::perturb::{PerturbFamily, PerturbState, Perturbation};
use crate::rng::Rng;
use crate::scenario::{ExpertMove, Scenario, Stage};

/// Chance that a stage of a scenario with the missing-feedback family loses
/// the feedback of one of its tool calls.
pub const MISSING_FEEDBACK_PROB: f64 = 0.15;

/// Actions a stage may take past its step budget before it is closed as a
/// failure; bounds every branch of the tree.
pub const STAGE_STEPS_SLACK: u32 = 6;

/// Steps a stage with injected perturbations grants beyond what its
/// perturbations' recoveries need (`Perturbation::extra_steps`): one
/// off-nominal step. A recovery (paper §4: `a~^{l+1}` inserted after `a^l`)
/// keeps the faulty step it reacts to, so after an injected execution
/// failure that the policy ignored (a put after a failed grasp) the
/// recovery's branch is one step longer than the correction's; without this
/// step no recovery could complete such a stage within its budget, while
/// the paper validates recoveries. The allowance belongs to the state (the
/// stage's perturbations), not to the branch's origin, so a policy that
/// recovers on its own after one such step is budgeted alike, and subtree
/// success compares actions under one criterion. Unperturbed stages keep
/// the exact budget.
pub const RECOVERY_ALLOWANCE: u32 = 1;

/// One step of the current stage, as the oracle judged it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub action: Action,
    /// The call in canonical names, when it mapped onto a tool.
    pub call: Option<CanonCall>,
    pub feedback: Option<Feedback>,
    /// `valid(a, z)`, judged before execution.
    pub valid: bool,
    /// The failure class this step exhibits, if any.
    pub error: Option<FailureClass>,
}

/// The oracle's verdict on a closed stage.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageVerdict {
    pub stage: u32,
    pub success: bool,
    pub failure: Option<FailureClass>,
    pub steps: u32,
    pub steps_budget: u32,
    /// Index within the stage of the first step that exhibits an error (`l*`).
    pub first_error_step: Option<u32>,
    pub detail: String,
}

/// What one transition produced.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    pub valid: bool,
    pub error: Option<FailureClass>,
    pub feedback: Option<Feedback>,
    pub closed: Option<StageVerdict>,
}

/// The state of a running task. What no step changes is shared behind `Arc`
/// (the goal, fixed at stage start; each step record once made; the closed
/// stages' verdicts, copied on write when a stage closes), so a clone, a
/// snapshot of the state, copies only the scenario world, the perturbation
/// counters and the trace's pointers. An `Arc` serializes as the value it
/// holds, so the state hash sees the same bytes as without it.
#[derive(Clone, Debug, Serialize)]
#[serde(bound(serialize = ""))]
pub struct Episode<S: Scenario> {
    pub world: S::World,
    pub goal: Arc<S::Goal>,
    pub perts: PerturbState,
    /// Index of the active stage; equals the number of stages when done.
    pub stage: u32,
    pub stage_steps: u32,
    pub steps_budget: u32,
    pub trace: Vec<Arc<StepRecord>>,
    pub verdicts: Arc<Vec<StageVerdict>>,
    pub done: bool,
}

/// The stage seed: perturbations of stage `j` are drawn from it and the
/// stage-start state only.
pub fn stage_rng(task_seed: u64, stage: u32) -> Rng {
    Rng::derived(task_seed, "stage", stage as u64)
}

impl<S: Scenario> Episode<S> {
    /// `s^0`, then the first instruction `q^1`.
    pub fn start(setup: &S::Setup, stages: &[Stage<S::Request>], task_seed: u64, injection: bool) -> Self {
        assert!(!stages.is_empty(), "a task has at least one stage");
        let mut world = S::init(setup);
        let goal = Arc::new(S::instruct(&mut world, &stages[0].request));
        let mut ep = Episode {
            world,
            goal,
            perts: PerturbState::default(),
            stage: 0,
            stage_steps: 0,
            steps_budget: stages[0].steps_min,
            trace: Vec::new(),
            verdicts: Arc::default(),
            done: false,
        };
        ep.begin_stage(stages, task_seed, injection);
        ep
    }

    fn begin_stage(&mut self, stages: &[Stage<S::Request>], task_seed: u64, injection: bool) {
        let j = self.stage as usize;
        let mut schedule = if injection {
            S::perturb(&mut self.world, &self.goal, &mut stage_rng(task_seed, self.stage))
        } else {
            Vec::new()
        };
        // Missing feedback is the same for every scenario: the call executes,
        // its report is lost. Drawn from a stream of its own so the
        // scenario's own schedule does not depend on it.
        let steps_min = stages[j].steps_min;
        if injection && S::perturbation_families().contains(&PerturbFamily::MissingFeedback) && steps_min >= 2 {
            let mut r = Rng::derived(task_seed, "missing_feedback", self.stage as u64);
            if r.chance(MISSING_FEEDBACK_PROB) {
                let at = r.below((steps_min - 1) as usize) as u32;
                schedule.push(Perturbation::new(PerturbFamily::MissingFeedback, "", 1, at, 1));
            }
        }
        let allowance = if schedule.is_empty() { 0 } else { RECOVERY_ALLOWANCE };
        self.perts = PerturbState::new(schedule);
        self.stage_steps = 0;
        self.steps_budget = stages[j].steps_min + self.perts.extra_steps() + allowance;
        self.trace.clear();
    }

    pub fn steps_limit(&self) -> u32 {
        self.steps_budget + STAGE_STEPS_SLACK
    }

    /// `valid(a, z)` of an action in the current state.
    pub fn valid(&self, action: &Action, tools: &[ToolSpec], iface: &Interface) -> bool {
        match action {
            Action::Malformed { .. } => false,
            Action::Turn { call: Some(c), .. } => match iface.canonicalize(c, tools) {
                Ok(cc) => S::valid_call(&self.world, &self.goal, &self.perts, &cc),
                Err(_) => false,
            },
            Action::Turn { text, call: None } => {
                let check = S::check(&self.world, &self.goal, text, iface);
                check.satisfied && check.text_ok
            }
        }
    }

    /// The one transition function.
    pub fn step(
        &mut self,
        action: &Action,
        stages: &[Stage<S::Request>],
        tools: &[ToolSpec],
        iface: &Interface,
        task_seed: u64,
        injection: bool,
    ) -> StepOutcome {
        assert!(!self.done, "step after the last stage closed");
        let valid = self.valid(action, tools, iface);
        let mut record = StepRecord { action: action.clone(), call: None, feedback: None, valid, error: None };
        let mut closing_text = None;
        match action {
            Action::Malformed { .. } => {
                record.error = Some(FailureClass::FormatFailure);
                record.feedback = Some(Feedback::error(
                    "format_error",
                    "Error: your answer could not be parsed as text plus at most one tool call.",
                ));
            }
            Action::Turn { call: Some(c), .. } => match iface.canonicalize(c, tools) {
                Err(e) => {
                    record.error = Some(FailureClass::InvalidToolCall);
                    record.feedback = Some(Feedback::error(e.code(), e.message()));
                }
                Ok(cc) => {
                    let mut fb = S::execute(&mut self.world, &self.goal, &mut self.perts, &cc, iface);
                    if fb.status == FeedbackStatus::Error {
                        record.error = Some(FailureClass::InvalidToolCall);
                    } else {
                        if !valid {
                            record.error = Some(FailureClass::GoalFailure);
                        }
                        if self.perts.feedback_missing() {
                            fb = Feedback {
                                status: FeedbackStatus::Silent,
                                code: "no_feedback".into(),
                                text: String::new(),
                            };
                        }
                        self.perts.calls += 1;
                    }
                    record.call = Some(cc);
                    record.feedback = Some(fb);
                }
            },
            Action::Turn { text, call: None } => closing_text = Some(text.clone()),
        }
        self.stage_steps += 1;
        let at_limit = self.stage_steps >= self.steps_limit();
        let check = (closing_text.is_some() || at_limit)
            .then(|| S::check(&self.world, &self.goal, &closing_text.unwrap_or_default(), iface));
        if let Some(check) = &check
            && record.error.is_none()
            && action.tool_call().is_none()
            && !matches!(action, Action::Malformed { .. })
        {
            if !check.satisfied && check.needs_action {
                record.error = Some(FailureClass::MissingAction);
            } else if !check.text_ok {
                record.error = Some(FailureClass::TextualConsistency);
            } else if !check.satisfied {
                record.error = Some(FailureClass::GoalFailure);
            }
        }
        let (error, feedback) = (record.error, record.feedback.clone());
        self.trace.push(Arc::new(record));
        let mut closed = None;
        if let Some(check) = check {
            let verdict = self.verdict(&check);
            Arc::make_mut(&mut self.verdicts).push(verdict.clone());
            closed = Some(verdict);
            self.stage += 1;
            if (self.stage as usize) < stages.len() {
                self.goal = Arc::new(S::instruct(&mut self.world, &stages[self.stage as usize].request));
                self.begin_stage(stages, task_seed, injection);
            } else {
                self.done = true;
            }
        }
        StepOutcome { valid, error, feedback, closed }
    }

    fn verdict(&self, check: &crate::scenario::GoalCheck) -> StageVerdict {
        let first = self.trace.iter().position(|r| r.error.is_some());
        let success = check.satisfied && check.text_ok && self.stage_steps <= self.steps_budget;
        let failure = if success {
            None
        } else if let Some(i) = first {
            self.trace[i].error
        } else if !check.satisfied || !check.text_ok {
            Some(FailureClass::GoalFailure)
        } else {
            Some(FailureClass::SuboptimalCompletion)
        };
        let detail = if success {
            String::new()
        } else if check.satisfied && check.text_ok {
            format!("{} steps over a budget of {}", self.stage_steps, self.steps_budget)
        } else {
            check.detail.clone()
        };
        StageVerdict {
            stage: self.stage,
            success,
            failure,
            steps: self.stage_steps,
            steps_budget: self.steps_budget,
            first_error_step: first.map(|i| i as u32),
            detail,
        }
    }

    pub fn expert(&self) -> ExpertMove {
        S::expert(&self.world, &self.goal, &self.perts)
    }

    /// The move of a policy making `slip` here, when it differs from the expert's.
    pub fn expert_with_rule_error(&self, slip: crate::scenario::RuleSlip) -> Option<ExpertMove> {
        if self.done {
            return None;
        }
        S::expert_with_rule_error(&self.world, &self.goal, &self.perts, slip).filter(|m| *m != self.expert())
    }

    /// The move that ignores the failure of the stage's last step, when that
    /// step was a tool call whose feedback reported `Failed`.
    pub fn expert_ignoring_failure(&self) -> Option<ExpertMove> {
        let last = self.trace.last()?;
        if last.call.is_none() || last.feedback.as_ref().is_none_or(|f| f.status != FeedbackStatus::Failed) {
            return None;
        }
        S::expert_ignoring_failure(&self.world, &self.goal, &self.perts)
    }
}
