//! The lake's event types, one MCAP channel and one Parquet table each.
//! Every event carries its run and task; ids are deterministic: an id is
//! `(task << 32) | sequence-within-task`, assigned in the order the task's
//! collector produces them, so thread count never changes an id.

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::chat::ChatMessage;
use crate::{Action, FailureClass, Feedback, ToolCall};

/// Version of the event schemas; stored in `lake.json`, `run.json` and
/// every channel's metadata.
pub const EVENTS_VERSION: u32 = 3;

/// Nanoseconds of the deterministic clock's origin (2026-01-01T00:00:00Z).
pub const LOG_EPOCH_NS: u64 = 1_767_225_600_000_000_000;
/// Width of each task's slot on the deterministic clock (1000 s).
pub const TASK_SLOT_NS: u64 = 1_000_000_000_000;
/// Clock tick between two events of one task (1 us).
pub const EVENT_TICK_NS: u64 = 1_000;

/// The deterministic `log_time` of the `seq`-th event of task `task`.
pub fn log_time(task: u32, seq: u64) -> u64 {
    LOG_EPOCH_NS + task as u64 * TASK_SLOT_NS + seq * EVENT_TICK_NS
}

/// The first and one-past-last `log_time` of task `task`.
pub fn task_time_range(task: u32) -> (u64, u64) {
    (log_time(task, 0), log_time(task + 1, 0))
}

/// A task-scoped id.
pub fn task_scoped_id(task: u32, seq: u32) -> u64 {
    ((task as u64) << 32) | seq as u64
}

/// The task an id belongs to.
pub fn task_of_id(id: u64) -> u32 {
    (id >> 32) as u32
}

/// How a node came to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// The task's initial state.
    Root,
    /// A sample of the rollout policy.
    PolicySample,
    /// A coach correction replacing `a^l`.
    CoachCorrection,
    /// A coach recovery inserted after `a^l`.
    CoachRecovery,
    /// A retry from the start of the subgoal (best-of-n, cleaner).
    Retry,
    /// A post-hoc repair (autotraj), not re-executed.
    Repair,
    /// An immediate replacement of the action at which an error became
    /// visible (cleaner), executed in place of it.
    Replacement,
}

impl Origin {
    pub fn name(self) -> &'static str {
        match self {
            Origin::Root => "root",
            Origin::PolicySample => "policy_sample",
            Origin::CoachCorrection => "coach_correction",
            Origin::CoachRecovery => "coach_recovery",
            Origin::Retry => "retry",
            Origin::Repair => "repair",
            Origin::Replacement => "replacement",
        }
    }
}

/// Who a model call was made for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Policy,
    CoachDiagnosis,
    CoachCorrection,
    /// AutoTraj's one call: diagnosis and corrected remainder at once.
    CoachRepair,
    Simuser,
    Expert,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Policy => "policy",
            Role::CoachDiagnosis => "coach_diagnosis",
            Role::CoachCorrection => "coach_correction",
            Role::CoachRepair => "coach_repair",
            Role::Simuser => "simuser",
            Role::Expert => "expert",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RunStarted {
    pub run: String,
    pub format: u32,
    pub collector: String,
    pub seed: u64,
    pub policy: String,
    pub coach: String,
    /// Number of tasks in the plan.
    pub tasks: u32,
    /// The full configuration (flags and plan).
    pub config: Value,
    /// Versions of everything that shaped the run.
    pub versions: BTreeMap<String, String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TaskStarted {
    pub run: String,
    pub task: u32,
    pub scenario: String,
    /// The plan block the task belongs to.
    pub block: String,
    pub seed: u64,
    pub stages: u32,
    /// The full generated spec, randomized interface and seed included.
    pub spec: Value,
    /// The tools the policy is given, as chat-completions function schemas.
    pub tools: Value,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StageStarted {
    pub run: String,
    pub task: u32,
    pub stage: u32,
    /// The stage-start node.
    pub node: u64,
    pub stage_seed: u64,
    pub steps_min: u32,
    pub steps_budget: u32,
    /// The instruction as the policy read it.
    pub instruction: String,
    /// The perturbation schedule drawn at stage start.
    pub perturbations: Value,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Node {
    pub run: String,
    pub task: u32,
    pub node: u64,
    pub parent: Option<u64>,
    /// The stage active in this state.
    pub stage: u32,
    pub depth: u32,
    pub state_hash: String,
    pub origin: Origin,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Transition {
    pub run: String,
    pub task: u32,
    /// The parent node the action was taken from.
    pub node: u64,
    pub child: u64,
    /// The stage the action belongs to.
    pub stage: u32,
    /// Index of the action within its stage.
    pub step: u32,
    /// The model's raw output (what a tokenizer would see).
    pub raw: String,
    /// The parsed action.
    pub action: Action,
    pub tool_call: Option<ToolCall>,
    pub feedback: Option<Feedback>,
    pub child_hash: String,
    /// Privileged `valid(a, z)`.
    pub valid: bool,
    /// The failure class this step exhibits, if any (privileged).
    pub failure_class: Option<FailureClass>,
    /// Whether this action closed its stage, and how it went.
    pub stage_closed: bool,
    pub stage_success: Option<bool>,
    pub stage_failure: Option<FailureClass>,
    /// The model call that produced the action, if any.
    pub model_call: Option<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ModelCall {
    pub run: String,
    pub task: u32,
    pub call: u64,
    /// The node whose state the call was about.
    pub node: u64,
    pub role: Role,
    pub model: String,
    /// The chat the call was about, as `chat_message` ids in conversation
    /// order (empty for calls that are not about the policy's chat: the
    /// coach's and SimUser's). Each message is logged once per task, by the
    /// node whose step appended it, so a call costs its ids, not its chat.
    pub messages: Vec<u64>,
    /// The rest of the request: for a served model, what went over the wire
    /// (URL, body, every attempt); for a stand-in, its parameters.
    pub request: Value,
    /// The raw response text, kept whole.
    pub response: String,
    /// The parsed result, or the parse error.
    pub parsed: Option<Value>,
    pub parse_error: Option<String>,
    /// Wall-clock latency; 0 for the deterministic stand-ins.
    pub latency_ms: f64,
    pub prompt_tokens: Option<u32>,
    pub completion_tokens: Option<u32>,
}

/// One message of the policy's chat (OpenAI chat-completions shape), logged
/// once, when a step (or the task's start) appends it; a model call names
/// the messages it was about by id (`ModelCall::messages`). Conversations
/// in a tree are root paths, so a message has one position in every
/// conversation that holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChatMessageLogged {
    pub run: String,
    pub task: u32,
    pub message: u64,
    /// The node whose state the message first describes (the root for the
    /// system message and the first instruction; else the child of the step
    /// that appended it).
    pub node: u64,
    /// Index in every conversation that holds it (0: the system message).
    pub position: u32,
    #[serde(flatten)]
    pub chat: ChatMessage,
}

/// The kind of a coach candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CandidateKind {
    /// Replaces `a^l` (applied at the parent of step `l`).
    Correction,
    /// Inserted after `a^l` (applied at the child of step `l`).
    Recovery,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Candidate {
    pub kind: CandidateKind,
    /// The node the candidate is executed from.
    pub node: u64,
    pub action: Action,
    /// The child its re-execution produced, if it was executed.
    pub child: Option<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Intervention {
    pub run: String,
    pub task: u32,
    pub intervention: u64,
    /// The failed leaf the coach read.
    pub leaf: u64,
    pub stage: u32,
    pub failure_class: Option<FailureClass>,
    /// The diagnosed step `l` (index within the stage).
    pub diagnosed_step: u32,
    pub diagnosis: String,
    pub candidates: Vec<Candidate>,
    pub model_calls: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Rollout {
    pub run: String,
    pub task: u32,
    pub rollout: u64,
    /// The stage-start node the rollout starts from.
    pub root: u64,
    pub leaf: u64,
    pub stage: u32,
    pub success: bool,
    pub failure_class: Option<FailureClass>,
    pub steps: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RolloutEdge {
    pub run: String,
    pub task: u32,
    pub rollout: u64,
    /// The state the action was taken in.
    pub node: u64,
    /// The state it led to (identifies the action).
    pub child: u64,
    pub stage: u32,
}

/// One step of an unexecuted repaired trajectory (`autotraj`) after its
/// first action: a label for a state the simulator never reached. The
/// repair's first action is the intervention's correction candidate, at a
/// logged node; the coach's corrected remainder goes on from there in its
/// imagination (`World::imagined`: nominal execution), and each later step
/// is one of these, with the chat it would have been given.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RepairStep {
    pub run: String,
    pub task: u32,
    /// The intervention whose correction the remainder continues.
    pub intervention: u64,
    pub stage: u32,
    /// Index in the corrected remainder (1: the step after the correction).
    pub position: u32,
    /// The logged state the remainder starts from (the correction's node).
    pub node: u64,
    /// The messages that follow the chat at `node` in this step's prompt:
    /// the earlier repaired turns and their imagined feedback.
    pub prompt: Vec<crate::chat::ChatMessage>,
    pub raw: String,
    pub action: Action,
}

/// Any event, tagged by kind.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Event {
    RunStarted(RunStarted),
    TaskStarted(TaskStarted),
    StageStarted(StageStarted),
    Node(Node),
    Transition(Transition),
    ChatMessage(ChatMessageLogged),
    ModelCall(ModelCall),
    Intervention(Intervention),
    Rollout(Rollout),
    RolloutEdge(RolloutEdge),
    RepairStep(RepairStep),
}

/// The event kinds, with their channel topic and table name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum EventKind {
    RunStarted,
    TaskStarted,
    StageStarted,
    Node,
    Transition,
    ChatMessage,
    ModelCall,
    Intervention,
    Rollout,
    RolloutEdge,
    RepairStep,
}

impl EventKind {
    pub const ALL: [EventKind; 11] = [
        EventKind::RunStarted,
        EventKind::TaskStarted,
        EventKind::StageStarted,
        EventKind::Node,
        EventKind::Transition,
        EventKind::ChatMessage,
        EventKind::ModelCall,
        EventKind::Intervention,
        EventKind::Rollout,
        EventKind::RolloutEdge,
        EventKind::RepairStep,
    ];

    /// snake_case name of the kind (the MCAP schema name).
    pub fn name(self) -> &'static str {
        match self {
            EventKind::RunStarted => "run_started",
            EventKind::TaskStarted => "task_started",
            EventKind::StageStarted => "stage_started",
            EventKind::Node => "node",
            EventKind::Transition => "transition",
            EventKind::ChatMessage => "chat_message",
            EventKind::ModelCall => "model_call",
            EventKind::Intervention => "intervention",
            EventKind::Rollout => "rollout",
            EventKind::RolloutEdge => "rollout_edge",
            EventKind::RepairStep => "repair_step",
        }
    }

    /// The MCAP topic.
    pub fn topic(self) -> String {
        format!("/magma/{}", self.name())
    }

    /// The Parquet table.
    pub fn table(self) -> &'static str {
        match self {
            EventKind::RunStarted => "runs",
            EventKind::TaskStarted => "tasks",
            EventKind::StageStarted => "stages",
            EventKind::Node => "nodes",
            EventKind::Transition => "transitions",
            EventKind::ChatMessage => "chat_messages",
            EventKind::ModelCall => "model_calls",
            EventKind::Intervention => "interventions",
            EventKind::Rollout => "rollouts",
            EventKind::RolloutEdge => "rollout_edges",
            EventKind::RepairStep => "repair_steps",
        }
    }

    pub fn from_topic(topic: &str) -> Option<EventKind> {
        EventKind::ALL.into_iter().find(|k| k.topic() == topic)
    }

    pub fn from_table(table: &str) -> Option<EventKind> {
        EventKind::ALL.into_iter().find(|k| k.table() == table)
    }

    /// The JSON schema of the channel's messages (the event without its tag).
    pub fn json_schema(self) -> Value {
        let s = match self {
            EventKind::RunStarted => schemars::schema_for!(RunStarted),
            EventKind::TaskStarted => schemars::schema_for!(TaskStarted),
            EventKind::StageStarted => schemars::schema_for!(StageStarted),
            EventKind::Node => schemars::schema_for!(Node),
            EventKind::Transition => schemars::schema_for!(Transition),
            EventKind::ChatMessage => schemars::schema_for!(ChatMessageLogged),
            EventKind::ModelCall => schemars::schema_for!(ModelCall),
            EventKind::Intervention => schemars::schema_for!(Intervention),
            EventKind::Rollout => schemars::schema_for!(Rollout),
            EventKind::RolloutEdge => schemars::schema_for!(RolloutEdge),
            EventKind::RepairStep => schemars::schema_for!(RepairStep),
        };
        serde_json::to_value(s).expect("schema serializes")
    }
}

impl Event {
    pub fn kind(&self) -> EventKind {
        match self {
            Event::RunStarted(_) => EventKind::RunStarted,
            Event::TaskStarted(_) => EventKind::TaskStarted,
            Event::StageStarted(_) => EventKind::StageStarted,
            Event::Node(_) => EventKind::Node,
            Event::Transition(_) => EventKind::Transition,
            Event::ChatMessage(_) => EventKind::ChatMessage,
            Event::ModelCall(_) => EventKind::ModelCall,
            Event::Intervention(_) => EventKind::Intervention,
            Event::Rollout(_) => EventKind::Rollout,
            Event::RolloutEdge(_) => EventKind::RolloutEdge,
            Event::RepairStep(_) => EventKind::RepairStep,
        }
    }

    /// The message body: the event's fields as JSON, without the tag.
    pub fn to_message(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.write_message(&mut out);
        out
    }

    /// Appends the message body (`to_message`) to `out`, so that a writer
    /// can encode every event into one reused buffer.
    pub fn write_message(&self, out: &mut Vec<u8>) {
        let w = &mut *out;
        match self {
            Event::RunStarted(e) => serde_json::to_writer(w, e),
            Event::TaskStarted(e) => serde_json::to_writer(w, e),
            Event::StageStarted(e) => serde_json::to_writer(w, e),
            Event::Node(e) => serde_json::to_writer(w, e),
            Event::Transition(e) => serde_json::to_writer(w, e),
            Event::ChatMessage(e) => serde_json::to_writer(w, e),
            Event::ModelCall(e) => serde_json::to_writer(w, e),
            Event::Intervention(e) => serde_json::to_writer(w, e),
            Event::Rollout(e) => serde_json::to_writer(w, e),
            Event::RolloutEdge(e) => serde_json::to_writer(w, e),
            Event::RepairStep(e) => serde_json::to_writer(w, e),
        }
        .expect("events serialize")
    }

    /// Parses a message body of channel `kind`.
    pub fn from_message(kind: EventKind, data: &[u8]) -> Result<Event, serde_json::Error> {
        Ok(match kind {
            EventKind::RunStarted => Event::RunStarted(serde_json::from_slice(data)?),
            EventKind::TaskStarted => Event::TaskStarted(serde_json::from_slice(data)?),
            EventKind::StageStarted => Event::StageStarted(serde_json::from_slice(data)?),
            EventKind::Node => Event::Node(serde_json::from_slice(data)?),
            EventKind::Transition => Event::Transition(serde_json::from_slice(data)?),
            EventKind::ChatMessage => Event::ChatMessage(serde_json::from_slice(data)?),
            EventKind::ModelCall => Event::ModelCall(serde_json::from_slice(data)?),
            EventKind::Intervention => Event::Intervention(serde_json::from_slice(data)?),
            EventKind::Rollout => Event::Rollout(serde_json::from_slice(data)?),
            EventKind::RolloutEdge => Event::RolloutEdge(serde_json::from_slice(data)?),
            EventKind::RepairStep => Event::RepairStep(serde_json::from_slice(data)?),
        })
    }

    pub fn run(&self) -> &str {
        match self {
            Event::RunStarted(e) => &e.run,
            Event::TaskStarted(e) => &e.run,
            Event::StageStarted(e) => &e.run,
            Event::Node(e) => &e.run,
            Event::Transition(e) => &e.run,
            Event::ChatMessage(e) => &e.run,
            Event::ModelCall(e) => &e.run,
            Event::Intervention(e) => &e.run,
            Event::Rollout(e) => &e.run,
            Event::RolloutEdge(e) => &e.run,
            Event::RepairStep(e) => &e.run,
        }
    }
}
