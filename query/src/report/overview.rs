//! The report's overview: the runs, Table 2 (`metrics::table2`), the
//! paper's column beside runs of its plan, and the data of each chart, every
//! number from the views `magma metrics` reads (`stage_progress`,
//! `stage_coverage`, `budget`, `subtree_success`) or a plain count of a
//! table.

use std::collections::BTreeMap;

use serde_json::{Map, Value, json};

use super::paper::{self, Ours, Tier};
use crate::LakeSession;
use crate::error::Result;
use crate::metrics::{rows, table2};

/// A run as the report lists it.
#[derive(Clone, Debug)]
pub struct RunInfo {
    pub run: String,
    pub collector: String,
    pub policy: String,
    pub coach: String,
    pub seed: i64,
    pub tasks: i64,
    /// The plan's name (`run.json`), when recorded.
    pub plan: Option<String>,
    pub branching: Option<i64>,
}

fn text(r: &Map<String, Value>, k: &str) -> String {
    r.get(k).and_then(Value::as_str).unwrap_or("").to_string()
}

fn int(r: &Map<String, Value>, k: &str) -> i64 {
    r.get(k).and_then(Value::as_i64).unwrap_or(0)
}

/// The chosen runs' rows of `runs`, in the order chosen.
pub fn run_infos(session: &LakeSession, chosen: &[String], filter: &str) -> Result<Vec<RunInfo>> {
    let mut by_run: BTreeMap<String, RunInfo> = BTreeMap::new();
    for r in rows(session, &format!("SELECT run, collector, policy, coach, seed, tasks, config FROM runs {filter}"))? {
        let config: Value = serde_json::from_str(&text(&r, "config")).unwrap_or(Value::Null);
        let info = RunInfo {
            run: text(&r, "run"),
            collector: text(&r, "collector"),
            policy: text(&r, "policy"),
            coach: text(&r, "coach"),
            seed: int(&r, "seed"),
            tasks: int(&r, "tasks"),
            plan: config["plan"]["name"].as_str().map(str::to_string),
            branching: config["branching"].as_i64(),
        };
        by_run.insert(info.run.clone(), info);
    }
    // A run directory whose run_started batch is not committed yet has no
    // row: it is listed with what its name says.
    Ok(chosen
        .iter()
        .map(|run| {
            by_run.remove(run).unwrap_or_else(|| RunInfo {
                run: run.clone(),
                collector: String::new(),
                policy: String::new(),
                coach: String::new(),
                seed: 0,
                tasks: 0,
                plan: None,
                branching: None,
            })
        })
        .collect())
}

/// The overview's data (everything but the task list) of `runs`, which
/// `filter` (`WHERE run IN (...)`) selects.
pub fn overview(session: &LakeSession, runs: &[RunInfo], filter: &str) -> Result<Value> {
    if runs.is_empty() {
        return Ok(json!({ "runs": [], "table2": null, "paper": [], "paper_plan": paper::PAPER_PLAN, "charts": {} }));
    }
    let names: Vec<String> = runs.iter().map(|r| r.run.clone()).collect();
    let t = table2(session, &names)?;
    let table_json = json!({
        "runs": t.runs.iter().map(|c| json!([c.run, c.collector, c.policy])).collect::<Vec<_>>(),
        "rows": t.rows.iter().map(|(label, cells)| json!([label, cells])).collect::<Vec<_>>(),
    });

    let queries = [
        // 0: stage coverage per scenario
        format!(
            "SELECT run, scenario, COUNT(*) AS planned,
                    SUM(CASE WHEN reached THEN 1 ELSE 0 END) AS reached,
                    SUM(CASE WHEN completed THEN 1 ELSE 0 END) AS completed
             FROM stage_progress {filter} GROUP BY run, scenario ORDER BY run, scenario"
        ),
        // 1: stage coverage per stage index
        format!(
            "SELECT run, stage, COUNT(*) AS planned,
                    SUM(CASE WHEN reached THEN 1 ELSE 0 END) AS reached,
                    SUM(CASE WHEN completed THEN 1 ELSE 0 END) AS completed
             FROM stage_progress {filter} GROUP BY run, stage ORDER BY run, stage"
        ),
        // 2: where each task stops: its first planned stage not completed
        // (NULL: every stage completed), and how many stages it plans.
        format!(
            "SELECT run, stop, COUNT(*) AS tasks FROM (
                 SELECT run, task, MIN(CASE WHEN NOT completed THEN stage END) AS stop
                 FROM stage_progress {filter} GROUP BY run, task) t
             GROUP BY run, stop ORDER BY run, stop"
        ),
        // 3: the failure taxonomy: failed stage rollouts by failure class
        format!(
            "SELECT run, COALESCE(failure_class, 'unclassified') AS failure_class, COUNT(*) AS rollouts
             FROM rollouts {filter} AND NOT success GROUP BY 1, 2 ORDER BY 1, 2"
        ),
        // 4: latency per role and model
        format!(
            "SELECT run, role, model, COUNT(*) AS calls, AVG(latency_ms) AS latency_ms_mean,
                    approx_percentile_cont(latency_ms, 0.5) AS latency_ms_p50,
                    approx_percentile_cont(latency_ms, 0.9) AS latency_ms_p90,
                    MAX(latency_ms) AS latency_ms_max
             FROM model_calls {filter} GROUP BY run, role, model ORDER BY run, role, model"
        ),
        // 5: the budget (tokens per role and model, transitions, positives)
        format!("SELECT * FROM budget {filter} ORDER BY run, resource, role, model"),
        // 6: subtree success over the step within the stage
        format!(
            "SELECT run, step, COUNT(*) AS actions, AVG(succ) AS succ_mean,
                    SUM(CASE WHEN succ > 0 THEN 1 ELSE 0 END) AS actions_succeeding
             FROM subtree_success {filter} AND succ IS NOT NULL GROUP BY run, step ORDER BY run, step"
        ),
        // 7: coverage per run
        format!("SELECT run, coverage, stages_planned, stages_reached, stages_completed FROM stage_coverage {filter}"),
    ];
    let mut results = Vec::with_capacity(queries.len());
    for r in session.query_all(&queries) {
        results.push(crate::metrics::json_rows(r?)?);
    }
    let [coverage_scenario, coverage_stage, stops, failures, latency, budget, depth, coverage]: [Vec<
        Map<String, Value>,
    >; 8] = results.try_into().expect("eight queries");

    // Served models report latency and tokens; the stand-ins neither.
    let mut tokens: BTreeMap<(String, String, String), (Value, Value)> = BTreeMap::new();
    let mut ours: BTreeMap<String, Ours> = BTreeMap::new();
    for r in &budget {
        let o = ours.entry(text(r, "run")).or_default();
        let value = int(r, "value");
        match text(r, "resource").as_str() {
            "model_calls" => {
                match paper::tier(&text(r, "model")) {
                    Some(Tier::Large) => o.large_calls += value,
                    Some(Tier::Small) => o.small_calls += value,
                    None => o.other_calls += value,
                }
                tokens.insert(
                    (text(r, "run"), text(r, "role"), text(r, "model")),
                    (
                        r.get("prompt_tokens").cloned().unwrap_or(Value::Null),
                        r.get("completion_tokens").cloned().unwrap_or(Value::Null),
                    ),
                );
            }
            "transitions" => o.transitions = value,
            "positive_examples" => o.positives = value,
            _ => {}
        }
    }
    for r in &coverage {
        ours.entry(text(r, "run")).or_default().coverage = r.get("coverage").and_then(Value::as_f64);
    }
    let served: Vec<Value> = latency
        .iter()
        .filter_map(|r| {
            let key = (text(r, "run"), text(r, "role"), text(r, "model"));
            let (prompt, completion) = tokens.get(&key).cloned().unwrap_or((Value::Null, Value::Null));
            let mean = r.get("latency_ms_mean").and_then(Value::as_f64).unwrap_or(0.0);
            if mean <= 0.0 && prompt.is_null() && completion.is_null() {
                return None;
            }
            let mut row = r.clone();
            row.insert("prompt_tokens".into(), prompt);
            row.insert("completion_tokens".into(), completion);
            Some(Value::Object(row))
        })
        .collect();

    let paper = paper::paper_table2()?;
    let comparisons: Vec<Value> = runs
        .iter()
        .filter(|r| r.plan.as_deref() == Some(paper::PAPER_PLAN))
        .filter_map(|r| {
            let column = paper.get(&r.collector)?;
            Some(paper::comparison(&r.run, &r.collector, &ours.get(&r.run).cloned().unwrap_or_default(), column))
        })
        .collect();

    let run_list: Vec<Value> = runs
        .iter()
        .map(|r| {
            json!({
                "run": r.run, "collector": r.collector, "policy": r.policy, "coach": r.coach,
                "seed": r.seed, "tasks": r.tasks, "plan": r.plan, "branching": r.branching,
            })
        })
        .collect();
    Ok(json!({
        "runs": run_list,
        "table2": table_json,
        "paper": comparisons,
        "paper_plan": paper::PAPER_PLAN,
        "charts": {
            "coverage_scenario": coverage_scenario,
            "coverage_stage": coverage_stage,
            "stops": stops,
            "failures": failures,
            "served": served,
            "depth": depth,
        },
    }))
}
