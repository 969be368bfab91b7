//! Policies: a policy maps (history, observation, tools) to sampled actions.
//! The built-in `noisy-oracle:<profile>` stands in for an LLM: it reads the
//! privileged state, takes the scenario expert's action, and errs with the
//! probabilities of its profile. Its output goes through the same raw-text
//! path a served model's would (`<tool_call>` text, parsed by
//! `chat::parse_raw`), so malformed output is logged whole and becomes a
//! format failure.
//!
//! The error model: first the paper's most frequent decision error, ignoring
//! failed execution feedback. Right after a tool call whose feedback
//! reported `Failed` (a failed grasp, an unreachable object, a partial
//! delivery), the policy proceeds as if it had succeeded
//! (`World::expert_ignoring_failure`: a put with nothing held, starting the
//! machine without a capsule, "done" after a partial delivery) with the
//! profile's `p_ignore_failure`. Otherwise, generic interface and decision
//! errors with `p_error`.
//!
//! Rule slips are persistent: for each stage of a task the profile decides
//! once, from the task seed, the profile and the stage index (never the
//! sample seed), whether the policy misremembers a rule of that stage
//! (`p_rule_slip`) and which of the scenario's slips it makes
//! (`Scenario::rule_slips`, uniformly): forgetting or misapplying a rule,
//! keeping a one-shot exception, the wrong order, text that contradicts the
//! rules. At the decision the slipped rule governs
//! (`World::expert_with_rule_error`) every sample takes the slipped move
//! instead of the expert's, on every retry of the stage and on every branch
//! through it, so retrying from the stage start does not get past it; a
//! correction at that step does. Generic errors are drawn on top of the
//! slipped move as on the expert's.
//!
//! | probability | small (weak 4B) | large (20B expert) | where |
//! |---|---|---|---|
//! | `p_ignore_failure` | 0.5 | 0.1 | right after a call whose feedback reported `Failed` |
//! | `p_rule_slip` | 0.3 | 0.1 | per stage of a task, fixed for the task |
//! | `p_error` | 0.20 | 0.05 | per sample, any other state |
//! | weights (unparseable, tool name, argument, unknown object, missing call, wrong call, contradicting text) | 2 2 2 2 3 6 1 | 1 1 1 1 2 3 1 | kind of a generic error |

use magma_replay::rng::derive_seed;
use magma_replay::{Rng, RuleSlip, World};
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
    /// What went over the wire, for a served model (logged whole).
    pub exchange: Option<crate::openai::Exchange>,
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
    /// A served model's endpoint health (`health`): a campaign stops when
    /// it is down.
    fn health(&self) -> Option<&crate::health::Health> {
        None
    }
}

/// Error probabilities of a noisy-oracle profile.
#[derive(Clone, Debug, PartialEq)]
pub struct Profile {
    pub name: &'static str,
    /// Probability of ignoring the failure, right after a tool call whose
    /// execution failed; drawn first, before the generic error.
    pub p_ignore_failure: f64,
    /// Probability that the policy misremembers a rule of a stage: drawn
    /// once per (task, profile, stage), see the module doc.
    pub p_rule_slip: f64,
    /// Probability that a turn carries a generic error.
    pub p_error: f64,
    /// Relative weights of the generic error kinds, in `ErrorKind::ALL` order.
    pub weights: [u32; 7],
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
    /// The generic kinds, in the order of `Profile::weights`.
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

/// Chance that the small profile ignores a failed tool call: close to the
/// paper's weak 4B rollout policy, whose most frequent error this is.
pub const SMALL_P_IGNORE_FAILURE: f64 = 0.5;
/// Chance that the large profile ignores a failed tool call: close to the
/// 20B expert, which mostly reads the feedback.
pub const LARGE_P_IGNORE_FAILURE: f64 = 0.1;

/// Chance that the small profile misremembers a rule of a stage.
pub const SMALL_P_RULE_SLIP: f64 = 0.3;
/// Chance that the large profile misremembers a rule of a stage.
pub const LARGE_P_RULE_SLIP: f64 = 0.1;

/// Close to a weak 4B rollout policy: ignores half of the failed tool calls;
/// misremembers a rule in about one stage in three; otherwise about one turn
/// in five goes wrong, mostly decision errors.
pub const SMALL: Profile = Profile {
    name: "small",
    p_ignore_failure: SMALL_P_IGNORE_FAILURE,
    p_rule_slip: SMALL_P_RULE_SLIP,
    p_error: 0.20,
    weights: [2, 2, 2, 2, 3, 6, 1],
};
/// Close to a 20B expert: ignores one failed tool call in ten; misremembers
/// a rule in one stage in ten; otherwise about one turn in twenty goes wrong.
pub const LARGE: Profile = Profile {
    name: "large",
    p_ignore_failure: LARGE_P_IGNORE_FAILURE,
    p_rule_slip: LARGE_P_RULE_SLIP,
    p_error: 0.05,
    weights: [1, 1, 1, 1, 2, 3, 1],
};

pub struct NoisyOracle {
    pub profile: Profile,
}

impl NoisyOracle {
    /// The rule slip this profile makes in the world's current stage, if
    /// any: a function of (task seed, profile, stage) only.
    pub fn rule_slip(&self, world: &World) -> Option<RuleSlip> {
        let slips = world.rule_slips();
        if slips.is_empty() || world.done() {
            return None;
        }
        let label = format!("rule_slip/{}", self.profile.name);
        let mut rng = Rng::derived(derive_seed(world.spec().seed(), &label, 0), "stage", world.stage() as u64);
        rng.chance(self.profile.p_rule_slip).then(|| *rng.pick(slips))
    }

    /// The error of one sample, if any: ignoring the failure first (only
    /// right after a failed call, so other states draw as before), then
    /// the generic kinds.
    pub fn kind(&self, after_failure: bool, rng: &mut Rng) -> Option<ErrorKind> {
        if after_failure && rng.chance(self.profile.p_ignore_failure) {
            return Some(ErrorKind::IgnoredFailure);
        }
        if rng.chance(self.profile.p_error) {
            let k = rng.weighted(&self.profile.weights).expect("weights are positive");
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
        // A slipped rule replaces the expert's move for every sample.
        let slipped = self.rule_slip(req.world).and_then(|slip| req.world.expert_with_rule_error(slip));
        let expert = slipped.unwrap_or_else(|| req.world.expert_action());
        let ignoring = req.world.expert_ignoring_failure();
        (0..n)
            .map(|i| {
                let mut rng = Rng::derived(seed, "sample", i as u64);
                let kind = self.kind(ignoring.is_some(), &mut rng);
                let action = match kind {
                    None => expert.clone(),
                    Some(k) => self.err(k, req, &expert, &mut rng),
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
        s if crate::openai::Endpoint::is_spec(s) => Ok(Box::new(crate::openai::OpenAiPolicy::parse(s)?)),
        other => Err(Error::Usage(format!(
            "unknown policy {other:?} (known: noisy-oracle:small, noisy-oracle:large, openai:<base-url>#<model>)"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use magma_replay::testing::generated;
    use magma_schemas::{FeedbackStatus, ScenarioId};

    use super::*;

    /// Samples drawn at each state in the rate tests.
    const SAMPLES: usize = 1000;

    /// The first state of a generated Color Sorting task right after the
    /// expert's take failed (`grasp_failed`).
    fn after_failed_grasp() -> World {
        for seed in 0..100 {
            let mut w = World::new(generated(ScenarioId::ColorSorting, seed, None, 20));
            while !w.done() {
                let out = w.step(&w.expert_action());
                let fb = out.feedback.filter(|_| out.closed.is_none());
                if fb.is_some_and(|f| f.status == FeedbackStatus::Failed && f.code == "grasp_failed") {
                    return w;
                }
            }
        }
        panic!("no failed grasp over 100 seeds");
    }

    /// How many of `SAMPLES` samples are the ignoring move, and how many
    /// draws `kind` tags `IgnoredFailure`, for `profile` at `world`.
    fn ignored(profile: Profile, world: &World, seed: u64) -> (usize, usize) {
        let policy = NoisyOracle { profile };
        let tools = world.spec().surface_tools();
        let req = PolicyRequest { world, messages: &[], tools: &tools };
        let ignoring = world.expert_ignoring_failure().map(|a| parse_raw(&render_raw(&a)).expect("renders"));
        let samples = policy.sample(&req, SAMPLES, seed);
        let as_action = samples.iter().filter(|s| Some(&s.action) == ignoring.as_ref()).count();
        let tagged = (0..SAMPLES)
            .filter(|i| {
                let mut rng = Rng::derived(seed, "sample", *i as u64);
                policy.kind(ignoring.is_some(), &mut rng) == Some(ErrorKind::IgnoredFailure)
            })
            .count();
        (as_action, tagged)
    }

    #[test]
    fn small_profile_ignores_about_half_of_the_failed_calls() {
        let w = after_failed_grasp();
        let a = w.expert_ignoring_failure().expect("a failed grasp can be ignored");
        let name = a.tool_call().map(|c| c.name.clone()).expect("a call");
        let tool = w.spec().interface().tools.iter().find(|t| t.name == name).expect("a surface tool");
        assert_eq!(tool.canonical, "put_to_box");
        assert!(!w.valid(&a));
        let (as_action, tagged) = ignored(SMALL, &w, 7);
        // Seeded: exact counts. About SMALL_P_IGNORE_FAILURE * SAMPLES are
        // tagged; one generic wrong call happens to be the same put.
        assert_eq!((as_action, tagged), (523, 522));
        assert!((tagged as f64 / SAMPLES as f64 - SMALL_P_IGNORE_FAILURE).abs() < 0.05);
        assert!(as_action >= tagged);
    }

    #[test]
    fn large_profile_ignores_about_one_failed_call_in_ten() {
        let w = after_failed_grasp();
        let (_, tagged) = ignored(LARGE, &w, 7);
        assert_eq!(tagged, 98);
        assert!((tagged as f64 / SAMPLES as f64 - LARGE_P_IGNORE_FAILURE).abs() < 0.03);
    }

    #[test]
    fn no_ignoring_without_a_failed_call() {
        let w = World::new(generated(ScenarioId::ColorSorting, 0, None, 20));
        assert!(w.expert_ignoring_failure().is_none());
        assert_eq!(ignored(SMALL, &w, 7), (0, 0));
    }

    /// A state of a generated task where `profile` slips on a rule and the
    /// slip bears on the next decision.
    fn slipping_state(profile: &Profile, scenario: ScenarioId) -> (World, RuleSlip) {
        let policy = NoisyOracle { profile: profile.clone() };
        for seed in 0..200 {
            let mut w = World::new(generated(scenario, seed, None, 30));
            while !w.done() {
                if let Some(slip) = policy.rule_slip(&w).filter(|s| w.expert_with_rule_error(*s).is_some()) {
                    return (w, slip);
                }
                let a = w.expert_action();
                w.step(&a);
            }
        }
        panic!("{scenario}: no slip over 200 seeds");
    }

    #[test]
    fn a_rule_slip_is_the_same_on_every_retry() {
        // Without generic errors, every sample of every seed (a retry samples
        // with its own seed) takes the slipped move.
        let profile = Profile { p_error: 0.0, ..SMALL };
        for scenario in ScenarioId::ALL {
            let (w, slip) = slipping_state(&profile, scenario);
            let slipped = w.expert_with_rule_error(slip).map(|a| parse_raw(&render_raw(&a)).expect("renders"));
            assert_ne!(slipped.as_ref(), Some(&w.expert_action()), "{scenario}");
            let policy = NoisyOracle { profile: profile.clone() };
            let tools = w.spec().surface_tools();
            let req = PolicyRequest { world: &w, messages: &[], tools: &tools };
            for seed in 0..10 {
                for s in policy.sample(&req, 4, seed) {
                    assert_eq!(Some(&s.action), slipped.as_ref(), "{scenario} seed {seed} {slip:?}");
                }
            }
        }
    }

    #[test]
    fn rule_slips_are_drawn_per_task_profile_and_stage() {
        // The rate over stages is the profile's, and the draw depends on the
        // task seed and stage alone: the same on a world replayed anew.
        for (profile, p) in [(SMALL, SMALL_P_RULE_SLIP), (LARGE, LARGE_P_RULE_SLIP)] {
            let policy = NoisyOracle { profile };
            let (mut stages, mut slips) = (0, 0);
            for seed in 0..300 {
                let spec = generated(ScenarioId::WarehouseSorting, seed, None, 30);
                let mut w = World::new(spec.clone());
                while !w.done() {
                    let j = w.stage();
                    let slip = policy.rule_slip(&w);
                    stages += 1;
                    slips += slip.is_some() as u32;
                    while !w.done() && w.stage() == j {
                        assert_eq!(policy.rule_slip(&w), slip, "the slip holds for the whole stage");
                        let a = w.expert_action();
                        w.step(&a);
                    }
                }
                let fresh = World::new(spec);
                assert_eq!(policy.rule_slip(&fresh), policy.rule_slip(&World::new(fresh.spec().clone())));
            }
            let rate = slips as f64 / stages as f64;
            assert!((rate - p).abs() < 0.03, "{}: {rate} over {stages} stages", policy.profile.name);
        }
    }
}
