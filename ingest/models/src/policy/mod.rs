//! Policies: a policy maps (history, observation, tools) to sampled actions.
//! The built-in `noisy-oracle:<profile>` stands in for an LLM: it reads the
//! privileged state, takes the scenario expert's action, and errs as its
//! profile says. Its output goes through the same raw-text path a served
//! model's would (`<tool_call>` text, parsed by `chat::parse_raw`), so
//! malformed output is logged whole and becomes a format failure.
//!
//! A profile is data (`data/policies/{small,large}.toml`, or any file given
//! as `noisy-oracle:PATH`); `magma calibrate` fits it. The error model has
//! two halves.
//!
//! Persistent errors are drawn from the task seed, the profile and the
//! stage, never from the sample seed, so every retry of the stage and every
//! sibling branch through it meets them again; only a correction at the
//! step gets past one:
//! - a rule slip (`p_rule_slip`, per stage): the policy misremembers a rule
//!   of the stage and takes the scenario's slipped move
//!   (`Scenario::expert_with_rule_error`) at the first decision it governs;
//! - a misconception (`p_persist + p_persist_per_stage * j`, per decision of
//!   stage `j`, a decision being the expert's move at the state): the
//!   policy takes the same wrong action there every time; over every stage
//!   type, and more likely the longer the stage and the later in the task;
//! - blindness (`p_blind`, per stage): the policy ignores every failed
//!   execution of the stage (`World::expert_ignoring_failure`: a put with
//!   nothing held, "done" after a partial delivery).
//!
//! One-off errors are drawn per sample: right after a failed tool call the
//! policy ignores it with `p_ignore_failure`; otherwise a generic interface
//! or decision error with `p_error`, or `p_error_derailed` once an earlier
//! step of the stage has gone wrong (an attempt that has gone wrong goes on
//! erring, so failed attempts cost several transitions). The generic kinds
//! (unparseable, tool name, argument, unknown object, missing call, wrong
//! call, contradicting text) are drawn by `weights`, for misconceptions too.

use std::path::Path;
use std::sync::OnceLock;

use magma_replay::rng::derive_seed;
use magma_replay::{Rng, RuleSlip, World};
use magma_schemas::chat::{ChatMessage, parse_raw, render_raw};
use magma_schemas::{Action, ParamType, ToolCall, ToolSpec};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};

use crate::error::{Error, Result};

/// What a policy sees. Stand-ins may read `world` (privileged); a served
/// model only gets `messages` and `tools`.
pub struct PolicyRequest<'a> {
    pub world: &'a World,
    pub messages: &'a [ChatMessage],
    pub tools: &'a [ToolSpec],
    /// Bytes per token this task's calls measured, by model (`context`).
    pub rates: &'a crate::context::Rates,
}

/// One sampled answer, kept whole.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub raw: String,
    pub action: Action,
    pub parse_error: Option<String>,
    pub latency_ms: f64,
    pub prompt_tokens: Option<u32>,
    pub completion_tokens: Option<u32>,
    /// What went over the wire, for a served model (logged whole).
    pub exchange: Option<crate::exchange::Exchange>,
}

impl Sample {
    /// Parses raw model text into an action; unparseable text is kept as a
    /// malformed action.
    pub fn from_raw(raw: String) -> Sample {
        let (action, parse_error) = match parse_raw(&raw) {
            Ok(a) => (a, None),
            Err(e) => (Action::Malformed { raw: raw.clone() }, Some(e)),
        };
        Sample {
            raw,
            action,
            parse_error,
            latency_ms: 0.0,
            prompt_tokens: None,
            completion_tokens: None,
            exchange: None,
        }
    }
}

pub trait Policy: Send + Sync {
    /// The model name logged with every call.
    fn model(&self) -> String;
    /// `n` samples for one state; `seed` fixes them.
    fn sample(&self, req: &PolicyRequest<'_>, n: usize, seed: u64) -> Vec<Sample>;
    /// What `run.json` records of the policy beyond its spec (a stand-in's
    /// profile); `None` when the spec says it all.
    fn params(&self) -> Option<Value> {
        None
    }
    /// A served model's endpoint health (`health`): a campaign stops when
    /// it is down.
    fn health(&self) -> Option<&crate::health::Health> {
        None
    }
}

/// Relative weights of the generic error kinds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    pub unparseable: u32,
    pub invalid_tool_name: u32,
    pub invalid_argument: u32,
    pub unknown_object: u32,
    pub missing_call: u32,
    pub wrong_call: u32,
    pub contradicting_text: u32,
}

impl Weights {
    /// In `ErrorKind::ALL` order.
    pub fn as_array(&self) -> [u32; 7] {
        [
            self.unparseable,
            self.invalid_tool_name,
            self.invalid_argument,
            self.unknown_object,
            self.missing_call,
            self.wrong_call,
            self.contradicting_text,
        ]
    }
}

/// The parameters of a noisy-oracle profile (see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Names the profile in model names (`noisy-oracle:<name>`) and seeds
    /// its persistent draws.
    pub name: String,
    /// Per stage of a task: a rule of the stage is misremembered.
    pub p_rule_slip: f64,
    /// Per stage of a task: every failed execution of the stage is ignored.
    pub p_blind: f64,
    /// Per decision of a stage: the same wrong action at it, every time.
    pub p_persist: f64,
    /// Added to `p_persist` per stage index.
    pub p_persist_per_stage: f64,
    /// Per sample, right after a failed tool call.
    pub p_ignore_failure: f64,
    /// Per sample, a generic error, in a stage that has not gone wrong.
    pub p_error: f64,
    /// Per sample, a generic error, once an earlier step of the stage erred.
    pub p_error_derailed: f64,
    pub weights: Weights,
}

/// The embedded profiles, by name.
pub const PROFILES: &[(&str, &str, &str)] = &[
    ("small", "data/policies/small.toml", include_str!("../../../../data/policies/small.toml")),
    ("large", "data/policies/large.toml", include_str!("../../../../data/policies/large.toml")),
];

impl Profile {
    /// The probabilities, by name, in file order (what the fit varies).
    pub const PROBABILITIES: [&'static str; 7] = [
        "p_rule_slip",
        "p_blind",
        "p_persist",
        "p_persist_per_stage",
        "p_ignore_failure",
        "p_error",
        "p_error_derailed",
    ];

    /// Parses a profile file; errors name the file and line.
    pub fn parse(file: &str, text: &str) -> Result<Profile> {
        let p: Profile = toml::from_str(text).map_err(|e| {
            let line = e.span().map_or(1, |s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            Error::Usage(format!("{file}:{line}: {}", e.message().lines().next().unwrap_or("malformed TOML")))
        })?;
        p.validate().map_err(|e| Error::Usage(format!("{file}: {e}")))?;
        Ok(p)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(format!("profile name {:?} must be letters, digits, - or _", self.name));
        }
        for name in Profile::PROBABILITIES {
            let v = self.get(name);
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} = {v} is not a probability"));
            }
        }
        if self.weights.as_array().iter().all(|&w| w == 0) {
            return Err("the error kind weights are all zero".into());
        }
        Ok(())
    }

    /// An embedded profile by name (`small`, `large`).
    pub fn embedded(name: &str) -> Option<Profile> {
        static CACHE: OnceLock<Vec<Profile>> = OnceLock::new();
        let all = CACHE.get_or_init(|| {
            PROFILES.iter().map(|(_, file, text)| Profile::parse(file, text).expect("embedded profile")).collect()
        });
        PROFILES.iter().position(|(n, _, _)| *n == name).map(|i| all[i].clone())
    }

    /// The embedded `small` profile (the paper's 4B rollout policy).
    pub fn small() -> Profile {
        Profile::embedded("small").expect("embedded")
    }

    /// The embedded `large` profile (the paper's 20B expert).
    pub fn large() -> Profile {
        Profile::embedded("large").expect("embedded")
    }

    /// An embedded profile by name, or a profile file by path.
    pub fn load(name_or_path: &str) -> Result<Profile> {
        if let Some(p) = Profile::embedded(name_or_path) {
            return Ok(p);
        }
        let path = Path::new(name_or_path);
        if path.extension().is_some_and(|e| e == "toml") || name_or_path.contains('/') {
            let text =
                std::fs::read_to_string(path).map_err(|e| Error::Usage(format!("profile {name_or_path}: {e}")))?;
            return Profile::parse(name_or_path, &text);
        }
        Err(Error::Usage(format!(
            "unknown noisy-oracle profile {name_or_path:?} (known: small, large, or a .toml file)"
        )))
    }

    /// One probability by name (`PROBABILITIES`).
    pub fn get(&self, name: &str) -> f64 {
        match name {
            "p_rule_slip" => self.p_rule_slip,
            "p_blind" => self.p_blind,
            "p_persist" => self.p_persist,
            "p_persist_per_stage" => self.p_persist_per_stage,
            "p_ignore_failure" => self.p_ignore_failure,
            "p_error" => self.p_error,
            "p_error_derailed" => self.p_error_derailed,
            other => panic!("no profile probability {other:?}"),
        }
    }

    /// Sets one probability by name (`PROBABILITIES`).
    pub fn set(&mut self, name: &str, v: f64) {
        let slot = match name {
            "p_rule_slip" => &mut self.p_rule_slip,
            "p_blind" => &mut self.p_blind,
            "p_persist" => &mut self.p_persist,
            "p_persist_per_stage" => &mut self.p_persist_per_stage,
            "p_ignore_failure" => &mut self.p_ignore_failure,
            "p_error" => &mut self.p_error,
            "p_error_derailed" => &mut self.p_error_derailed,
            other => panic!("no profile probability {other:?}"),
        };
        *slot = v;
    }

    /// The profile as a TOML file, `header` (comment lines) first.
    pub fn to_toml(&self, header: &str) -> String {
        let body = toml::to_string(self).expect("a profile serializes");
        let mut out = String::new();
        for line in header.lines() {
            out.push_str(if line.is_empty() { "#" } else { "# " });
            out.push_str(line);
            out.push('\n');
        }
        out.push('\n');
        out.push_str(&body);
        out
    }

    /// The chance of a misconception at a decision of stage `j`.
    pub fn p_persist_at(&self, j: u32) -> f64 {
        (self.p_persist + self.p_persist_per_stage * j as f64).clamp(0.0, 1.0)
    }
}

/// The error kinds of the noisy oracle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// Proceeding after a failed tool call as if it had succeeded (only
    /// right after one; not in `ALL`, it has its own probability).
    IgnoredFailure,
    /// Output that does not parse (truncated tool-call JSON).
    Unparseable,
    /// A tool name the interface does not have.
    InvalidToolName,
    /// An argument name the tool does not have.
    InvalidArgument,
    /// An object that is not in the current state.
    UnknownObject,
    /// Ending the turn with text although a tool call is needed.
    MissingCall,
    /// A well-formed call of a random tool on a random entity: usually a
    /// rule violation or an out-of-order step.
    WrongCall,
    /// Text that contradicts the request (refusing what is possible).
    ContradictingText,
}

impl ErrorKind {
    /// The generic kinds, in the order of `Weights::as_array`.
    pub const ALL: [ErrorKind; 7] = [
        ErrorKind::Unparseable,
        ErrorKind::InvalidToolName,
        ErrorKind::InvalidArgument,
        ErrorKind::UnknownObject,
        ErrorKind::MissingCall,
        ErrorKind::WrongCall,
        ErrorKind::ContradictingText,
    ];
}

/// A decision's identity for persistent draws: 64 bits of blake3 over the
/// expert's move as canonical JSON.
fn decision_key(expert: &Action) -> u64 {
    let json = magma_schemas::canonical_json(&serde_json::to_value(expert).expect("an action serializes"));
    let h = blake3::hash(json.as_bytes());
    u64::from_le_bytes(h.as_bytes()[..8].try_into().expect("8 bytes"))
}

pub struct NoisyOracle {
    pub profile: Profile,
}

impl NoisyOracle {
    /// A stream drawn once per (task seed, profile, `what`, stage).
    fn stage_rng(&self, world: &World, what: &str) -> Rng {
        let label = format!("{what}/{}", self.profile.name);
        Rng::derived(derive_seed(world.spec().seed(), &label, 0), "stage", world.stage() as u64)
    }

    /// The rule slip this profile makes in the world's current stage, if
    /// any: a function of (task seed, profile, stage) only.
    pub fn rule_slip(&self, world: &World) -> Option<RuleSlip> {
        let slips = world.rule_slips();
        if slips.is_empty() || world.done() {
            return None;
        }
        let mut rng = self.stage_rng(world, "rule_slip");
        rng.chance(self.profile.p_rule_slip).then(|| *rng.pick(slips))
    }

    /// Whether this profile ignores every failed execution of the world's
    /// current stage: a function of (task seed, profile, stage) only.
    pub fn blind(&self, world: &World) -> bool {
        self.profile.p_blind > 0.0 && !world.done() && self.stage_rng(world, "blind").chance(self.profile.p_blind)
    }

    /// The misconception this profile holds about the decision whose
    /// correct move is `expert` in the world's current stage, with the
    /// stream its wrong action is drawn from: a function of (task seed,
    /// profile, stage, decision) only.
    pub fn misconception(&self, world: &World, expert: &Action) -> Option<(ErrorKind, Rng)> {
        let p = self.profile.p_persist_at(world.stage());
        if p <= 0.0 || world.done() {
            return None;
        }
        let mut rng = Rng::derived(self.stage_rng(world, "persist").next_u64(), "decision", decision_key(expert));
        if !rng.chance(p) {
            return None;
        }
        let k = rng.weighted(&self.profile.weights.as_array()).expect("validated: a positive weight");
        Some((ErrorKind::ALL[k], rng))
    }

    /// The error of one sample, if any: ignoring the failure first (only
    /// right after a failed call, so other states draw as before), then
    /// the generic kinds, more likely once the stage has gone wrong.
    pub fn kind(&self, after_failure: bool, derailed: bool, rng: &mut Rng) -> Option<ErrorKind> {
        if after_failure && rng.chance(self.profile.p_ignore_failure) {
            return Some(ErrorKind::IgnoredFailure);
        }
        let p = if derailed { self.profile.p_error_derailed } else { self.profile.p_error };
        if rng.chance(p) {
            let k = rng.weighted(&self.profile.weights.as_array()).expect("validated: a positive weight");
            return Some(ErrorKind::ALL[k]);
        }
        None
    }

    fn err(&self, kind: ErrorKind, req: &PolicyRequest<'_>, expert: &Action, rng: &mut Rng) -> Action {
        let call = expert.tool_call().cloned();
        match kind {
            ErrorKind::IgnoredFailure => req.world.expert_ignoring_failure().unwrap_or_else(|| expert.clone()),
            ErrorKind::Unparseable => {
                let raw = render_raw(expert);
                let cut = raw.len() * 2 / 3;
                let mut cut = cut.max(1).min(raw.len());
                while !raw.is_char_boundary(cut) {
                    cut -= 1;
                }
                Action::Malformed { raw: format!("<tool_call>{}", &raw[..cut]) }
            }
            ErrorKind::InvalidToolName => match call {
                Some(c) => {
                    Action::Turn { text: String::new(), call: Some(ToolCall { name: format!("{}_now", c.name), ..c }) }
                }
                None => random_call(req, rng),
            },
            ErrorKind::InvalidArgument => match call {
                Some(mut c) if !c.arguments.is_empty() => {
                    let (k, v) = c.arguments.iter().next().map(|(k, v)| (k.clone(), v.clone())).expect("non-empty");
                    c.arguments.remove(&k);
                    c.arguments.insert(format!("{k}_value"), v);
                    Action::Turn { text: String::new(), call: Some(c) }
                }
                _ => random_call(req, rng),
            },
            ErrorKind::UnknownObject => match call {
                Some(mut c) if c.arguments.values().any(Value::is_string) => {
                    let k =
                        c.arguments.iter().find(|(_, v)| v.is_string()).map(|(k, _)| k.clone()).expect("string arg");
                    c.arguments.insert(k, json!("item_unknown"));
                    Action::Turn { text: String::new(), call: Some(c) }
                }
                _ => random_call(req, rng),
            },
            ErrorKind::MissingCall => Action::text("Done."),
            ErrorKind::WrongCall => random_call(req, rng),
            ErrorKind::ContradictingText => Action::text("Sorry, I cannot do that with the current rules."),
        }
    }
}

/// A schema-valid call of a random tool with arguments drawn from the
/// task's entity names.
fn random_call(req: &PolicyRequest<'_>, rng: &mut Rng) -> Action {
    random_tool_call(req.world, req.tools, rng)
}

impl Policy for NoisyOracle {
    fn model(&self) -> String {
        format!("noisy-oracle:{}", self.profile.name)
    }

    fn params(&self) -> Option<Value> {
        Some(serde_json::to_value(&self.profile).expect("a profile serializes"))
    }

    fn sample(&self, req: &PolicyRequest<'_>, n: usize, seed: u64) -> Vec<Sample> {
        let world = req.world;
        // Persistent errors replace the expert's move for every sample: a
        // slipped rule, then blindness to a failed call, then a
        // misconception about the decision.
        let correct = world.expert_action();
        let slipped = self.rule_slip(world).and_then(|slip| world.expert_with_rule_error(slip));
        let ignoring = world.expert_ignoring_failure();
        let persistent = match (slipped, &ignoring) {
            (Some(a), _) => Some(a),
            (None, Some(a)) if self.blind(world) => Some(a.clone()),
            _ => self.misconception(world, &correct).map(|(k, mut rng)| self.err(k, req, &correct, &mut rng)),
        };
        let expert = persistent.unwrap_or(correct);
        let derailed = world.trace().iter().any(|r| r.error.is_some() || !r.valid);
        (0..n)
            .map(|i| {
                let mut rng = Rng::derived(seed, "sample", i as u64);
                let kind = self.kind(ignoring.is_some(), derailed, &mut rng);
                let action = match kind {
                    None => expert.clone(),
                    Some(k) => self.err(k, req, &expert, &mut rng),
                };
                Sample::from_raw(render_raw(&action))
            })
            .collect()
    }
}

/// A schema-valid call of a random tool with arguments drawn from the task's
/// entity names: a plausible-looking but (usually) useless proposal.
pub fn random_tool_call(world: &World, tools: &[ToolSpec], rng: &mut Rng) -> Action {
    let names: Vec<String> = world.spec().interface().names.values().cloned().collect();
    let tool = rng.pick(tools).clone();
    let mut args = Map::new();
    for p in &tool.params {
        if !p.required && rng.chance(0.5) {
            continue;
        }
        let pick = |rng: &mut Rng| if names.is_empty() { "x".to_string() } else { rng.pick(&names).clone() };
        let v = match p.ty {
            ParamType::Str => json!(pick(rng)),
            ParamType::Int => json!(rng.range(1, 3)),
            ParamType::ListStr => json!([pick(rng), pick(rng)]),
            ParamType::DictStr => json!({ pick(rng): pick(rng) }),
        };
        args.insert(p.name.clone(), v);
    }
    Action::Turn { text: String::new(), call: Some(ToolCall { name: tool.name, arguments: args }) }
}

#[cfg(test)]
mod tests;
