//! `magma metrics`: the paper's Table 2 (collection resources and data
//! yield) for chosen runs side by side, computed from the views, with the
//! transitions spent per positive example.

use std::collections::BTreeMap;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use serde_json::{Map, Value};

use crate::LakeSession;
use crate::error::{Error, Result};
use crate::format::{Format, render};
use crate::session::sql_literal;

/// A result as JSON row objects (small results only).
pub fn rows(session: &LakeSession, sql: &str) -> Result<Vec<Map<String, Value>>> {
    json_rows(session.query(sql, false)?)
}

pub(crate) fn json_rows((schema, batches): (SchemaRef, Vec<RecordBatch>)) -> Result<Vec<Map<String, Value>>> {
    let text = render(&schema, &batches, Format::Json)?;
    let v: Vec<Value> = serde_json::from_str(&text).map_err(|e| Error::Usage(format!("result JSON: {e}")))?;
    Ok(v.into_iter().filter_map(|r| if let Value::Object(m) = r { Some(m) } else { None }).collect())
}

/// One column of the table.
#[derive(Clone, Debug, PartialEq)]
pub struct RunColumn {
    pub run: String,
    pub collector: String,
    pub policy: String,
}

/// The table: a label and one cell per run on each row.
#[derive(Clone, Debug, PartialEq)]
pub struct Table2 {
    pub runs: Vec<RunColumn>,
    pub rows: Vec<(String, Vec<String>)>,
}

fn int(v: Option<&Value>) -> i64 {
    v.and_then(Value::as_i64).unwrap_or(0)
}

fn text(v: Option<&Value>) -> String {
    v.and_then(Value::as_str).unwrap_or("").to_string()
}

/// Computes the table for `runs` (all runs of the lake when empty).
pub fn table2(session: &LakeSession, runs: &[String]) -> Result<Table2> {
    let all = session.lake().runs()?;
    for r in runs {
        session.lake().require_run(r)?;
    }
    let chosen: Vec<String> = if runs.is_empty() { all } else { runs.to_vec() };
    if chosen.is_empty() {
        return Err(Error::Usage(format!("{} has no runs", session.lake().root().display())));
    }
    let list = chosen.iter().map(|r| sql_literal(r)).collect::<Vec<_>>().join(", ");
    let filter = format!("WHERE run IN ({list})");
    let col = |run: &str| chosen.iter().position(|r| r == run);
    let n = chosen.len();

    let mut columns: Vec<RunColumn> =
        chosen.iter().map(|r| RunColumn { run: r.clone(), collector: String::new(), policy: String::new() }).collect();
    let mut coverage = vec![String::from("-"); n];
    let mut reached = vec![String::from("-"); n];
    let mut completed = vec![String::from("-"); n];
    // The three views at once (they read the same files).
    let mut results = session
        .query_all(&[
            format!("SELECT * FROM stage_coverage {filter}"),
            format!("SELECT * FROM budget {filter}"),
            format!("SELECT * FROM proposals {filter}"),
        ])
        .into_iter();
    let mut next = || json_rows(results.next().expect("three results")?);
    let (coverage_rows, budget_rows, proposal_rows) = (next()?, next()?, next()?);
    for r in coverage_rows {
        let Some(i) = col(&text(r.get("run"))) else { continue };
        columns[i].collector = text(r.get("collector"));
        columns[i].policy = text(r.get("policy"));
        let planned = int(r.get("stages_planned"));
        let got = int(r.get("stages_reached"));
        coverage[i] = match r.get("coverage").and_then(Value::as_f64) {
            Some(c) => format!("{:.2}%", 100.0 * c),
            None => "-".into(),
        };
        reached[i] = format!("{got} / {planned}");
        completed[i] = format!("{} / {planned}", int(r.get("stages_completed")));
    }

    // Model calls per (role, model), in a fixed role order.
    let mut calls: BTreeMap<(usize, String, String), Vec<i64>> = BTreeMap::new();
    let mut transitions = vec![0i64; n];
    let mut positives = vec![0i64; n];
    for r in budget_rows {
        let Some(i) = col(&text(r.get("run"))) else { continue };
        let value = int(r.get("value"));
        match text(r.get("resource")).as_str() {
            "model_calls" => {
                let role = text(r.get("role"));
                let order = ROLE_ORDER.iter().position(|x| *x == role).unwrap_or(ROLE_ORDER.len());
                calls.entry((order, role, text(r.get("model")))).or_insert_with(|| vec![0; n])[i] += value;
            }
            "transitions" => transitions[i] = value,
            "positive_examples" => positives[i] = value,
            _ => {}
        }
    }
    let mut proposed = vec![[0i64; 2]; n];
    let mut validated = vec![[0i64; 2]; n];
    for r in proposal_rows {
        let Some(i) = col(&text(r.get("run"))) else { continue };
        let k = usize::from(text(r.get("kind")) == "recovery");
        proposed[i][k] = int(r.get("proposed"));
        validated[i][k] = int(r.get("validated"));
    }

    let mut out: Vec<(String, Vec<String>)> = Vec::new();
    for ((_, role, model), v) in calls {
        out.push((format!("{role} calls ({model})"), v.iter().map(i64::to_string).collect()));
    }
    out.push(("simulator transitions".into(), transitions.iter().map(i64::to_string).collect()));
    out.push(("stage coverage".into(), coverage));
    out.push(("stages reached".into(), reached));
    out.push(("stages completed".into(), completed));
    out.push(("positive examples".into(), positives.iter().map(i64::to_string).collect()));
    out.push((
        "transitions per positive".into(),
        (0..n)
            .map(|i| {
                if positives[i] == 0 {
                    "-".to_string()
                } else {
                    format!("{:.2}", transitions[i] as f64 / positives[i] as f64)
                }
            })
            .collect(),
    ));
    let share = |i: usize, ks: &[usize]| {
        let p: i64 = ks.iter().map(|&k| proposed[i][k]).sum();
        let v: i64 = ks.iter().map(|&k| validated[i][k]).sum();
        if p == 0 { "-".to_string() } else { format!("{v} / {p} ({:.1}%)", 100.0 * v as f64 / p as f64) }
    };
    out.push(("coach proposals validated".into(), (0..n).map(|i| share(i, &[0, 1])).collect()));
    out.push(("  corrections".into(), (0..n).map(|i| share(i, &[0])).collect()));
    out.push(("  recoveries".into(), (0..n).map(|i| share(i, &[1])).collect()));
    Ok(Table2 { runs: columns, rows: out })
}

/// Roles in the order the table lists them.
const ROLE_ORDER: &[&str] = &["policy", "expert", "coach_diagnosis", "coach_correction", "simuser"];

impl Table2 {
    /// The table as aligned text: a header of runs (with collector and
    /// policy beneath), then one line per row.
    pub fn render(&self) -> String {
        let mut header: Vec<Vec<String>> = vec![vec!["".into(), "".into(), "".into()]];
        for c in &self.runs {
            header.push(vec![c.run.clone(), c.collector.clone(), c.policy.clone()]);
        }
        let mut widths: Vec<usize> =
            header.iter().map(|h| h.iter().map(|s| s.chars().count()).max().unwrap_or(0)).collect();
        for (label, cells) in &self.rows {
            widths[0] = widths[0].max(label.chars().count());
            for (i, c) in cells.iter().enumerate() {
                widths[i + 1] = widths[i + 1].max(c.chars().count());
            }
        }
        let mut s = String::new();
        for line in 0..3 {
            let cells: Vec<String> = header
                .iter()
                .enumerate()
                .map(|(i, h)| {
                    if i == 0 {
                        format!("{:<w$}", h[line], w = widths[0])
                    } else {
                        format!("{:>w$}", h[line], w = widths[i])
                    }
                })
                .collect();
            s.push_str(cells.join("  ").trim_end());
            s.push('\n');
        }
        s.push_str(&widths.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>().join("  "));
        s.push('\n');
        for (label, cells) in &self.rows {
            let mut line = format!("{label:<w$}", w = widths[0]);
            for (i, c) in cells.iter().enumerate() {
                line.push_str(&format!("  {c:>w$}", w = widths[i + 1]));
            }
            s.push_str(&line);
            s.push('\n');
        }
        s
    }
}
