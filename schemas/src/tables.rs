//! The Parquet projection: the explicit Arrow schema of every table and the
//! row each event becomes. `run` is not stored in the files: it is the Hive
//! partition (`tables/TABLE/run=RUN/`), so every reader that understands Hive
//! partitioning (DataFusion, DuckDB, Polars, pyarrow, Spark) sees it on every
//! row. Ids are signed 64-bit (Spark has no unsigned types); timestamps are
//! microseconds in UTC (Spark rejects nanoseconds).

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, TimeUnit};
use serde_json::Value;

use crate::canonical_json;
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

impl Cell {
    fn opt_str(v: Option<impl Into<String>>) -> Cell {
        v.map_or(Cell::Null, |s| Cell::Str(s.into()))
    }
    fn opt_i64(v: Option<u64>) -> Cell {
        v.map_or(Cell::Null, |x| Cell::I64(x as i64))
    }
    fn opt_i32(v: Option<u32>) -> Cell {
        v.map_or(Cell::Null, |x| Cell::I32(x as i32))
    }
    fn json(v: &Value) -> Cell {
        Cell::Str(canonical_json(v))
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

fn class(c: Option<crate::FailureClass>) -> Cell {
    Cell::opt_str(c.map(|c| c.name()))
}

/// The row of `event`, in the column order of `schema(event.kind())`.
pub fn row(event: &Event, log_time_ns: u64) -> Vec<Cell> {
    let mut r = Vec::with_capacity(24);
    match event {
        Event::RunStarted(e) => {
            r.extend([
                Cell::I32(e.format as i32),
                Cell::Str(e.collector.clone()),
                Cell::I64(e.seed as i64),
                Cell::Str(e.policy.clone()),
                Cell::Str(e.coach.clone()),
                Cell::I32(e.tasks as i32),
                Cell::json(&e.config),
                Cell::json(&serde_json::to_value(&e.versions).expect("map")),
            ]);
        }
        Event::TaskStarted(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::Str(e.scenario.clone()),
            Cell::Str(e.block.clone()),
            Cell::I64(e.seed as i64),
            Cell::I32(e.stages as i32),
            Cell::json(&e.spec),
        ]),
        Event::StageStarted(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::I32(e.stage as i32),
            Cell::I64(e.node as i64),
            Cell::I64(e.stage_seed as i64),
            Cell::I32(e.steps_min as i32),
            Cell::I32(e.steps_budget as i32),
            Cell::Str(e.instruction.clone()),
            Cell::json(&e.perturbations),
            Cell::I32(e.perturbations.as_array().map_or(0, |a| a.len()) as i32),
        ]),
        Event::Node(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::I64(e.node as i64),
            Cell::opt_i64(e.parent),
            Cell::I32(e.stage as i32),
            Cell::I32(e.depth as i32),
            Cell::Str(e.state_hash.clone()),
            Cell::Str(e.origin.name().into()),
        ]),
        Event::Transition(e) => {
            let (kind, text) = match &e.action {
                crate::Action::Turn { text, .. } => ("turn", Some(text.clone())),
                crate::Action::Malformed { .. } => ("malformed", None),
            };
            r.extend([
                Cell::I32(e.task as i32),
                Cell::I64(e.node as i64),
                Cell::I64(e.child as i64),
                Cell::I32(e.stage as i32),
                Cell::I32(e.step as i32),
                Cell::Str(e.raw.clone()),
                Cell::Str(kind.into()),
                Cell::opt_str(text),
                Cell::opt_str(e.tool_call.as_ref().map(|c| c.name.clone())),
                Cell::opt_str(e.tool_call.as_ref().map(|c| canonical_json(&Value::Object(c.arguments.clone())))),
                Cell::opt_str(
                    e.feedback
                        .as_ref()
                        .map(|f| serde_json::to_value(f.status).expect("status").as_str().expect("str").to_string()),
                ),
                Cell::opt_str(e.feedback.as_ref().map(|f| f.code.clone())),
                Cell::opt_str(e.feedback.as_ref().map(|f| f.text.clone())),
                Cell::Str(e.child_hash.clone()),
                Cell::Bool(e.valid),
                class(e.failure_class),
                Cell::Bool(e.stage_closed),
                e.stage_success.map_or(Cell::Null, Cell::Bool),
                class(e.stage_failure),
                Cell::opt_i64(e.model_call),
            ]);
        }
        Event::ModelCall(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::I64(e.call as i64),
            Cell::I64(e.node as i64),
            Cell::Str(e.role.name().into()),
            Cell::Str(e.model.clone()),
            Cell::json(&e.request),
            Cell::Str(e.response.clone()),
            e.parsed.as_ref().map_or(Cell::Null, Cell::json),
            Cell::opt_str(e.parse_error.clone()),
            Cell::F64(e.latency_ms),
            Cell::opt_i32(e.prompt_tokens),
            Cell::opt_i32(e.completion_tokens),
        ]),
        Event::Intervention(e) => {
            r.extend([
                Cell::I32(e.task as i32),
                Cell::I64(e.intervention as i64),
                Cell::I64(e.leaf as i64),
                Cell::I32(e.stage as i32),
                class(e.failure_class),
                Cell::I32(e.diagnosed_step as i32),
                Cell::Str(e.diagnosis.clone()),
                Cell::json(&serde_json::to_value(&e.candidates).expect("candidates")),
                Cell::I32(e.candidates.len() as i32),
                Cell::json(&serde_json::to_value(&e.model_calls).expect("ids")),
            ]);
            for kind in [crate::events::CandidateKind::Correction, crate::events::CandidateKind::Recovery] {
                let mut of_kind = e.candidates.iter().filter(|c| c.kind == kind);
                let c = of_kind.next();
                debug_assert!(of_kind.next().is_none(), "two {kind:?} candidates in one intervention");
                r.extend([
                    Cell::opt_i64(c.map(|c| c.node)),
                    Cell::opt_i64(c.and_then(|c| c.child)),
                    c.map_or(Cell::Null, |c| Cell::json(&serde_json::to_value(&c.action).expect("action"))),
                ]);
            }
        }
        Event::Rollout(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::I64(e.rollout as i64),
            Cell::I64(e.root as i64),
            Cell::I64(e.leaf as i64),
            Cell::I32(e.stage as i32),
            Cell::Bool(e.success),
            class(e.failure_class),
            Cell::I32(e.steps as i32),
        ]),
        Event::RolloutEdge(e) => r.extend([
            Cell::I32(e.task as i32),
            Cell::I64(e.rollout as i64),
            Cell::I64(e.node as i64),
            Cell::I64(e.child as i64),
            Cell::I32(e.stage as i32),
        ]),
    }
    r.push(Cell::Ts((log_time_ns / 1_000) as i64));
    r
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
