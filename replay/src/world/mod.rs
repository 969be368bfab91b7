//! The task spec of any scenario and the `World` that runs it: the single
//! entry point the collectors, the lake and replay use.

use std::sync::{Arc, OnceLock};

use magma_schemas::{Action, FORMAT_VERSION, Observation, ObservationEvent, ScenarioId, StateHash, ToolSpec};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::data::{Data, DataError};
use crate::episode::{Episode, StageVerdict, StepOutcome, StepRecord};
use crate::interface::Interface;
use crate::perturb::{PerturbFamily, Perturbation};
use crate::rng::Rng;
use crate::scenario::{GenOptions, RuleSlip, Scenario, Stage};
use crate::scenarios::{ColorSorting, Delivery, Laundry, MakeCoffee, PressButton, Sorting, WarehouseSorting};

pub use crate::spec::Spec;

macro_rules! scenarios {
    ($($variant:ident),* $(,)?) => {
        /// A task spec of any scenario.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(tag = "scenario", rename_all = "snake_case")]
        pub enum TaskSpec {
            $($variant(Spec<$variant>),)*
        }

        $(impl From<Spec<$variant>> for TaskSpec {
            fn from(s: Spec<$variant>) -> TaskSpec { TaskSpec::$variant(s) }
        })*

        #[derive(Clone, Debug)]
        enum AnyEpisode {
            $($variant(Box<Episode<$variant>>),)*
        }

        macro_rules! with_spec {
            ($spec:expr, $s:ident => $body:expr) => {
                match $spec {
                    $(TaskSpec::$variant($s) => $body,)*
                }
            };
        }

        macro_rules! with_episode {
            ($world:expr, $s:ident, $e:ident, $S:ident => $body:expr) => {
                match (&*$world.spec, &$world.ep) {
                    $((TaskSpec::$variant($s), AnyEpisode::$variant($e)) => { type $S = $variant; $body })*
                    _ => unreachable!("spec and episode of different scenarios"),
                }
            };
        }

        macro_rules! with_episode_mut {
            ($world:expr, $s:ident, $e:ident, $S:ident => $body:expr) => {
                match (&*$world.spec, &mut $world.ep) {
                    $((TaskSpec::$variant($s), AnyEpisode::$variant($e)) => { type $S = $variant; $body })*
                    _ => unreachable!("spec and episode of different scenarios"),
                }
            };
        }

        fn start_episode(spec: &TaskSpec) -> AnyEpisode {
            match spec {
                $(TaskSpec::$variant(s) => AnyEpisode::$variant(Box::new(Episode::start(&s.setup, &s.stages, s.seed, s.injection))),)*
            }
        }

        /// Dispatches a generic function over the scenario of `id`.
        macro_rules! for_scenario {
            ($id:expr, $S:ident => $body:expr) => {
                match $id {
                    $(<$variant as Scenario>::ID => { type $S = $variant; $body })*
                }
            };
        }
    };
}

scenarios!(WarehouseSorting, MakeCoffee, ColorSorting, Laundry, Delivery, PressButton, Sorting);

fn build_spec<S: Scenario>(
    seed: u64,
    source: String,
    opts: &GenOptions,
    injection: bool,
    randomize: bool,
    data: &Data,
    built: (S::Setup, Vec<Stage<S::Request>>),
) -> Result<Spec<S>, DataError> {
    let (setup, stages) = built;
    let tools = S::tools();
    let names = S::entity_names(&setup);
    let interface = if randomize {
        let sd = data.scenario(S::ID)?;
        Interface::randomize(&tools, S::attribute_names(), &names, &sd.surface, &mut Rng::derived(seed, "interface", 0))
    } else {
        Interface::identity(&tools, S::attribute_names(), &names)
    };
    Ok(Spec { format: FORMAT_VERSION, seed, source, steps_cap: opts.steps_cap, injection, interface, setup, stages })
}

impl TaskSpec {
    /// A generated task: dynamic task building plus interface randomization,
    /// all from `seed`.
    pub fn generate(
        scenario: ScenarioId,
        seed: u64,
        opts: &GenOptions,
        injection: bool,
        data: &Data,
    ) -> Result<TaskSpec, DataError> {
        let source = match &opts.variant {
            Some(v) => format!("generated:{v}"),
            None => "generated".to_string(),
        };
        for_scenario!(scenario, S => {
            if let Some(v) = opts.variant.as_ref().filter(|v| !S::variants().contains(&v.as_str())) {
                let known = if S::variants().is_empty() { "none".to_string() } else { S::variants().join(", ") };
                return Err(DataError::UnknownVariant { scenario: scenario.name().into(), variant: v.clone(), known });
            }
            let sd = data.scenario(scenario)?;
            let built = S::generate(&mut Rng::derived(seed, "tasks", 0), sd, opts)?;
            let spec = build_spec::<S>(seed, source, opts, injection, true, data, built)?;
            Ok(TaskSpec::from(spec))
        })
    }

    /// An exact-task preset, with the paper's own names (no randomization).
    pub fn preset(
        scenario: ScenarioId,
        name: &str,
        seed: u64,
        injection: bool,
        data: &Data,
    ) -> Option<Result<TaskSpec, DataError>> {
        for_scenario!(scenario, S => {
            let sd = match data.scenario(scenario) { Ok(sd) => sd, Err(e) => return Some(Err(e)) };
            let built = S::preset(name, sd)?;
            let opts = GenOptions { steps_cap: 0, variant: None };
            Some(built.and_then(|b| {
                let steps: u32 = b.1.iter().map(|s| s.steps_min).sum();
                let opts = GenOptions { steps_cap: steps, ..opts };
                build_spec::<S>(seed, format!("preset:{name}"), &opts, injection, false, data, b).map(TaskSpec::from)
            }))
        })
    }

    pub fn preset_names(scenario: ScenarioId) -> &'static [&'static str] {
        for_scenario!(scenario, S => S::preset_names())
    }

    pub fn scenario(&self) -> ScenarioId {
        with_spec!(self, s => scenario_of(s))
    }

    pub fn seed(&self) -> u64 {
        with_spec!(self, s => s.seed)
    }

    pub fn stages_len(&self) -> usize {
        with_spec!(self, s => s.stages.len())
    }

    pub fn interface(&self) -> &Interface {
        with_spec!(self, s => &s.interface)
    }

    pub fn injection(&self) -> bool {
        with_spec!(self, s => s.injection)
    }

    /// The same task with perturbation injection switched on or off.
    pub fn with_injection(&self, on: bool) -> TaskSpec {
        let mut t = self.clone();
        with_spec!(&mut t, s => s.injection = on);
        t
    }

    /// The same task with the paper's own names (no interface randomization).
    pub fn with_identity_interface(&self) -> TaskSpec {
        let mut t = self.clone();
        with_spec!(&mut t, s => s.interface = identity_of(s));
        t
    }

    /// The instruction of stage `j` as the policy reads it.
    pub fn instruction(&self, j: usize) -> String {
        with_spec!(self, s => s.interface.surface_text(&s.stages[j].instruction))
    }

    pub fn steps_min(&self, j: usize) -> u32 {
        with_spec!(self, s => s.stages[j].steps_min)
    }

    /// The tools as the policy sees them.
    pub fn surface_tools(&self) -> Vec<ToolSpec> {
        with_spec!(self, s => s.interface.surface_tools(&tools_of(s)))
    }

    pub fn to_json(&self) -> Value {
        serde_json::to_value(self).expect("task spec serializes")
    }
}

fn scenario_of<S: Scenario>(_: &Spec<S>) -> ScenarioId {
    S::ID
}

fn identity_of<S: Scenario>(s: &Spec<S>) -> Interface {
    Interface::identity(&S::tools(), S::attribute_names(), &S::entity_names(&s.setup))
}

fn tools_of<S: Scenario>(_: &Spec<S>) -> Vec<ToolSpec> {
    S::tools()
}

/// `S::tools()`, built once per process: every step reads the tool list,
/// which is a constant of the scenario (names, descriptions, JSON schemas).
fn cached_tools<S: Scenario>() -> &'static [ToolSpec] {
    static TOOLS: [OnceLock<Vec<ToolSpec>>; ScenarioId::ALL.len()] = [const { OnceLock::new() }; ScenarioId::ALL.len()];
    TOOLS[S::ID as usize].get_or_init(S::tools)
}

/// Static description of a scenario, for `magma scenarios`.
#[derive(Clone, Debug, Serialize)]
pub struct ScenarioInfo {
    pub id: ScenarioId,
    pub title: &'static str,
    pub tools: Vec<ToolSpec>,
    pub rule_families: Vec<(&'static str, &'static str)>,
    pub perturbations: Vec<PerturbFamily>,
    pub attributes: Vec<&'static str>,
    pub presets: Vec<&'static str>,
    pub variants: Vec<&'static str>,
    pub physics: bool,
}

pub fn scenario_info(id: ScenarioId) -> ScenarioInfo {
    for_scenario!(id, S => ScenarioInfo {
        id,
        title: id.title(),
        tools: S::tools(),
        rule_families: S::rule_families().to_vec(),
        perturbations: S::perturbation_families().to_vec(),
        attributes: S::attribute_names().to_vec(),
        presets: S::preset_names().to_vec(),
        variants: S::variants().to_vec(),
        physics: matches!(id, ScenarioId::ColorSorting | ScenarioId::Laundry | ScenarioId::Sorting),
    })
}

/// A running task: `s = (w, z, k)` plus the stage bookkeeping. Cloning it is
/// a snapshot (the physics world is part of `w`).
#[derive(Clone, Debug)]
pub struct World {
    spec: Arc<TaskSpec>,
    ep: AnyEpisode,
}

impl World {
    /// `s^0` with the first instruction delivered.
    pub fn new(spec: Arc<TaskSpec>) -> World {
        let ep = start_episode(&spec);
        World { spec, ep }
    }

    pub fn spec(&self) -> &Arc<TaskSpec> {
        &self.spec
    }

    /// The one transition function.
    pub fn step(&mut self, action: &Action) -> StepOutcome {
        with_episode_mut!(self, s, e, S => {
            e.step(action, &s.stages, cached_tools::<S>(), &s.interface, s.seed, s.injection)
        })
    }

    /// `valid(a, z)`: privileged.
    pub fn valid(&self, action: &Action) -> bool {
        with_episode!(self, s, e, S => e.valid(action, cached_tools::<S>(), &s.interface))
    }

    pub fn done(&self) -> bool {
        with_episode!(self, _s, e, _S => e.done)
    }

    /// Index of the active stage (the number of stages once done).
    pub fn stage(&self) -> u32 {
        with_episode!(self, _s, e, _S => e.stage)
    }

    pub fn stage_steps(&self) -> u32 {
        with_episode!(self, _s, e, _S => e.stage_steps)
    }

    pub fn steps_budget(&self) -> u32 {
        with_episode!(self, _s, e, _S => e.steps_budget)
    }

    pub fn perturbations(&self) -> &[Perturbation] {
        with_episode!(self, _s, e, _S => e.perts.schedule.as_slice())
    }

    pub fn verdicts(&self) -> &[StageVerdict] {
        with_episode!(self, _s, e, _S => &e.verdicts)
    }

    /// This state as a coach imagines its future: the same state, with the
    /// rest of the active stage executed nominally (its perturbation
    /// schedule dropped; the budget it granted kept). For the unexecuted
    /// repairs of `autotraj`, whose coach writes a corrected trajectory
    /// without running it; never a state of the tree.
    pub fn imagined(&self) -> World {
        let mut w = self.clone();
        with_episode_mut!(w, _s, e, _S => {
            e.perts.schedule = Arc::new(Vec::new());
        });
        w
    }

    /// The steps of the active stage so far.
    pub fn trace(&self) -> &[Arc<StepRecord>] {
        with_episode!(self, _s, e, _S => &e.trace)
    }

    /// `k` in surface names.
    pub fn attributes(&self) -> serde_json::Map<String, Value> {
        with_episode!(self, s, e, S => S::attributes(&e.world, &s.interface))
    }

    /// The observation opening the current stage (after `new` or a closing step).
    pub fn instruction_observation(&self) -> Observation {
        let event = if self.done() {
            ObservationEvent::End
        } else {
            let j = self.stage();
            ObservationEvent::Instruction { stage: j, text: self.spec.instruction(j as usize) }
        };
        Observation { attributes: self.attributes(), event }
    }

    /// The observation that follows a step's outcome.
    pub fn observation_after(&self, outcome: &StepOutcome) -> Observation {
        match (&outcome.closed, &outcome.feedback) {
            (None, Some(fb)) => Observation {
                attributes: self.attributes(),
                event: ObservationEvent::Feedback { feedback: fb.clone() },
            },
            _ => self.instruction_observation(),
        }
    }

    /// The privileged oracle's next action, in surface names.
    pub fn expert_action(&self) -> Action {
        with_episode!(self, s, e, _S => {
            let m = e.expert();
            Action::Turn {
                text: s.interface.surface_text(&m.text),
                call: m.call.as_ref().map(|c| s.interface.surface_call(c)),
            }
        })
    }

    /// What a policy does when it ignores the failure of the last tool call
    /// (the expert's next action had that call succeeded), in surface names;
    /// `None` unless the stage's last step was a call whose feedback
    /// reported `Failed`. Privileged.
    pub fn expert_ignoring_failure(&self) -> Option<Action> {
        with_episode!(self, s, e, _S => {
            e.expert_ignoring_failure().map(|m| Action::Turn {
                text: s.interface.surface_text(&m.text),
                call: m.call.as_ref().map(|c| s.interface.surface_call(c)),
            })
        })
    }

    /// The rule slips the task's scenario admits.
    pub fn rule_slips(&self) -> &'static [RuleSlip] {
        with_episode!(self, _s, _e, S => S::rule_slips())
    }

    /// What a policy that makes `slip` does next, in surface names; `None`
    /// where the slip does not bear on the next decision. Privileged.
    pub fn expert_with_rule_error(&self, slip: RuleSlip) -> Option<Action> {
        with_episode!(self, s, e, _S => {
            e.expert_with_rule_error(slip).map(|m| Action::Turn {
                text: s.interface.surface_text(&m.text),
                call: m.call.as_ref().map(|c| s.interface.surface_call(c)),
            })
        })
    }

    /// `z = (goal, rules)` and the perturbations: privileged, never shown to
    /// the policy.
    pub fn latent(&self) -> Value {
        with_episode!(self, _s, e, S => serde_json::json!({
            "stage": e.stage,
            "latent": S::latent(&e.world, &e.goal),
            "perturbations": e.perts.schedule,
            "steps_budget": e.steps_budget,
        }))
    }

    /// The canonical encoding the state hash is computed from: the task seed
    /// (`u64`, little-endian), then the episode in the type-tagged binary
    /// encoding of `hash.rs`.
    pub fn canonical_bytes(&self) -> Vec<u8> {
        with_episode!(self, s, e, _S => crate::hash::encode(&s.seed.to_le_bytes(), &**e))
    }

    /// The stable 128-bit state hash: blake3 of the canonical encoding,
    /// streamed into the hasher (the bytes are never materialized).
    pub fn hash(&self) -> StateHash {
        with_episode!(self, s, e, _S => crate::hash::hash_value(&s.seed.to_le_bytes(), &**e))
    }

    /// The number of actions folded from the root to reach this state: the
    /// steps of every closed stage plus those of the active one.
    pub fn depth(&self) -> usize {
        with_episode!(self, _s, e, _S => {
            let closed: usize = e.verdicts.iter().map(|v| v.steps as usize).sum();
            closed + if e.done { 0 } else { e.stage_steps as usize }
        })
    }
}

/// `replay(task spec, actions)`: the state reached by folding `actions`
/// through the transition function.
pub fn replay(spec: Arc<TaskSpec>, actions: &[Action]) -> World {
    let mut w = World::new(spec);
    for a in actions {
        w.step(a);
    }
    w
}

/// Actions between checkpoints within a stage, by default: `checkpoints`
/// snapshots every stage start and every `CHECKPOINT_EVERY`-th state into a
/// stage. Replay to a node then costs one clone, at most
/// `CHECKPOINT_EVERY - 1` transitions and the hash, and the checkpoints of a
/// path of `d` actions hold about `d / CHECKPOINT_EVERY + stages` worlds.
/// Chosen by measurement (`benches/spacing.rs`, instructions per node over
/// depths 1 to 18 of expert paths): a transition costs about 18k
/// instructions (symbolic) and millions (physics: a rapier settle), a clone
/// plus drop about 1.3k (symbolic: what no step changes is shared, see
/// `Episode`), the hash about 13k, and a world about 0.5 KiB to 1.7 KiB
/// (physics) of canonical encoding. k = 1 gave 12.7k and 44k instructions
/// per node, k = 2 19.8k (symbolic) and 1.3M (physics, before the sharing),
/// stage starts only 29.4k and 7.6M, for 2x and 3.4x the worlds held (which
/// now share their unchanging parts). Time wins: every state on the path is
/// kept.
pub const CHECKPOINT_EVERY: u32 = 1;

/// A snapshot of a world reached by folding a path from the root, with the
/// number of actions folded. Replay to a node below it restores the snapshot
/// and folds only the actions since, instead of the whole path from the
/// root: the world is the whole state (the stage's perturbations were drawn
/// at its start and are part of it), so the fold is exact. A snapshot is a
/// clone, which shares with the world it was taken from every part no step
/// changes (`Arc`, copied on write): a restore copies the small per-stage
/// parts and the trace's pointers, not the task's data.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    world: World,
    depth: usize,
}

impl Checkpoint {
    /// Actions from the root to the checkpoint.
    pub fn depth(&self) -> usize {
        self.depth
    }

    pub fn stage(&self) -> u32 {
        self.world.stage()
    }

    /// Steps into its stage (0 at a stage start).
    pub fn stage_steps(&self) -> u32 {
        self.world.stage_steps()
    }

    /// The world at the checkpoint.
    pub fn restore(&self) -> World {
        self.world.clone()
    }

    /// The state reached by folding `since`, the actions after the checkpoint.
    pub fn replay(&self, since: &[Action]) -> World {
        let mut w = self.restore();
        for a in since {
            w.step(a);
        }
        w
    }
}

impl World {
    /// A checkpoint of this state; its depth is the world's own
    /// (`World::depth`), so it is where the fold that built the world got to.
    pub fn checkpoint(&self) -> Checkpoint {
        Checkpoint { world: self.clone(), depth: self.depth() }
    }
}

/// The checkpoints along a path: the root, every stage start, and every
/// `every`-th state into a stage reached by folding `actions`, in order of
/// depth. `every = u32::MAX` keeps stage starts only (`stage_checkpoints`).
pub fn checkpoints(spec: Arc<TaskSpec>, actions: &[Action], every: u32) -> Vec<Checkpoint> {
    assert!(every >= 1, "checkpoints every 0 actions");
    let mut w = World::new(spec);
    let mut out = vec![w.checkpoint()];
    for a in actions {
        if w.done() {
            break;
        }
        w.step(a);
        // A closed last stage keeps its step count, so the final state is
        // kept as any other state at that step of its stage.
        if w.stage_steps().is_multiple_of(every) {
            out.push(w.checkpoint());
        }
    }
    out
}

/// The checkpoints at the root and every stage start along a path.
pub fn stage_checkpoints(spec: Arc<TaskSpec>, actions: &[Action]) -> Vec<Checkpoint> {
    checkpoints(spec, actions, u32::MAX)
}

/// `replay(spec, actions)` from the deepest of `checkpoints` at or above the
/// node `actions` reach. The checkpoints must lie on that path, in order of
/// depth (as `checkpoints` of any path through the node gives them).
pub fn replay_from(checkpoints: &[Checkpoint], actions: &[Action]) -> World {
    let i = checkpoints.partition_point(|c| c.depth <= actions.len());
    let c = &checkpoints[i.checked_sub(1).expect("the root is a checkpoint")];
    debug_assert!(
        c.world.trace().iter().map(|r| &r.action).eq(&actions[c.depth - c.world.trace().len()..c.depth]),
        "the checkpoint at depth {} is not on the path",
        c.depth
    );
    c.replay(&actions[c.depth..])
}

#[cfg(test)]
mod tests;
