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
use serde_json::json;

use crate::error::Result;
use crate::plan::PlannedTask;
use crate::policy::{Policy, PolicyRequest, Sample};
use crate::record::Recorder;
use crate::simuser::{SimUser, SimUserRequest};

/// A state in the tree being built, with what the policy saw to reach it.
#[derive(Clone)]
pub struct NodeRef {
    pub id: u64,
    pub world: World,
    pub depth: u32,
    /// The chat the policy sees in this state.
    pub messages: Vec<ChatMessage>,
    /// The `chat_message` ids of `messages`, one each.
    pub message_ids: Vec<u64>,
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
        }))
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
        let req = PolicyRequest { world: &node.world, messages: &node.messages, tools: &self.tools };
        let samples = self.policy.sample(&req, n, seed);
        // A stand-in's request is its parameters: the chat is `messages`,
        // the tools are the task's.
        let request = json!({ "model": self.policy.model(), "n": n });
        let mut out = Vec::new();
        for s in samples {
            let call = self.rec.next_call();
            self.rec.emit(Event::ModelCall(ModelCall {
                run: self.rec.run.clone(),
                task: self.rec.task,
                call,
                node: node.id,
                role: Role::Policy,
                model: self.policy.model(),
                messages: node.message_ids.clone(),
                // A served model's call logs what went over the wire.
                request: s.exchange.as_ref().map_or_else(|| request.clone(), |e| e.request.clone()),
                response: s.exchange.as_ref().map_or_else(|| s.raw.clone(), |e| e.response.clone()),
                parsed: if s.parse_error.is_none() {
                    Some(serde_json::to_value(&s.action).expect("action"))
                } else {
                    None
                },
                parse_error: s.parse_error.clone(),
                latency_ms: s.latency_ms,
                prompt_tokens: s.prompt_tokens,
                completion_tokens: s.completion_tokens,
            }))?;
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
        let call = self.rec.next_call();
        let ex = realized.exchange;
        self.rec.emit(Event::ModelCall(ModelCall {
            run: self.rec.run.clone(),
            task: self.rec.task,
            call,
            node,
            role: Role::Simuser,
            model: simuser.model(),
            messages: vec![],
            request: ex.as_ref().map_or_else(|| json!({ "stage": stage, "instruction": text }), |e| e.request.clone()),
            response: ex.as_ref().map_or_else(|| chosen.clone(), |e| e.response.clone()),
            parsed: realized.text.as_ref().map(|t| json!({ "stage": stage, "instruction": t })),
            parse_error: ex.as_ref().and_then(|e| e.parse_error.clone()),
            latency_ms: ex.as_ref().map_or(0.0, |e| e.latency_ms),
            prompt_tokens: ex.as_ref().and_then(|e| e.prompt_tokens),
            completion_tokens: ex.as_ref().and_then(|e| e.completion_tokens),
        }))?;
        self.instructions.insert(*stage, chosen.clone());
        *text = chosen;
        Ok(obs)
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

/// The base collector: one on-policy rollout per task.
pub fn collect_rollout(tr: &mut TaskRun<'_, '_>, planned: &PlannedTask) -> Result<()> {
    let mut cur = tr.start(planned)?;
    let mut stage_root = cur.id;
    let mut edges = Vec::new();
    while !cur.world.done() {
        let (sample, call) = tr.sample(&cur, 1)?.remove(0);
        let (child, outcome) = tr.step(&cur, &sample.raw, &sample.action, Origin::PolicySample, Some(call))?;
        edges.push((cur.id, child.id));
        if let Some(v) = outcome.closed {
            tr.rollout(stage_root, &edges, child.id, &v)?;
            edges.clear();
            if !v.success {
                break;
            }
            if !child.world.done() {
                tr.stage_started(&child)?;
            }
            stage_root = child.id;
        }
        cur = child;
    }
    Ok(())
}
