//! The collection machinery every collector shares: a `TaskRun` emits the
//! task header, nodes, transitions, model calls, stage starts and rollouts
//! through a `Recorder`, stepping `World`s (cloned to branch). The base
//! `rollout` collector lives here too: one on-policy rollout per task,
//! stopping at the first failed stage (a collector that cannot complete a
//! subgoal does not receive the later ones).

use std::collections::BTreeMap;
use std::sync::Arc;

use magma_replay::episode::{StageVerdict, StepOutcome};
use magma_replay::rng::derive_seed;
use magma_replay::{TaskSpec, World};
use magma_schemas::chat::{ChatMessage, root_messages, step_messages};
use magma_schemas::events::{
    ChatMessageLogged, Event, ModelCall, Node, Origin, Role, Rollout, RolloutEdge, StageStarted, TaskStarted,
    Transition,
};
use magma_schemas::{Action, Observation, ObservationEvent, ToolSpec};
use serde_json::{Value, json};

use crate::error::Result;
use crate::plan::PlannedTask;
use magma_lake::record::Recorder;
use magma_models::exchange::Exchange;
pub use magma_models::node::NodeRef;
use magma_models::policy::{Policy, PolicyRequest, Sample};
use magma_models::simuser::{SimUser, SimUserRequest};

/// One model call to log (`TaskRun::log_call`): who was asked about which
/// node, what it was given and what came back.
pub struct Call<'a> {
    pub node: u64,
    pub role: Role,
    pub model: String,
    /// The `chat_message` ids the model was given (the policy's chat).
    pub messages: Vec<u64>,
    /// What a built-in model was given and its raw answer; a served call
    /// logs its `exchange` instead.
    pub request: Value,
    pub response: String,
    pub parsed: Option<Value>,
    pub parse_error: Option<String>,
    /// What went over the wire, for a served model: request body and
    /// attempts, raw body, latency, tokens.
    pub exchange: Option<&'a Exchange>,
}

/// Per-task statistics the driver reports.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TaskStats {
    pub transitions: u64,
    pub stages_reached: u32,
    pub stages_succeeded: u32,
}

pub struct TaskRun<'r, 's> {
    pub rec: &'r mut Recorder<'s>,
    pub spec: Arc<TaskSpec>,
    pub tools: Vec<ToolSpec>,
    pub run_seed: u64,
    pub policy: &'r dyn Policy,
    pub stats: TaskStats,
    /// The state hash each emitted node event carries, by node id: what a
    /// collector restoring a node compares the node's world against.
    pub logged_hashes: BTreeMap<u64, String>,
    /// Policy seeds that replace the default `(run seed, node)` one for
    /// some nodes: `gen --extend` samples a logged node anew.
    pub policy_seeds: BTreeMap<u64, u64>,
    /// A model SimUser realizing each stage's instruction (`None`: the
    /// template realization the spec holds).
    pub simuser: Option<&'r dyn SimUser>,
    /// The instruction text each stage's policy reads, once realized.
    pub instructions: BTreeMap<u32, String>,
    /// Bytes per token each served model's answered calls of this task
    /// reported, updated in call order (`log_call`): what keeps the next
    /// request inside its window (`context`).
    pub rates: magma_models::context::Rates,
}

impl<'r, 's> TaskRun<'r, 's> {
    pub fn new(rec: &'r mut Recorder<'s>, spec: Arc<TaskSpec>, run_seed: u64, policy: &'r dyn Policy) -> Self {
        let tools = spec.surface_tools();
        TaskRun {
            rec,
            spec,
            tools,
            run_seed,
            policy,
            stats: TaskStats::default(),
            logged_hashes: BTreeMap::new(),
            policy_seeds: BTreeMap::new(),
            simuser: None,
            instructions: BTreeMap::new(),
            rates: Default::default(),
        }
    }

    /// Nodes emitted so far for this task.
    pub fn nodes(&self) -> u64 {
        self.logged_hashes.len() as u64
    }

    /// Emits the task header, the root node and its stage start.
    pub fn start(&mut self, planned: &PlannedTask) -> Result<NodeRef> {
        let run = self.rec.run.clone();
        self.rec.emit(Event::TaskStarted(TaskStarted {
            run: run.clone(),
            task: self.rec.task,
            scenario: self.spec.scenario().name().into(),
            block: planned.block.clone(),
            seed: self.spec.seed(),
            stages: self.spec.stages_len() as u32,
            spec: self.spec.to_json(),
            tools: self.tools.iter().map(ToolSpec::json_schema).collect(),
        }))?;
        let world = World::new(self.spec.clone());
        let id = self.rec.next_node();
        let hash = world.hash().hex();
        self.logged_hashes.insert(id, hash.clone());
        self.rec.emit(Event::Node(Node {
            run,
            task: self.rec.task,
            node: id,
            parent: None,
            stage: world.stage(),
            depth: 0,
            state_hash: hash,
            origin: Origin::Root,
        }))?;
        let obs = self.realize(world.instruction_observation(), &world, id)?;
        let mut root = NodeRef { id, world, depth: 0, messages: vec![], message_ids: vec![] };
        for m in root_messages(&self.tools, &obs) {
            self.append_message(&mut root, m)?;
        }
        self.stage_started(&root)?;
        Ok(root)
    }

    /// Emits the start of the stage active in `node` (its first state).
    pub fn stage_started(&mut self, node: &NodeRef) -> Result<()> {
        let j = node.world.stage();
        self.stats.stages_reached += 1;
        self.rec.emit(Event::StageStarted(StageStarted {
            run: self.rec.run.clone(),
            task: self.rec.task,
            stage: j,
            node: node.id,
            stage_seed: derive_seed(self.spec.seed(), "stage", j as u64),
            steps_min: self.spec.steps_min(j as usize),
            steps_budget: node.world.steps_budget(),
            instruction: self.instructions.get(&j).cloned().unwrap_or_else(|| self.spec.instruction(j as usize)),
            perturbations: serde_json::to_value(node.world.perturbations()).expect("perturbations"),
        }))?;
        Ok(())
    }

    /// `n` policy samples in `node`, each logged as a model call.
    pub fn sample(&mut self, node: &NodeRef, n: usize) -> Result<Vec<(Sample, u64)>> {
        let seed =
            self.policy_seeds.get(&node.id).copied().unwrap_or_else(|| derive_seed(self.run_seed, "policy", node.id));
        self.sample_seeded(node, n, seed)
    }

    /// `n` policy samples in `node` drawn with `seed` (a retry from a node
    /// already sampled), each logged as a model call.
    pub fn sample_seeded(&mut self, node: &NodeRef, n: usize, seed: u64) -> Result<Vec<(Sample, u64)>> {
        let req =
            PolicyRequest { world: &node.world, messages: &node.messages, tools: &self.tools, rates: &self.rates };
        let samples = self.policy.sample(&req, n, seed);
        // A stand-in's request is its parameters: the chat is `messages`,
        // the tools are the task's.
        let request = json!({ "model": self.policy.model(), "n": n });
        let mut out = Vec::new();
        for s in samples {
            let call = self.log_call(Call {
                node: node.id,
                role: Role::Policy,
                model: self.policy.model(),
                messages: node.message_ids.clone(),
                request: request.clone(),
                response: s.raw.clone(),
                parsed: s.parse_error.is_none().then(|| serde_json::to_value(&s.action).expect("an action serializes")),
                parse_error: s.parse_error.clone(),
                exchange: s.exchange.as_ref(),
            })?;
            out.push((s, call));
        }
        Ok(out)
    }

    /// Executes `action` from `node` on a copy of its state; emits the child
    /// node and the transition.
    pub fn step(
        &mut self,
        node: &NodeRef,
        raw: &str,
        action: &Action,
        origin: Origin,
        model_call: Option<u64>,
    ) -> Result<(NodeRef, StepOutcome)> {
        let mut world = node.world.clone();
        let stage = world.stage();
        let step = world.stage_steps();
        let outcome = world.step(action);
        let id = self.rec.next_node();
        let hash = world.hash().hex();
        self.logged_hashes.insert(id, hash.clone());
        self.rec.emit(Event::Node(Node {
            run: self.rec.run.clone(),
            task: self.rec.task,
            node: id,
            parent: Some(node.id),
            stage: world.stage(),
            depth: node.depth + 1,
            state_hash: hash.clone(),
            origin,
        }))?;
        self.rec.emit(Event::Transition(Transition {
            run: self.rec.run.clone(),
            task: self.rec.task,
            node: node.id,
            child: id,
            stage,
            step,
            raw: raw.to_string(),
            action: action.clone(),
            tool_call: action.tool_call().cloned(),
            feedback: outcome.feedback.clone(),
            child_hash: hash,
            valid: outcome.valid,
            failure_class: outcome.error,
            stage_closed: outcome.closed.is_some(),
            stage_success: outcome.closed.as_ref().map(|v| v.success),
            stage_failure: outcome.closed.as_ref().and_then(|v| v.failure),
            model_call,
        }))?;
        self.stats.transitions += 1;
        let obs = self.realize(world.observation_after(&outcome), &world, id)?;
        let new = step_messages(action, raw, node.depth, &obs, outcome.closed.is_some());
        let mut child = NodeRef {
            id,
            world,
            depth: node.depth + 1,
            messages: node.messages.clone(),
            message_ids: node.message_ids.clone(),
        };
        for m in new {
            self.append_message(&mut child, m)?;
        }
        Ok((child, outcome))
    }

    /// Appends `chat` to `node`'s conversation, logged as a chat message of
    /// `node` (the state it first describes).
    pub fn append_message(&mut self, node: &mut NodeRef, chat: ChatMessage) -> Result<()> {
        let message = self.rec.next_message();
        let event = Event::ChatMessage(ChatMessageLogged {
            run: self.rec.run.clone(),
            task: self.rec.task,
            message,
            node: node.id,
            position: node.messages.len() as u32,
            chat,
        });
        self.rec.emit_ref(&event)?;
        let Event::ChatMessage(e) = event else { unreachable!("a chat message event") };
        node.messages.push(e.chat);
        node.message_ids.push(message);
        Ok(())
    }

    /// The observation with its instruction as SimUser realizes it: once per
    /// stage (a `simuser` model call about `node`), then the same text for
    /// every branch. Without a model SimUser, the spec's text as is.
    fn realize(&mut self, mut obs: Observation, world: &World, node: u64) -> Result<Observation> {
        let ObservationEvent::Instruction { stage, text } = &mut obs.event else { return Ok(obs) };
        let Some(simuser) = self.simuser else { return Ok(obs) };
        if let Some(t) = self.instructions.get(stage) {
            *text = t.clone();
            return Ok(obs);
        }
        let latent = world.latent();
        let earlier: Vec<String> = self.instructions.range(..*stage).map(|(_, t)| t.clone()).collect();
        let req = SimUserRequest { stage: *stage, instruction: text, latent: &latent, earlier: &earlier };
        let realized = simuser.realize(&req, derive_seed(self.run_seed, "simuser", node));
        let chosen = realized.text.clone().unwrap_or_else(|| text.clone());
        let ex = realized.exchange.as_ref();
        self.log_call(Call {
            node,
            role: Role::Simuser,
            model: simuser.model(),
            messages: vec![],
            request: json!({ "stage": stage, "instruction": text }),
            response: chosen.clone(),
            parsed: realized.text.as_ref().map(|t| json!({ "stage": stage, "instruction": t })),
            parse_error: ex.and_then(|e| e.parse_error.clone()),
            exchange: ex,
        })?;
        self.instructions.insert(*stage, chosen.clone());
        *text = chosen;
        Ok(obs)
    }

    /// Plays the policy from `start` until the stage closes, one sample per
    /// state, and logs the rollout from `start` to the leaf; returns the
    /// leaf and the stage's verdict. `retry` (an attempt after the first)
    /// seeds the first sample and marks the first step `Retry`.
    pub fn play_stage(&mut self, start: &NodeRef, retry: Option<u64>) -> Result<(NodeRef, StageVerdict)> {
        let mut cur = start.clone();
        let mut edges = Vec::new();
        loop {
            let first = edges.is_empty();
            let ((sample, call), origin) = match retry {
                Some(seed) if first => (self.sample_seeded(&cur, 1, seed)?.remove(0), Origin::Retry),
                _ => (self.sample(&cur, 1)?.remove(0), Origin::PolicySample),
            };
            let (child, outcome) = self.step(&cur, &sample.raw, &sample.action, origin, Some(call))?;
            edges.push((cur.id, child.id));
            if let Some(v) = outcome.closed {
                self.rollout(start.id, &edges, child.id, &v)?;
                return Ok((child, v));
            }
            cur = child;
        }
    }

    /// Logs one model call as a `model_call` event; returns its id. A
    /// served call logs what went over the wire, a built-in one what it was
    /// given and answered.
    pub fn log_call(&mut self, c: Call<'_>) -> Result<u64> {
        let call = self.rec.next_call();
        if let Some(e) = c.exchange {
            magma_models::window::learn(&mut self.rates, &c.model, e);
        }
        let (request, response, latency_ms, prompt_tokens, completion_tokens) = match c.exchange {
            Some(e) => (e.request.clone(), e.response.clone(), e.latency_ms, e.prompt_tokens, e.completion_tokens),
            None => (c.request, c.response, 0.0, None, None),
        };
        self.rec.emit(Event::ModelCall(ModelCall {
            run: self.rec.run.clone(),
            task: self.rec.task,
            call,
            node: c.node,
            role: c.role,
            model: c.model,
            messages: c.messages,
            request,
            response,
            parsed: c.parsed,
            parse_error: c.parse_error,
            latency_ms,
            prompt_tokens,
            completion_tokens,
        }))?;
        Ok(call)
    }

    /// Emits a rollout from `root` along `edges` to `leaf`.
    pub fn rollout(&mut self, root: u64, edges: &[(u64, u64)], leaf: u64, verdict: &StageVerdict) -> Result<u64> {
        let id = self.rec.next_rollout();
        if verdict.success {
            self.stats.stages_succeeded += 1;
        }
        self.rec.emit(Event::Rollout(Rollout {
            run: self.rec.run.clone(),
            task: self.rec.task,
            rollout: id,
            root,
            leaf,
            stage: verdict.stage,
            success: verdict.success,
            failure_class: verdict.failure,
            steps: verdict.steps,
        }))?;
        for &(node, child) in edges {
            self.rec.emit(Event::RolloutEdge(RolloutEdge {
                run: self.rec.run.clone(),
                task: self.rec.task,
                rollout: id,
                node,
                child,
                stage: verdict.stage,
            }))?;
        }
        Ok(id)
    }
}

/// One stage's attempts (`retry_stages`): the stage, attempts made, and
/// whether one succeeded.
pub type StageAttempts = (u32, u32, bool);

/// Plays `planned` stage by stage, each from its start node up to
/// `attempts` times (`attempt(tr, start, k)` plays attempt `k` to the
/// stage's close: its leaf and whether the stage succeeded), going on from
/// the first success and stopping at a stage every attempt failed: the
/// retry loop of `best-of-n` and `cleaner`.
pub fn retry_stages(
    tr: &mut TaskRun<'_, '_>,
    planned: &PlannedTask,
    attempts: u32,
    mut attempt: impl FnMut(&mut TaskRun<'_, '_>, &NodeRef, u32) -> Result<(NodeRef, bool)>,
) -> Result<Vec<StageAttempts>> {
    let mut stages = Vec::new();
    let mut start = tr.start(planned)?;
    while !start.world.done() {
        let stage = start.world.stage();
        let mut next = None;
        let mut k = 0;
        while k < attempts && next.is_none() {
            let (leaf, success) = attempt(tr, &start, k)?;
            if success {
                next = Some(leaf);
            }
            k += 1;
        }
        stages.push((stage, k, next.is_some()));
        let Some(leaf) = next else { break };
        if !leaf.world.done() {
            tr.stage_started(&leaf)?;
        }
        start = leaf;
    }
    Ok(stages)
}

/// The base collector: one on-policy rollout per task, stage by stage,
/// stopping at the first failed stage.
pub fn collect_rollout(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask) -> Result<()> {
    let mut cur = tr.start(planned)?;
    while !cur.world.done() {
        let (leaf, verdict) = tr.play_stage(&cur, None)?;
        if !verdict.success {
            break;
        }
        if !leaf.world.done() {
            tr.stage_started(&leaf)?;
        }
        cur = leaf;
    }
    Ok(())
}
