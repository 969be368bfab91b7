//! The Parquet projection: the explicit Arrow schema of every table and the
//! row each event becomes. `run` is not stored in the files: it is the Hive
//! partition (`tables/TABLE/run=RUN/`), so every reader that understands Hive
//! partitioning (DataFusion, DuckDB, Polars, pyarrow, Spark) sees it on every
//! row. Ids are signed 64-bit (Spark has no unsigned types); timestamps are
//! microseconds in UTC (Spark rejects nanoseconds).

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, TimeUnit};
use serde_json::Value;

use crate::action::{write_canonical_json, write_canonical_object};
use crate::events::{Event, EventKind};

/// One cell of a row, typed as its column.
#[derive(Clone, Debug, PartialEq)]
pub enum Cell {
    Str(String),
    I64(i64),
    I32(i32),
    F64(f64),
    Bool(bool),
    /// Microseconds since the Unix epoch.
    Ts(i64),
    /// A fixed-width binary value (`action_digest`).
    Bytes(Vec<u8>),
    /// A list of ids (`model_calls.messages`).
    Ids(Vec<i64>),
    Null,
}

/// Where the cells of a row go, left to right in the column order of
/// `schema(kind)`. [`write_row`] is the one definition of what each event
/// becomes; `Vec<Cell>` collects it as values (tests, readers) and the lake
/// writer appends it straight to its Arrow column builders, so no cell is
/// allocated on the way.
pub trait RowSink {
    fn str(&mut self, s: &str);
    fn null(&mut self);
    fn i64(&mut self, x: i64);
    fn i32(&mut self, x: i32);
    fn f64(&mut self, x: f64);
    fn bool(&mut self, x: bool);
    /// Microseconds since the Unix epoch.
    fn ts(&mut self, x: i64);
    /// A fixed-width binary cell, as wide as its column.
    fn bytes(&mut self, x: &[u8]);
    /// A string cell whose UTF-8 text `write` appends to the buffer it is given.
    fn text(&mut self, write: impl FnOnce(&mut Vec<u8>));
    /// A list-of-ids cell.
    fn ids(&mut self, ids: &[u64]);

    fn opt_str(&mut self, s: Option<&str>) {
        match s {
            Some(s) => self.str(s),
            None => self.null(),
        }
    }
    fn opt_i64(&mut self, x: Option<u64>) {
        match x {
            Some(x) => self.i64(x as i64),
            None => self.null(),
        }
    }
    fn opt_i32(&mut self, x: Option<u32>) {
        match x {
            Some(x) => self.i32(x as i32),
            None => self.null(),
        }
    }
    fn opt_bool(&mut self, x: Option<bool>) {
        match x {
            Some(x) => self.bool(x),
            None => self.null(),
        }
    }
    /// A JSON-valued cell: the canonical text of `v` (keys sorted at every level).
    fn json(&mut self, v: &Value) {
        self.text(|out| write_canonical_json(v, out))
    }
}

impl RowSink for Vec<Cell> {
    fn str(&mut self, s: &str) {
        self.push(Cell::Str(s.to_string()))
    }
    fn null(&mut self) {
        self.push(Cell::Null)
    }
    fn i64(&mut self, x: i64) {
        self.push(Cell::I64(x))
    }
    fn i32(&mut self, x: i32) {
        self.push(Cell::I32(x))
    }
    fn f64(&mut self, x: f64) {
        self.push(Cell::F64(x))
    }
    fn bool(&mut self, x: bool) {
        self.push(Cell::Bool(x))
    }
    fn ts(&mut self, x: i64) {
        self.push(Cell::Ts(x))
    }
    fn bytes(&mut self, x: &[u8]) {
        self.push(Cell::Bytes(x.to_vec()))
    }
    fn ids(&mut self, ids: &[u64]) {
        self.push(Cell::Ids(ids.iter().map(|&x| x as i64).collect()))
    }
    fn text(&mut self, write: impl FnOnce(&mut Vec<u8>)) {
        let mut buf = Vec::new();
        write(&mut buf);
        self.push(Cell::Str(String::from_utf8(buf).expect("cells are UTF-8")))
    }
}

fn ts() -> DataType {
    DataType::Timestamp(TimeUnit::Microsecond, Some("UTC".into()))
}

fn f(name: &str, ty: DataType, nullable: bool) -> Field {
    Field::new(name, ty, nullable)
}

/// The type of a list-of-ids column: 64-bit ids, no null element.
pub fn ids_type() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Int64, false)))
}

/// Bytes of a transition's `action_digest`.
pub const ACTION_DIGEST_BYTES: usize = 16;

/// The identity of a transition's action as `subtree_success` pools it: the
/// first 16 bytes of blake3 over its kind, text, tool name, canonical
/// arguments and (for malformed output) raw text, exactly the columns
/// `action_kind`, `text`, `tool_name`, `tool_arguments` and `raw` of the
/// row. Each field is a presence byte then, when present, its length (u64
/// little-endian) and bytes, so no two different tuples share an encoding.
/// Two transitions from one state pool when their digests are equal; at 128
/// bits a false merge is out of reach for any lake (a birthday bound near
/// 2^64 actions from a single state).
pub fn action_digest(
    kind: &str,
    text: Option<&str>,
    tool_name: Option<&str>,
    tool_arguments: Option<&[u8]>,
    malformed_raw: Option<&str>,
) -> [u8; ACTION_DIGEST_BYTES] {
    let mut h = blake3::Hasher::new();
    for field in [
        Some(kind.as_bytes()),
        text.map(str::as_bytes),
        tool_name.map(str::as_bytes),
        tool_arguments,
        malformed_raw.map(str::as_bytes),
    ] {
        match field {
            Some(b) => {
                h.update(&[1]);
                h.update(&(b.len() as u64).to_le_bytes());
                h.update(b);
            }
            None => {
                h.update(&[0]);
            }
        }
    }
    let mut out = [0; ACTION_DIGEST_BYTES];
    out.copy_from_slice(&h.finalize().as_bytes()[..ACTION_DIGEST_BYTES]);
    out
}

/// The partition column every table gets from its path.
pub const PARTITION_COLUMN: &str = "run";

/// The explicit schema of a table's files (without the partition column).
pub fn schema(kind: EventKind) -> Arc<Schema> {
    use DataType::{Boolean as B, Float64 as F, Int32 as I32, Int64 as I64, Utf8 as S};
    // The runs table has one row per run; every other table is per task.
    let mut fields = if kind == EventKind::RunStarted { vec![] } else { vec![f("task", I32, false)] };
    fields.extend(match kind {
        EventKind::RunStarted => vec![
            f("format", I32, false),
            f("collector", S, false),
            f("seed", I64, false),
            f("policy", S, false),
            f("coach", S, false),
            f("tasks", I32, false),
            f("config", S, false),
            f("versions", S, false),
        ],
        EventKind::TaskStarted => vec![
            f("scenario", S, false),
            f("block", S, false),
            f("seed", I64, false),
            f("stages", I32, false),
            f("spec", S, false),
            f("tools", S, false),
        ],
        EventKind::StageStarted => vec![
            f("stage", I32, false),
            f("node", I64, false),
            f("stage_seed", I64, false),
            f("steps_min", I32, false),
            f("steps_budget", I32, false),
            f("instruction", S, false),
            f("perturbations", S, false),
            f("n_perturbations", I32, false),
        ],
        EventKind::Node => vec![
            f("node", I64, false),
            f("parent", I64, true),
            f("stage", I32, false),
            f("depth", I32, false),
            f("state_hash", S, false),
            f("origin", S, false),
        ],
        EventKind::Transition => vec![
            f("node", I64, false),
            f("child", I64, false),
            f("stage", I32, false),
            f("step", I32, false),
            f("raw", S, false),
            f("action_kind", S, false),
            f("text", S, true),
            f("tool_name", S, true),
            f("tool_arguments", S, true),
            f("action_digest", DataType::FixedSizeBinary(ACTION_DIGEST_BYTES as i32), false),
            f("feedback_status", S, true),
            f("feedback_code", S, true),
            f("feedback_text", S, true),
            f("child_hash", S, false),
            f("valid", B, false),
            f("failure_class", S, true),
            f("stage_closed", B, false),
            f("stage_success", B, true),
            f("stage_failure", S, true),
            f("model_call", I64, true),
        ],
        EventKind::ChatMessage => vec![
            f("message", I64, false),
            f("node", I64, false),
            f("position", I32, false),
            f("role", S, false),
            f("content", S, false),
            f("tool_calls", S, true),
            f("tool_call_id", S, true),
        ],
        EventKind::ModelCall => vec![
            f("call", I64, false),
            f("node", I64, false),
            f("role", S, false),
            f("model", S, false),
            f("messages", ids_type(), false),
            f("request", S, false),
            f("response", S, false),
            f("parsed", S, true),
            f("parse_error", S, true),
            f("latency_ms", F, false),
            f("prompt_tokens", I32, true),
            f("completion_tokens", I32, true),
        ],
        EventKind::Intervention => vec![
            f("intervention", I64, false),
            f("leaf", I64, false),
            f("stage", I32, false),
            f("failure_class", S, true),
            f("diagnosed_step", I32, false),
            f("diagnosis", S, false),
            f("candidates", S, false),
            f("n_candidates", I32, false),
            f("model_calls", S, false),
            // The coach proposes at most one candidate of each kind (the
            // paper's correction and recovery); flat so that SQL needs no JSON.
            f("correction_node", I64, true),
            f("correction_child", I64, true),
            f("correction_action", S, true),
            f("recovery_node", I64, true),
            f("recovery_child", I64, true),
            f("recovery_action", S, true),
        ],
        EventKind::Rollout => vec![
            f("rollout", I64, false),
            f("root", I64, false),
            f("leaf", I64, false),
            f("stage", I32, false),
            f("success", B, false),
            f("failure_class", S, true),
            f("steps", I32, false),
        ],
        EventKind::RolloutEdge => {
            vec![f("rollout", I64, false), f("node", I64, false), f("child", I64, false), f("stage", I32, false)]
        }
        EventKind::RepairStep => vec![
            f("intervention", I64, false),
            f("stage", I32, false),
            f("position", I32, false),
            f("node", I64, false),
            f("prompt", S, false),
            f("raw", S, false),
            f("action", S, false),
        ],
    });
    fields.push(f("log_time", ts(), false));
    Arc::new(Schema::new(fields))
}

fn class(c: Option<crate::FailureClass>) -> Option<&'static str> {
    c.map(|c| c.name())
}

/// The row of `event`, in the column order of `schema(event.kind())`.
pub fn row(event: &Event, log_time_ns: u64) -> Vec<Cell> {
    let mut r = Vec::with_capacity(24);
    write_row(event, log_time_ns, &mut r);
    r
}

/// Writes the row of `event` into `out`, in the column order of
/// `schema(event.kind())`.
pub fn write_row(event: &Event, log_time_ns: u64, out: &mut impl RowSink) {
    match event {
        Event::RunStarted(e) => {
            out.i32(e.format as i32);
            out.str(&e.collector);
            out.i64(e.seed as i64);
            out.str(&e.policy);
            out.str(&e.coach);
            out.i32(e.tasks as i32);
            out.json(&e.config);
            out.json(&serde_json::to_value(&e.versions).expect("map"));
        }
        Event::TaskStarted(e) => {
            out.i32(e.task as i32);
            out.str(&e.scenario);
            out.str(&e.block);
            out.i64(e.seed as i64);
            out.i32(e.stages as i32);
            out.json(&e.spec);
            out.json(&e.tools);
        }
        Event::StageStarted(e) => {
            out.i32(e.task as i32);
            out.i32(e.stage as i32);
            out.i64(e.node as i64);
            out.i64(e.stage_seed as i64);
            out.i32(e.steps_min as i32);
            out.i32(e.steps_budget as i32);
            out.str(&e.instruction);
            out.json(&e.perturbations);
            out.i32(e.perturbations.as_array().map_or(0, |a| a.len()) as i32);
        }
        Event::Node(e) => {
            out.i32(e.task as i32);
            out.i64(e.node as i64);
            out.opt_i64(e.parent);
            out.i32(e.stage as i32);
            out.i32(e.depth as i32);
            out.str(&e.state_hash);
            out.str(e.origin.name());
        }
        Event::Transition(e) => {
            let (kind, text) = match &e.action {
                crate::Action::Turn { text, .. } => ("turn", Some(text.as_str())),
                crate::Action::Malformed { .. } => ("malformed", None),
            };
            out.i32(e.task as i32);
            out.i64(e.node as i64);
            out.i64(e.child as i64);
            out.i32(e.stage as i32);
            out.i32(e.step as i32);
            out.str(&e.raw);
            out.str(kind);
            out.opt_str(text);
            let name = e.tool_call.as_ref().map(|c| c.name.as_str());
            let malformed_raw = (kind == "malformed").then_some(e.raw.as_str());
            out.opt_str(name);
            // The digest reads the arguments' canonical text where the cell
            // was just written, so it is rendered once.
            let digest = match &e.tool_call {
                Some(c) => {
                    let mut digest = [0; ACTION_DIGEST_BYTES];
                    out.text(|buf| {
                        write_canonical_object(&c.arguments, buf);
                        digest = action_digest(kind, text, name, Some(buf), malformed_raw);
                    });
                    digest
                }
                None => {
                    out.null();
                    action_digest(kind, text, name, None, malformed_raw)
                }
            };
            out.bytes(&digest);
            out.opt_str(e.feedback.as_ref().map(|f| f.status.name()));
            out.opt_str(e.feedback.as_ref().map(|f| f.code.as_str()));
            out.opt_str(e.feedback.as_ref().map(|f| f.text.as_str()));
            out.str(&e.child_hash);
            out.bool(e.valid);
            out.opt_str(class(e.failure_class));
            out.bool(e.stage_closed);
            out.opt_bool(e.stage_success);
            out.opt_str(class(e.stage_failure));
            out.opt_i64(e.model_call);
        }
        Event::ChatMessage(e) => {
            out.i32(e.task as i32);
            out.i64(e.message as i64);
            out.i64(e.node as i64);
            out.i32(e.position as i32);
            out.str(&e.chat.role);
            out.str(&e.chat.content);
            if e.chat.tool_calls.is_empty() {
                out.null();
            } else {
                out.json(&serde_json::to_value(&e.chat.tool_calls).expect("tool calls"));
            }
            out.opt_str(e.chat.tool_call_id.as_deref());
        }
        Event::ModelCall(e) => {
            out.i32(e.task as i32);
            out.i64(e.call as i64);
            out.i64(e.node as i64);
            out.str(e.role.name());
            out.str(&e.model);
            out.ids(&e.messages);
            out.json(&e.request);
            out.str(&e.response);
            match &e.parsed {
                Some(v) => out.json(v),
                None => out.null(),
            }
            out.opt_str(e.parse_error.as_deref());
            out.f64(e.latency_ms);
            out.opt_i32(e.prompt_tokens);
            out.opt_i32(e.completion_tokens);
        }
        Event::Intervention(e) => {
            out.i32(e.task as i32);
            out.i64(e.intervention as i64);
            out.i64(e.leaf as i64);
            out.i32(e.stage as i32);
            out.opt_str(class(e.failure_class));
            out.i32(e.diagnosed_step as i32);
            out.str(&e.diagnosis);
            out.json(&serde_json::to_value(&e.candidates).expect("candidates"));
            out.i32(e.candidates.len() as i32);
            out.json(&serde_json::to_value(&e.model_calls).expect("ids"));
            for kind in [crate::events::CandidateKind::Correction, crate::events::CandidateKind::Recovery] {
                let mut of_kind = e.candidates.iter().filter(|c| c.kind == kind);
                let c = of_kind.next();
                debug_assert!(of_kind.next().is_none(), "two {kind:?} candidates in one intervention");
                out.opt_i64(c.map(|c| c.node));
                out.opt_i64(c.and_then(|c| c.child));
                match c {
                    Some(c) => out.json(&serde_json::to_value(&c.action).expect("action")),
                    None => out.null(),
                }
            }
        }
        Event::Rollout(e) => {
            out.i32(e.task as i32);
            out.i64(e.rollout as i64);
            out.i64(e.root as i64);
            out.i64(e.leaf as i64);
            out.i32(e.stage as i32);
            out.bool(e.success);
            out.opt_str(class(e.failure_class));
            out.i32(e.steps as i32);
        }
        Event::RolloutEdge(e) => {
            out.i32(e.task as i32);
            out.i64(e.rollout as i64);
            out.i64(e.node as i64);
            out.i64(e.child as i64);
            out.i32(e.stage as i32);
        }
        Event::RepairStep(e) => {
            out.i32(e.task as i32);
            out.i64(e.intervention as i64);
            out.i32(e.stage as i32);
            out.i32(e.position as i32);
            out.i64(e.node as i64);
            out.json(&serde_json::to_value(&e.prompt).expect("messages"));
            out.str(&e.raw);
            out.json(&serde_json::to_value(&e.action).expect("action"));
        }
    }
    out.ts((log_time_ns / 1_000) as i64);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_has_a_schema_starting_with_task_and_ending_with_log_time() {
        for k in EventKind::ALL {
            let s = schema(k);
            if k != EventKind::RunStarted {
                assert_eq!(s.field(0).name(), "task");
            }
            assert_eq!(s.fields().last().unwrap().name(), "log_time");
            assert!(s.field_with_name(PARTITION_COLUMN).is_err(), "{k:?} stores the partition column");
        }
    }

    #[test]
    fn action_digest_is_the_pooled_identity_and_fields_cannot_run_together() {
        let d = |k, x, f, a: Option<&str>, m| action_digest(k, x, f, a.map(str::as_bytes), m);
        let pick = d("turn", Some("ok"), Some("pick"), Some(r#"{"object":"cup"}"#), None);
        assert_eq!(pick, d("turn", Some("ok"), Some("pick"), Some(r#"{"object":"cup"}"#), None));
        let others = [
            d("turn", Some("ok "), Some("pick"), Some(r#"{"object":"cup"}"#), None),
            d("turn", Some("ok"), Some("place"), Some(r#"{"object":"cup"}"#), None),
            d("turn", Some("ok"), Some("pick"), Some(r#"{"object":"mug"}"#), None),
            d("turn", Some("ok"), None, None, None),
            // The same bytes split differently between text and tool name.
            d("turn", Some("okp"), Some("ick"), Some(r#"{"object":"cup"}"#), None),
            // An absent field is not an empty one.
            d("turn", Some(""), None, None, None),
            d("turn", None, None, None, None),
            d("malformed", None, None, None, Some("<tool_call>")),
            d("malformed", None, None, None, Some("<tool_call")),
        ];
        for (i, x) in others.iter().enumerate() {
            assert_ne!(*x, pick, "variant {i}");
            for (j, y) in others.iter().enumerate().skip(i + 1) {
                assert_ne!(x, y, "variants {i} and {j}");
            }
        }
    }

    #[test]
    fn a_transition_row_digests_its_own_action_columns() {
        use crate::events::{Event, Transition};
        let mut e = Transition {
            run: "r".into(),
            task: 0,
            node: 1,
            child: 2,
            stage: 0,
            step: 0,
            raw: "raw text".into(),
            action: crate::Action::text("t"),
            tool_call: Some(crate::ToolCall::new("pick", serde_json::json!({"b": 1, "a": 2}))),
            feedback: None,
            child_hash: "h".into(),
            valid: true,
            failure_class: None,
            stage_closed: false,
            stage_success: None,
            stage_failure: None,
            model_call: None,
        };
        let s = schema(EventKind::Transition);
        let at = |name: &str| s.index_of(name).unwrap();
        let cells = row(&Event::Transition(e.clone()), 0);
        let args = r#"{"a":2,"b":1}"#;
        assert_eq!(cells[at("tool_arguments")], Cell::Str(args.into()));
        let want = action_digest("turn", Some("t"), Some("pick"), Some(args.as_bytes()), None);
        assert_eq!(cells[at("action_digest")], Cell::Bytes(want.to_vec()));
        // Malformed output is told apart by its raw text, which a turn's is not.
        e.action = crate::Action::Malformed { raw: "raw text".into() };
        e.tool_call = None;
        let cells = row(&Event::Transition(e), 0);
        let want = action_digest("malformed", None, None, None, Some("raw text"));
        assert_eq!(cells[at("action_digest")], Cell::Bytes(want.to_vec()));
    }
}
