//! Policies: a policy maps (history, observation, tools) to sampled actions.
//! The built-in `noisy-oracle:<profile>` stands in for an LLM: it reads the
//! privileged state, takes the scenario expert's action, and errs with the
//! probabilities of its profile. Its output goes through the same raw-text
//! path a served model's would (`<tool_call>` text, parsed by
//! `chat::parse_raw`), so malformed output is logged whole and becomes a
//! format failure.
//!
//! This is the first version of the error model (generic interface and
//! decision errors); the collectors issue completes it.

use magma_replay::{Rng, World};
use magma_schemas::chat::{ChatMessage, parse_raw, render_raw};
use magma_schemas::{Action, ParamType, ToolCall, ToolSpec};
use serde_json::{Map, Value, json};

use crate::error::{Error, Result};

/// What a policy sees. Stand-ins may read `world` (privileged); a served
/// model only gets `messages` and `tools`.
pub struct PolicyRequest<'a> {
    pub world: &'a World,
    pub messages: &'a [ChatMessage],
    pub tools: &'a [ToolSpec],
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
}

impl Sample {
    /// Parses raw model text into an action; unparseable text is kept as a
    /// malformed action.
    pub fn from_raw(raw: String) -> Sample {
        let (action, parse_error) = match parse_raw(&raw) {
            Ok(a) => (a, None),
            Err(e) => (Action::Malformed { raw: raw.clone() }, Some(e)),
        };
        Sample { raw, action, parse_error, latency_ms: 0.0, prompt_tokens: None, completion_tokens: None }
    }
}

pub trait Policy: Send + Sync {
    /// The model name logged with every call.
    fn model(&self) -> String;
    /// `n` samples for one state; `seed` fixes them.
    fn sample(&self, req: &PolicyRequest<'_>, n: usize, seed: u64) -> Vec<Sample>;
}

/// Error probabilities of a noisy-oracle profile.
#[derive(Clone, Debug, PartialEq)]
pub struct Profile {
    pub name: &'static str,
    /// Probability that a turn carries an error at all.
    pub p_error: f64,
    /// Relative weights of the error kinds, in `ErrorKind::ALL` order.
    pub weights: [u32; 7],
}

/// The error kinds of the first version.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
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

/// Close to a weak 4B rollout policy: about one turn in five goes wrong,
/// mostly decision errors.
pub const SMALL: Profile = Profile { name: "small", p_error: 0.20, weights: [2, 2, 2, 2, 3, 6, 1] };
/// Close to a 20B expert: about one turn in twenty.
pub const LARGE: Profile = Profile { name: "large", p_error: 0.05, weights: [1, 1, 1, 1, 2, 3, 1] };

pub struct NoisyOracle {
    pub profile: Profile,
}

impl NoisyOracle {
    fn err(&self, kind: ErrorKind, req: &PolicyRequest<'_>, expert: &Action, rng: &mut Rng) -> Action {
        let call = expert.tool_call().cloned();
        match kind {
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
    let names: Vec<String> = req.world.spec().interface().names.values().cloned().collect();
    let tool = rng.pick(req.tools).clone();
    let mut args = Map::new();
    for p in &tool.params {
        if !p.required && rng.chance(0.5) {
            continue;
        }
        let name = || if names.is_empty() { "x".to_string() } else { names[0].clone() };
        let pick = |rng: &mut Rng| if names.is_empty() { name() } else { rng.pick(&names).clone() };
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

impl Policy for NoisyOracle {
    fn model(&self) -> String {
        format!("noisy-oracle:{}", self.profile.name)
    }

    fn sample(&self, req: &PolicyRequest<'_>, n: usize, seed: u64) -> Vec<Sample> {
        let expert = req.world.expert_action();
        (0..n)
            .map(|i| {
                let mut rng = Rng::derived(seed, "sample", i as u64);
                let action = if rng.chance(self.profile.p_error) {
                    let k = rng.weighted(&self.profile.weights).expect("weights are positive");
                    self.err(ErrorKind::ALL[k], req, &expert, &mut rng)
                } else {
                    expert.clone()
                };
                Sample::from_raw(render_raw(&action))
            })
            .collect()
    }
}

/// Parses a `--policy` value.
pub fn parse_policy(spec: &str) -> Result<Box<dyn Policy>> {
    match spec {
        "noisy-oracle:small" => Ok(Box::new(NoisyOracle { profile: SMALL })),
        "noisy-oracle:large" => Ok(Box::new(NoisyOracle { profile: LARGE })),
        other => Err(Error::Usage(format!("unknown policy {other:?} (known: noisy-oracle:small, noisy-oracle:large)"))),
    }
}
