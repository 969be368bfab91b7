//! `magma export sft`: the selected (state, action) pairs of a run as a
//! supervised fine-tuning dataset in the Hugging Face TRL conversational
//! prompt-completion form, sharded in the Hub layout
//! (`data/train-00000-of-0000N.parquet` or `.jsonl.zst`) with a dataset card.
//!
//! One row per row of the `selected` view:
//! - `prompt`: the messages the policy saw in the state (system message
//!   with the tools as rendered to the policy, user instructions, earlier
//!   assistant turns with their `tool_calls`, `tool` messages with the
//!   feedback), the `chat_messages` the first policy call logged in that
//!   state names (`model_calls.messages`), with what that call left out to
//!   fit the model's context window left out again
//!   (`request.context.shortening`), so the prompt is the one sent; or
//!   rebuilt by replay when the state has none;
//! - `completion`: the selected assistant turn, one message;
//! - `tools`: the OpenAI `tools` list (JSON schemas) as canonical JSON text,
//!   the task's (`tasks.tools`);
//! - lineage: run, task, stage, node, child, scenario, block, origin,
//!   source, rollouts, successes, succ, intervention, prompt_call,
//!   action_call: the events the row came from.
//!
//! Tool-call `arguments` are canonical JSON text (sorted keys, no spaces)
//! everywhere. Rows are ordered by (task, node) and every writer setting is
//! fixed, so exporting twice gives byte-identical files.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, Fields, Schema, SchemaRef};
use magma_lake::lake_replay::node_state;
use magma_schemas::chat::{ChatMessage, action_message};
use magma_schemas::context::Shortening;
use magma_schemas::{Action, ToolCall, canonical_json};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde_json::{Map, Value, json};

use crate::LakeSession;
use crate::error::{Error, Result};
use crate::metrics::rows;
use crate::session::sql_literal;

/// Rows per shard unless told otherwise.
pub const SHARD_ROWS_DEFAULT: usize = 20_000;
/// zstd level of both formats.
const ZSTD_LEVEL: i32 = 3;

/// The shards' format (`--format`): Parquet, or zstd-compressed JSON lines.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ExportFormat {
    Parquet,
    Jsonl,
}

impl ExportFormat {
    fn extension(self) -> &'static str {
        match self {
            ExportFormat::Parquet => "parquet",
            ExportFormat::Jsonl => "jsonl.zst",
        }
    }
}

/// What an export wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportReport {
    pub rows: usize,
    pub files: Vec<PathBuf>,
    /// Rows per (scenario, origin, source).
    pub counts: BTreeMap<(String, String, String), usize>,
    /// States whose prompt had to be rebuilt by replay (no policy call there).
    pub replayed_prompts: usize,
}

fn message_type() -> DataType {
    let function =
        Fields::from(vec![Field::new("name", DataType::Utf8, false), Field::new("arguments", DataType::Utf8, false)]);
    let call = Fields::from(vec![
        Field::new("id", DataType::Utf8, false),
        Field::new("type", DataType::Utf8, false),
        Field::new("function", DataType::Struct(function), false),
    ]);
    let message = Fields::from(vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("content", DataType::Utf8, false),
        Field::new("tool_calls", DataType::List(Arc::new(Field::new("item", DataType::Struct(call), false))), false),
        Field::new("tool_call_id", DataType::Utf8, true),
    ]);
    DataType::List(Arc::new(Field::new("item", DataType::Struct(message), false)))
}

/// The schema of a shard.
pub fn sft_schema() -> SchemaRef {
    use DataType::{Float64 as F, Int32 as I32, Int64 as I64, Utf8 as S};
    Arc::new(Schema::new(vec![
        Field::new("prompt", message_type(), false),
        Field::new("completion", message_type(), false),
        Field::new("tools", S, false),
        Field::new("run", S, false),
        Field::new("task", I32, false),
        Field::new("stage", I32, false),
        Field::new("node", I64, false),
        Field::new("child", I64, true),
        Field::new("scenario", S, false),
        Field::new("block", S, false),
        Field::new("origin", S, false),
        Field::new("source", S, false),
        Field::new("rollouts", I64, true),
        Field::new("successes", I64, true),
        Field::new("succ", F, true),
        Field::new("intervention", I64, true),
        Field::new("repair_position", I32, true),
        Field::new("prompt_call", I64, true),
        Field::new("action_call", I64, true),
    ]))
}

/// A message as a row value: every field present, arguments canonical.
fn message_value(m: &ChatMessage) -> Value {
    let calls: Vec<Value> = m
        .tool_calls
        .iter()
        .map(|c| {
            let args = serde_json::from_str::<Value>(&c.function.arguments)
                .map(|v| canonical_json(&v))
                .unwrap_or_else(|_| c.function.arguments.clone());
            json!({"id": c.id, "type": c.kind, "function": {"name": c.function.name, "arguments": args}})
        })
        .collect();
    json!({"role": m.role, "content": m.content, "tool_calls": calls, "tool_call_id": m.tool_call_id})
}

fn int(r: &Map<String, Value>, k: &str) -> Option<i64> {
    r.get(k).and_then(Value::as_i64)
}

fn text(r: &Map<String, Value>, k: &str) -> Option<String> {
    r.get(k).and_then(Value::as_str).map(String::from)
}

/// A row of `table` (of `run`) that breaks the lake's invariants: a data
/// error naming the table's folder and the row.
fn bad_row(session: &LakeSession, table: &str, run: &str, message: String) -> Error {
    Error::corrupt(session.lake().table_dir(table, run), message)
}

/// The action of a selected row: its logged transition, or the label.
/// `bad(table, message)` names a row the lake should not hold.
fn action_of(r: &Map<String, Value>, bad: &dyn Fn(&str, String) -> Error) -> Result<(Action, String)> {
    let node = int(r, "node").unwrap_or(-1);
    if let Some(label) = text(r, "label_action") {
        let a: Action = serde_json::from_str(&label)
            .map_err(|e| bad("interventions", format!("label action of node {node}: {e}")))?;
        let raw = magma_schemas::chat::render_raw(&a);
        return Ok((a, raw));
    }
    let raw = text(r, "raw").unwrap_or_default();
    if text(r, "action_kind").as_deref() == Some("malformed") {
        return Ok((Action::Malformed { raw: raw.clone() }, raw));
    }
    let call = match text(r, "tool_name") {
        Some(name) => {
            let args = text(r, "tool_arguments").unwrap_or_else(|| "{}".into());
            let v: Value = serde_json::from_str(&args)
                .map_err(|e| bad("transitions", format!("node {node}: tool_arguments {args:?}: {e}")))?;
            Some(
                ToolCall::try_new(name, v)
                    .map_err(|e| bad("transitions", format!("node {node}: tool_arguments {args:?}: {e}")))?,
            )
        }
        None => None,
    };
    Ok((Action::Turn { text: text(r, "text").unwrap_or_default(), call }, raw))
}

/// Exports the selected rows of `run` into `out`.
pub fn export_sft(
    session: &LakeSession,
    run: &str,
    out: &Path,
    format: ExportFormat,
    shard_rows: usize,
) -> Result<ExportReport> {
    session.lake().require_run(run)?;
    if session.lake().contains(out) {
        return Err(Error::Usage(format!(
            "--out {} is inside the lake {}, which only `magma gen` writes; export outside it",
            out.display(),
            session.lake().root().display()
        )));
    }
    if shard_rows == 0 {
        return Err(Error::Usage("--shard-rows must be at least 1".into()));
    }
    let run_q = sql_literal(run);
    let selected = rows(
        session,
        &format!(
            "SELECT s.task, s.stage, s.node, s.child, s.origin, s.source, s.rollouts, s.successes, s.succ,
                    s.intervention, s.label_action, s.repair_position, rp.prompt AS repair_prompt,
                    tk.scenario, tk.block, n.depth,
                    t.raw, t.action_kind, t.text, t.tool_name, t.tool_arguments, t.model_call AS action_call
             FROM selected s
             JOIN tasks tk ON tk.run = s.run AND tk.task = s.task
             JOIN nodes n ON n.run = s.run AND n.node = s.node
             LEFT JOIN transitions t ON t.run = s.run AND t.node = s.node AND t.child = s.child
             LEFT JOIN repair_steps rp ON rp.run = s.run AND rp.intervention = s.intervention
                                      AND rp.position = s.repair_position
             WHERE s.run = {run_q}
             ORDER BY s.task, s.node, s.repair_position NULLS FIRST"
        ),
    )?;
    // The first policy (or expert) call in each selected state names the
    // chat the policy saw there (`model_calls.messages`, ids into
    // `chat_messages`).
    let first = format!(
        "first AS (
             SELECT m.node, MIN(m.call) AS call FROM model_calls m
             JOIN (SELECT DISTINCT node FROM selected WHERE run = {run_q}) s ON s.node = m.node
             WHERE m.run = {run_q} AND m.role IN ('policy', 'expert') AND cardinality(m.messages) > 0
             GROUP BY m.node
         )"
    );
    let calls = rows(
        session,
        &format!(
            "WITH {first},
             ids AS (
                 SELECT f.node, f.call, cardinality(m.messages) AS n, unnest(m.messages) AS message FROM first f
                 JOIN model_calls m ON m.run = {run_q} AND m.call = f.call
             )
             SELECT i.node, i.call, i.n, i.message, c.position, c.role, c.content, c.tool_calls, c.tool_call_id
             FROM ids i LEFT JOIN chat_messages c ON c.run = {run_q} AND c.message = i.message
             ORDER BY i.node, c.position"
        ),
    )?;
    let bad = |table: &str, message: String| bad_row(session, table, run, message);
    let mut prompts: BTreeMap<i64, (i64, Vec<ChatMessage>)> = BTreeMap::new();
    let mut expected: BTreeMap<i64, i64> = BTreeMap::new();
    for c in calls {
        let (Some(node), Some(call), Some(n)) = (int(&c, "node"), int(&c, "call"), int(&c, "n")) else {
            continue;
        };
        let message = int(&c, "message").unwrap_or(-1);
        let (Some(role), Some(content)) = (text(&c, "role"), text(&c, "content")) else {
            return Err(bad(
                "model_calls",
                format!("call {call} names chat message {message}, which the lake does not hold"),
            ));
        };
        let tool_calls = match text(&c, "tool_calls") {
            Some(t) => serde_json::from_str(&t)
                .map_err(|e| bad("chat_messages", format!("tool_calls of chat message {message}: {e}")))?,
            None => vec![],
        };
        let m = ChatMessage { role, content, tool_calls, tool_call_id: text(&c, "tool_call_id") };
        prompts.entry(node).or_insert_with(|| (call, Vec::new())).1.push(m);
        expected.insert(node, n);
    }
    for (node, (call, msgs)) in &prompts {
        if msgs.len() as i64 != expected[node] {
            return Err(bad(
                "chat_messages",
                format!(
                    "call {call} names {} chat messages, but the lake holds {} rows for them",
                    expected[node],
                    msgs.len()
                ),
            ));
        }
    }
    // What those calls left out of the chat to fit the model's window
    // (`request.context.shortening`): the prompt is the chat as sent.
    let mut shortenings: BTreeMap<i64, Shortening> = BTreeMap::new();
    for r in rows(
        session,
        &format!(
            "WITH {first} SELECT f.call, m.request FROM first f
             JOIN model_calls m ON m.run = {run_q} AND m.call = f.call
             WHERE strpos(m.request, '\"shortening\"') > 0"
        ),
    )? {
        let (Some(call), Some(request)) = (int(&r, "call"), text(&r, "request")) else { continue };
        let request: Value = serde_json::from_str(&request)
            .map_err(|e| bad("model_calls", format!("request of call {call} is not JSON: {e}")))?;
        let s = Shortening::of_request(&request).map_err(|e| bad("model_calls", format!("call {call}: {e}")))?;
        shortenings.insert(call, s);
    }
    let tools: BTreeMap<i64, String> = rows(session, &format!("SELECT task, tools FROM tasks WHERE run = {run_q}"))?
        .iter()
        .filter_map(|r| Some((int(r, "task")?, text(r, "tools")?)))
        .collect();

    let mut report = ExportReport { rows: 0, files: vec![], counts: BTreeMap::new(), replayed_prompts: 0 };
    let mut out_rows: Vec<Value> = Vec::with_capacity(selected.len());
    for r in &selected {
        let (Some(node), Some(task), Some(depth)) = (int(r, "node"), int(r, "task"), int(r, "depth")) else {
            return Err(bad("nodes", format!("a selected row without its node, task or depth: {r:?}")));
        };
        let tools = tools.get(&task).ok_or_else(|| bad("tasks", format!("no row for task {task}")))?;
        let (mut prompt, prompt_call) = match prompts.get(&node) {
            Some((call, msgs)) => match shortenings.get(call) {
                None => (msgs.clone(), Some(*call)),
                Some(s) => (s.apply(msgs).map_err(|e| bad("model_calls", format!("call {call}: {e}")))?, Some(*call)),
            },
            None => {
                let s = node_state(session.lake(), run, node as u64)?;
                report.replayed_prompts += 1;
                (s.history, None)
            }
        };
        // A later step of an autotraj repair: the chat at the node its
        // remainder starts from, then the repaired turns before it.
        let position = int(r, "repair_position");
        if position.is_some() {
            let intervention = int(r, "intervention").unwrap_or(-1);
            let more = text(r, "repair_prompt").ok_or_else(|| {
                bad("repair_steps", format!("repair step {position:?} of intervention {intervention} has no prompt"))
            })?;
            let more: Vec<ChatMessage> = serde_json::from_str(&more).map_err(|e| {
                bad("repair_steps", format!("prompt of repair step {position:?} of intervention {intervention}: {e}"))
            })?;
            prompt.extend(more);
        }
        let (action, raw) = action_of(r, &bad)?;
        let depth = depth + position.unwrap_or(0);
        let completion = action_message(&action, &raw, &format!("call_{depth}"));
        let scenario = text(r, "scenario").unwrap_or_default();
        let origin = text(r, "origin").unwrap_or_default();
        let source = text(r, "source").unwrap_or_default();
        *report.counts.entry((scenario.clone(), origin.clone(), source.clone())).or_default() += 1;
        out_rows.push(json!({
            "prompt": prompt.iter().map(message_value).collect::<Vec<_>>(),
            "completion": [message_value(&completion)],
            "tools": tools,
            "run": run,
            "task": int(r, "task"),
            "stage": int(r, "stage"),
            "node": node,
            "child": int(r, "child"),
            "scenario": scenario,
            "block": text(r, "block"),
            "origin": origin,
            "source": source,
            "rollouts": int(r, "rollouts"),
            "successes": int(r, "successes"),
            "succ": r.get("succ").and_then(Value::as_f64),
            "intervention": int(r, "intervention"),
            "repair_position": position,
            "prompt_call": prompt_call,
            "action_call": int(r, "action_call"),
        }));
    }
    report.rows = out_rows.len();

    let data = out.join("data");
    fs::create_dir_all(&data).map_err(|e| io(&data, e))?;
    // Shards of an earlier export with another row count would linger.
    for e in fs::read_dir(&data).map_err(|e| io(&data, e))? {
        let p = e.map_err(|e| io(&data, e))?.path();
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if name.starts_with("train-") {
            fs::remove_file(&p).map_err(|e| io(&p, e))?;
        }
    }
    let shards = out_rows.len().div_ceil(shard_rows).max(1);
    for i in 0..shards {
        let chunk = &out_rows[(i * shard_rows).min(out_rows.len())..((i + 1) * shard_rows).min(out_rows.len())];
        let path = data.join(format!("train-{i:05}-of-{shards:05}.{}", format.extension()));
        let tmp = data.join(format!(".tmp-train-{i:05}"));
        match format {
            ExportFormat::Parquet => write_parquet(&tmp, chunk)?,
            ExportFormat::Jsonl => write_jsonl_zst(&tmp, chunk)?,
        }
        fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
        report.files.push(path);
    }
    let config = session.lake().read_run_config(run)?;
    let card = dataset_card(run, &config, &report, format);
    let card_path = out.join("README.md");
    fs::write(&card_path, card).map_err(|e| io(&card_path, e))?;
    report.files.push(card_path);
    Ok(report)
}

fn io(p: &Path, e: std::io::Error) -> Error {
    Error::Io { path: p.to_path_buf(), message: e.to_string() }
}

fn write_parquet(path: &Path, rows: &[Value]) -> Result<()> {
    let schema = sft_schema();
    let mut decoder = arrow::json::ReaderBuilder::new(schema.clone())
        .build_decoder()
        .map_err(|e| Error::Internal(format!("SFT rows: {e}")))?;
    decoder.serialize(rows).map_err(|e| Error::Internal(format!("SFT rows: {e}")))?;
    let batch: RecordBatch = match decoder.flush().map_err(|e| Error::Internal(format!("SFT rows: {e}")))? {
        Some(b) => b,
        None => RecordBatch::new_empty(schema.clone()),
    };
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(ZSTD_LEVEL).expect("level")))
        .set_created_by(magma_lake::library_string())
        .build();
    let f = fs::File::create(path).map_err(|e| io(path, e))?;
    let failed = |e: parquet::errors::ParquetError| Error::Io { path: path.to_path_buf(), message: e.to_string() };
    let mut w = ArrowWriter::try_new(f, schema, Some(props)).map_err(failed)?;
    w.write(&batch).map_err(failed)?;
    w.close().map_err(failed)?;
    Ok(())
}

fn write_jsonl_zst(path: &Path, rows: &[Value]) -> Result<()> {
    let f = fs::File::create(path).map_err(|e| io(path, e))?;
    let mut z = zstd::Encoder::new(f, ZSTD_LEVEL).map_err(|e| io(path, e))?;
    for r in rows {
        z.write_all(serde_json::to_string(r).expect("row").as_bytes()).map_err(|e| io(path, e))?;
        z.write_all(b"\n").map_err(|e| io(path, e))?;
    }
    z.finish().map_err(|e| io(path, e))?.sync_all().map_err(|e| io(path, e))?;
    Ok(())
}

/// The dataset card: Hub front matter, provenance, counts, schema.
fn dataset_card(run: &str, config: &Value, report: &ExportReport, format: ExportFormat) -> String {
    let mut s = String::new();
    s.push_str("---\n");
    s.push_str("configs:\n- config_name: default\n  data_files:\n  - split: train\n");
    s.push_str(&format!("    path: data/train-*.{}\n", format.extension()));
    s.push_str("task_categories:\n- text-generation\ntags:\n- robotics\n- tool-calling\n- sft\n- magma-gen\n");
    s.push_str("---\n\n");
    s.push_str(&format!("# magma-lake SFT export of run `{run}`\n\n"));
    s.push_str(
        "Validated supervised fine-tuning data for a tool-calling robot policy, selected by\n\
         subtree success (MAGMA-GEN): for every reached state, the action whose re-executed\n\
         continuations most often completed the stage, kept only when that share is above zero.\n\n",
    );
    let field = |k: &str| config.get(k).map(|v| v.as_str().map(String::from).unwrap_or_else(|| v.to_string()));
    s.push_str("## Provenance\n\n");
    for k in ["collector", "policy", "coach", "seed", "branching", "injection"] {
        if let Some(v) = field(k) {
            s.push_str(&format!("- {k}: `{v}`\n"));
        }
    }
    if let Some(v) = config.get("versions").and_then(Value::as_object) {
        let list: Vec<String> = v.iter().map(|(k, v)| format!("{k} {}", v.as_str().unwrap_or(""))).collect();
        s.push_str(&format!("- versions: {}\n", list.join(", ")));
    }
    s.push_str(&format!("\n## Counts\n\n{} rows in {} shard(s).\n\n", report.rows, report.files.len()));
    s.push_str("| scenario | origin | source | rows |\n|---|---|---|---:|\n");
    for ((scenario, origin, source), n) in &report.counts {
        s.push_str(&format!("| {scenario} | {origin} | {source} | {n} |\n"));
    }
    s.push_str(
        "\n## Columns\n\n\
         - `prompt`: the messages the policy saw (OpenAI/TRL chat messages: `role`, `content`,\n  \
         `tool_calls` with `function.arguments` as canonical JSON text, `tool_call_id`).\n\
         - `completion`: one assistant message, the selected action.\n\
         - `tools`: the OpenAI `tools` list as JSON text (`json.loads` it for `apply_chat_template`).\n\
         - lineage: `run`, `task`, `stage`, `node` (the state), `child` (the transition taken; null\n  \
         for an unexecuted label), `scenario`, `block`, `origin` (policy_sample, coach_correction,\n  \
         coach_recovery, retry, repair), `source` (validated or label), `rollouts`, `successes`,\n  \
         `succ`, `intervention`, `repair_position` (an autotraj repair's later steps: a state never\n  \
         reached, whose prompt goes on from `node`'s with the repaired turns), `prompt_call` and\n  \
         `action_call` (model-call ids in the lake).\n\n\
         Rebuild any row's state with `magma replay state --lake LAKE --run RUN --node NODE`.\n",
    );
    s
}
