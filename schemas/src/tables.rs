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
    /// A string cell whose UTF-8 text `write` appends to the buffer it is given.
    fn text(&mut self, write: impl FnOnce(&mut Vec<u8>));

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
        EventKind::ModelCall => vec![
            f("call", I64, false),
            f("node", I64, false),
            f("role", S, false),
            f("model", S, false),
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
            out.opt_str(e.tool_call.as_ref().map(|c| c.name.as_str()));
            match &e.tool_call {
                Some(c) => out.text(|buf| write_canonical_object(&c.arguments, buf)),
                None => out.null(),
            }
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
        Event::ModelCall(e) => {
            out.i32(e.task as i32);
            out.i64(e.call as i64);
            out.i64(e.node as i64);
            out.str(e.role.name());
            out.str(&e.model);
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
}
