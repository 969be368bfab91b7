//! The served coach (`OpenAiCoach`): the paper's diagnosis, correction and
//! repair prompts, and the parsers of their answers (an unusable diagnosis
//! falls back to the last step, a candidate outside the tool schema is
//! skipped).

use super::*;

/// `openai:<base-url>#<model>` as the coach: the diagnosis and correction
/// prompts.
pub struct OpenAiCoach {
    pub client: Client,
}

pub(super) fn history_text(messages: &[ChatMessage]) -> String {
    let lines: Vec<String> = messages
        .iter()
        .filter(|m| m.role != "system")
        .map(|m| {
            let calls: Vec<String> =
                m.tool_calls.iter().map(|c| format!(" -> {}({})", c.function.name, c.function.arguments)).collect();
            format!("[{}] {}{}", m.role, m.content.replace('\n', " "), calls.join(""))
        })
        .collect();
    if lines.is_empty() { "(nothing)".into() } else { lines.join("\n") }
}

/// The coach's diagnosis answer for a subgoal of `steps` steps: the step
/// (`0..steps`) and the text.
pub fn parse_diagnosis(answer: &str, steps: usize) -> std::result::Result<(u32, String), String> {
    let v = json_object_in(strip_think(answer))?;
    let step = v.get("step").and_then(Value::as_u64).ok_or("no integer \"step\"")?;
    if step >= steps as u64 {
        return Err(format!("step {step} is outside the subgoal (0 to {})", steps.saturating_sub(1)));
    }
    let text = v.get("diagnosis").and_then(Value::as_str).unwrap_or("").to_string();
    Ok((step as u32, text))
}

/// The coach's correction answer: the proposals in the tool schema
/// (a recovery only if `recovery_allowed`), and why any was skipped.
pub fn parse_proposals(answer: &str, tools: &[ToolSpec], recovery_allowed: bool) -> (Vec<Proposal>, Vec<String>) {
    let v = match json_object_in(strip_think(answer)) {
        Ok(v) => v,
        Err(e) => return (Vec::new(), vec![e]),
    };
    let (mut out, mut notes) = (Vec::new(), Vec::new());
    for (key, kind) in [("correction", CandidateKind::Correction), ("recovery", CandidateKind::Recovery)] {
        if kind == CandidateKind::Recovery && !recovery_allowed {
            continue;
        }
        match coach_action(v.get(key).unwrap_or(&Value::Null), tools) {
            Ok(Some(action)) => out.push(Proposal { kind, action }),
            Ok(None) => {}
            Err(e) => notes.push(format!("{key} skipped: {e}")),
        }
    }
    (out, notes)
}

/// An action the coach wrote, checked against the tool schema.
pub(super) fn coach_action(v: &Value, tools: &[ToolSpec]) -> std::result::Result<Option<Action>, String> {
    let obj = match v {
        Value::Null => return Ok(None),
        Value::Object(o) => o,
        _ => return Err("not an object".into()),
    };
    let text = obj.get("text").and_then(Value::as_str).unwrap_or("").to_string();
    let call = match obj.get("tool_call") {
        None | Some(Value::Null) => None,
        Some(c) => {
            let call = tool_call_from_json(c)?;
            let tool = tools
                .iter()
                .find(|t| t.name == call.name)
                .ok_or_else(|| format!("tool {:?} is not in the tool schema", call.name))?;
            if let Some(k) = call.arguments.keys().find(|k| !tool.params.iter().any(|p| &p.name == *k)) {
                return Err(format!("tool {:?} has no argument {k:?}", call.name));
            }
            Some(call)
        }
    };
    Ok(Some(Action::Turn { text, call }))
}

/// The variables the diagnosis and repair prompts share: the failed stage,
/// its failure category and the privileged task.
pub(super) fn failed_stage_vars(stage: &FailedStage<'_>) -> BTreeMap<&'static str, String> {
    let start = stage.start();
    let j = stage.verdict.stage as usize;
    let steps: Vec<String> = stage
        .steps
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let validity = if s.outcome.valid { "valid" } else { "invalid" };
            let class = s.outcome.error.map(|c| format!(", {}", c.name())).unwrap_or_default();
            format!("{i}: {} -> {} [{validity}{class}]", s.action.render(), s.feedback(FeedbackForm::TextFirst))
        })
        .collect();
    BTreeMap::from([
        ("instruction", start.world.spec().instruction(j)),
        ("failure_class", stage.failure_class().map_or("unknown", |c| c.name()).to_string()),
        (
            "verdict",
            if stage.verdict.detail.is_empty() { "the subgoal failed".into() } else { stage.verdict.detail.clone() },
        ),
        ("privileged", canonical_json(&start.world.latent())),
        ("steps", steps.join("\n")),
        ("step_max", (stage.steps.len() - 1).to_string()),
    ])
}

/// The diagnosis in a coach's answer, or the fallback to the step where the
/// failure showed (re-execution decides whether a proposal there helps),
/// noted as the exchange's parse error.
pub(super) fn diagnosis_of(
    stage: &FailedStage<'_>,
    answer: std::result::Result<&str, String>,
    ex: &mut Exchange,
) -> Diagnosis {
    let n = stage.steps.len();
    match answer.and_then(|a| parse_diagnosis(a, n)) {
        Ok((step, text)) => Diagnosis { failure_class: stage.failure_class(), step, diagnosis: text },
        // Fallback: the step where the failure showed; re-execution decides
        // whether a proposal there helps.
        Err(e) => {
            ex.parse_error = Some(e.clone());
            Diagnosis {
                failure_class: stage.failure_class(),
                step: (n - 1) as u32,
                diagnosis: format!("(no usable diagnosis: {e}; defaulting to the last step)"),
            }
        }
    }
}

/// AutoTraj's repair answer: the corrected remainder in the tool schema,
/// up to its first unusable step, and why it stopped there.
pub fn parse_repair(answer: &str, tools: &[ToolSpec]) -> (Vec<Action>, Option<String>) {
    let v = match json_object_in(strip_think(answer)) {
        Ok(v) => v,
        Err(e) => return (Vec::new(), Some(e)),
    };
    let Some(steps) = v.get("trajectory").and_then(Value::as_array) else {
        return (Vec::new(), Some("no \"trajectory\"".into()));
    };
    let mut actions = Vec::new();
    for (i, a) in steps.iter().enumerate() {
        match coach_action(a, tools) {
            Ok(Some(action)) => actions.push(action),
            Ok(None) => break,
            Err(e) => return (actions, Some(format!("trajectory step {i} skipped and the rest with it: {e}"))),
        }
    }
    if steps.is_empty() {
        return (actions, Some("an empty \"trajectory\"".into()));
    }
    (actions, None)
}

impl OpenAiCoach {
    pub fn parse(spec: &str) -> Result<OpenAiCoach> {
        Ok(OpenAiCoach { client: Client::new(Endpoint::parse(spec)?, Settings::from_env()?)? })
    }

    /// Asks with `template`, its variables from `vars` and, when the
    /// template shows the policy's chat (`history`), the chat as fitted to
    /// the window (`window.rs`).
    fn ask(
        &self,
        stage: &FailedStage<'_>,
        template: &str,
        vars: &BTreeMap<&str, String>,
        history: Option<&[ChatMessage]>,
        seed: u64,
    ) -> (Exchange, std::result::Result<String, String>) {
        let build = |chat: &[ChatMessage]| {
            let mut vars = vars.clone();
            if history.is_some() {
                vars.insert("history", history_text(chat));
            }
            let r = Prompts::embedded().get(template).render(&vars);
            let mut messages = vec![json!(ChatMessage::new("system", r.system))];
            messages.extend(r.user.map(|u| json!(ChatMessage::new("user", u))));
            self.client.body(messages, seed)
        };
        let (ex, result) = self.client.chat_in_window(history.unwrap_or(&[]), &stage.rates, &build);
        (ex, result.map(|m| m.content))
    }
}

impl Coach for OpenAiCoach {
    fn model(&self) -> String {
        self.client.endpoint.name()
    }

    fn health(&self) -> Option<&Health> {
        Some(self.client.health())
    }

    fn diagnose(&self, stage: &FailedStage<'_>, seed: u64) -> Diagnosis {
        self.diagnose_logged(stage, seed).0
    }

    fn propose(&self, stage: &FailedStage<'_>, diagnosis: &Diagnosis, seed: u64) -> Vec<Proposal> {
        self.propose_logged(stage, diagnosis, seed).0
    }

    fn diagnose_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Diagnosis, Option<Exchange>) {
        let vars = failed_stage_vars(stage);
        let (mut ex, answer) = self.ask(stage, "coach_diagnosis", &vars, None, derive_seed(seed, "diagnosis", 0));
        let diagnosis = diagnosis_of(stage, answer.as_deref().map_err(Clone::clone), &mut ex);
        (diagnosis, Some(ex))
    }

    fn repair(&self, stage: &FailedStage<'_>, seed: u64) -> Repair {
        self.repair_logged(stage, seed).0
    }

    /// One call: the diagnosis and the corrected remainder. An unusable
    /// diagnosis falls back to the last step; actions outside the tool
    /// schema end the remainder there (the parse error says where).
    fn repair_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Repair, Option<Exchange>) {
        let mut vars = failed_stage_vars(stage);
        let schemas: Vec<Value> = stage.tools.iter().map(ToolSpec::json_schema).collect();
        vars.insert("tools", serde_json::to_string(&schemas).expect("tools"));
        let (mut ex, answer) = self.ask(stage, "coach_repair", &vars, None, derive_seed(seed, "repair", 0));
        let diagnosis = diagnosis_of(stage, answer.as_deref().map_err(Clone::clone), &mut ex);
        let (actions, note) = match &answer {
            Ok(a) => parse_repair(a, stage.tools),
            Err(_) => (Vec::new(), None),
        };
        if let Some(note) = note {
            ex.parse_error = Some(ex.parse_error.take().map_or(note.clone(), |p| format!("{p}; {note}")));
        }
        (Repair { diagnosis, actions }, Some(ex))
    }

    fn propose_logged(
        &self,
        stage: &FailedStage<'_>,
        diagnosis: &Diagnosis,
        seed: u64,
    ) -> (Vec<Proposal>, Option<Exchange>) {
        let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
        let s = &stage.steps[l];
        let j = stage.verdict.stage as usize;
        let recovery_allowed = s.executed_and_failed() && s.outcome.closed.is_none();
        let schemas: Vec<Value> = stage.tools.iter().map(ToolSpec::json_schema).collect();
        let vars = BTreeMap::from([
            ("instruction", stage.start().world.spec().instruction(j)),
            ("privileged", canonical_json(&s.parent.world.latent())),
            ("diagnosis", diagnosis.diagnosis.clone()),
            ("step", l.to_string()),
            ("action", s.action.render()),
            ("feedback", s.feedback(FeedbackForm::TextFirst)),
            ("tools", serde_json::to_string(&schemas).expect("tools")),
            (
                "recovery",
                if recovery_allowed {
                    "Its execution failed, so also propose a \"recovery\": the action to take right after it, from the \
                     state it left."
                        .into()
                } else {
                    "Set \"recovery\" to null.".to_string()
                },
            ),
        ]);
        let (mut ex, answer) =
            self.ask(stage, "coach_correction", &vars, Some(&s.parent.messages), derive_seed(seed, "correction", 0));
        let (out, notes) = match answer {
            Err(e) => (Vec::new(), vec![e]),
            Ok(a) => parse_proposals(&a, stage.tools, recovery_allowed),
        };
        if !notes.is_empty() {
            ex.parse_error = Some(notes.join("; "));
        }
        (out, Some(ex))
    }
}
