//! `magma eval`: a policy on a fixed suite (`data/suites/*.toml`), scored with
//! the paper's metrics (§5 "Benchmark and metrics"; Appendix "Supplementary
//! Analysis of Results"):
//!
//! - CSR, cumulative success rate: the fraction of tasks whose every subgoal
//!   succeeds.
//! - CGC, completed goal fraction before the first unrecoverable failure: per
//!   task, the subgoals completed before the first failed one over the
//!   task's subgoals, averaged over tasks. (A failed subgoal is final here:
//!   the rollout collector stops the task there.)
//! - Recovery rate, on the recovery suite: over the fixed set of perturbed
//!   subgoals (a non-empty perturbation schedule at stage start), the
//!   fraction the policy completes despite the injected errors. Each item
//!   starts from the state the privileged expert reaches by playing the
//!   earlier subgoals, so every policy meets the same items in the same
//!   states under the same schedules.
//!
//! A suite fixes its seed, hence every task, interface and perturbation
//! schedule. The evaluation is an ordinary run of the lake (collector
//! `rollout` for an episode suite, `recovery` for the recovery suite), and
//! its scores are written beside it as `runs/RUN/eval.json`; the scores are
//! computed from the run's logged events, so they can be recomputed from the
//! lake alone.

use std::collections::BTreeMap;

use magma_schemas::events::{Event, Role};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::collector::Collector;
use crate::error::{Error, Result};
use crate::generate::{GenConfig, GenReport, run_collection};
use crate::plan::{Block, Plan};
use magma_lake::lake::{Lake, write_atomic};
use magma_lake::mcap_log::read_all;

/// The embedded suites, by name.
pub const SUITES: &[(&str, &str, &str)] = &[
    ("held-out", "data/suites/held-out.toml", include_str!("../../../data/suites/held-out.toml")),
    ("recovery", "data/suites/recovery.toml", include_str!("../../../data/suites/recovery.toml")),
];

/// The model name logged for the expert's prefix moves in the recovery suite.

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SuiteKind {
    /// Whole episodes: CSR and CGC.
    Episodes,
    /// Perturbed subgoals from expert prefixes: recovery rate.
    Recovery,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suite {
    pub name: String,
    pub kind: SuiteKind,
    pub seed: u64,
    #[serde(rename = "block")]
    pub blocks: Vec<Block>,
}

impl Suite {
    /// Parses a suite file; errors name the file and line.
    pub fn parse(file: &str, text: &str) -> Result<Suite> {
        let suite: Suite = toml::from_str(text).map_err(|e| {
            let line = e.span().map_or(1, |s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            Error::Usage(format!("{file}:{line}: {}", e.message().lines().next().unwrap_or("malformed TOML")))
        })?;
        // The blocks validate as a plan would.
        let plan = toml::to_string(&suite.plan(None)).expect("a plan serializes");
        Plan::parse(file, &plan)?;
        Ok(suite)
    }

    /// An embedded suite by name, or a suite file by path.
    pub fn load(name: &str) -> Result<Suite> {
        if let Some((_, file, text)) = SUITES.iter().find(|(n, _, _)| *n == name) {
            return Suite::parse(file, text);
        }
        if name.ends_with(".toml") {
            let text = std::fs::read_to_string(name).map_err(|e| Error::Usage(format!("{name}: {e}")))?;
            return Suite::parse(name, &text);
        }
        let known: Vec<&str> = SUITES.iter().map(|s| s.0).collect();
        Err(Error::Usage(format!("unknown suite {name:?} (known: {}, or a .toml file)", known.join(", "))))
    }

    /// The suite's tasks as a plan, cut to the first `limit` tasks if given.
    pub fn plan(&self, limit: Option<u32>) -> Plan {
        let mut left = limit.unwrap_or(u32::MAX);
        let mut blocks = Vec::new();
        for b in &self.blocks {
            if left == 0 {
                break;
            }
            let tasks = b.tasks.min(left);
            left -= tasks;
            blocks.push(Block { tasks, ..b.clone() });
        }
        let name = match limit {
            Some(n) => format!("suite-{}-first-{n}", self.name),
            None => format!("suite-{}", self.name),
        };
        Plan { name, blocks }
    }

    pub fn collector(&self) -> Collector {
        match self.kind {
            SuiteKind::Episodes => Collector::Rollout,
            SuiteKind::Recovery => Collector::Recovery,
        }
    }
}

/// Scores of one scenario (or of the whole suite).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Scores {
    pub tasks: u32,
    /// Tasks whose every subgoal succeeded.
    pub tasks_succeeded: u32,
    pub csr: f64,
    pub cgc: f64,
    /// Recovery items (perturbed subgoals) and those completed.
    pub items: u32,
    pub items_succeeded: u32,
    pub recovery: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    pub suite: String,
    pub kind: SuiteKind,
    pub policy: String,
    pub run: String,
    pub overall: Scores,
    pub by_scenario: BTreeMap<String, Scores>,
    /// Model calls whose answer was unusable (transport, status or parse).
    pub failed_calls: u64,
    pub model_calls: u64,
    #[serde(skip)]
    pub collection: GenReport,
}

#[derive(Default)]
struct TaskTally {
    scenario: String,
    stages: u32,
    /// Policy rollouts by stage: success.
    rollouts: BTreeMap<u32, bool>,
}

fn ratio(a: f64, b: f64) -> f64 {
    if b == 0.0 { 0.0 } else { a / b }
}

fn score(tasks: &[&TaskTally], kind: SuiteKind) -> Scores {
    score_episodes(tasks.iter().map(|t| (t.stages, &t.rollouts)), kind)
}

/// The scores of tasks given as (stages, the policy rollouts' success by
/// stage): the one definition of CSR, CGC and the recovery rate.
pub fn score_episodes<'a>(tasks: impl Iterator<Item = (u32, &'a BTreeMap<u32, bool>)>, kind: SuiteKind) -> Scores {
    let mut s = Scores::default();
    let mut cgc_sum = 0.0;
    for (stages, rollouts) in tasks {
        s.tasks += 1;
        match kind {
            SuiteKind::Episodes => {
                let completed = (0..stages).take_while(|j| rollouts.get(j) == Some(&true)).count() as u32;
                if completed == stages && stages > 0 {
                    s.tasks_succeeded += 1;
                }
                cgc_sum += ratio(completed as f64, stages as f64);
            }
            SuiteKind::Recovery => {
                s.items += rollouts.len() as u32;
                s.items_succeeded += rollouts.values().filter(|ok| **ok).count() as u32;
            }
        }
    }
    s.csr = ratio(s.tasks_succeeded as f64, s.tasks as f64);
    s.cgc = ratio(cgc_sum, s.tasks as f64);
    s.recovery = ratio(s.items_succeeded as f64, s.items as f64);
    s
}

/// Scores a committed run from its logged events.
pub fn score_run(lake: &Lake, run: &str, kind: SuiteKind) -> Result<(Scores, BTreeMap<String, Scores>, u64, u64)> {
    let mut tally: BTreeMap<u32, TaskTally> = BTreeMap::new();
    let (mut calls, mut failed) = (0, 0);
    for c in lake.commits(run)? {
        for f in c.files.iter().filter(|f| f.path.ends_with(".mcap")) {
            for (_, e) in read_all(&lake.abs(&f.path))? {
                match e {
                    Event::TaskStarted(t) => {
                        let e = tally.entry(t.task).or_default();
                        e.scenario = t.scenario;
                        e.stages = t.stages;
                    }
                    Event::Rollout(r) => {
                        tally.entry(r.task).or_default().rollouts.insert(r.stage, r.success);
                    }
                    Event::ModelCall(m) if m.role != Role::Expert => {
                        calls += 1;
                        failed += u64::from(m.parse_error.is_some());
                    }
                    _ => {}
                }
            }
        }
    }
    let all: Vec<&TaskTally> = tally.values().collect();
    let mut by: BTreeMap<String, Vec<&TaskTally>> = BTreeMap::new();
    for t in &all {
        by.entry(t.scenario.clone()).or_default().push(t);
    }
    let by_scenario = by.into_iter().map(|(k, v)| (k, score(&v, kind))).collect();
    Ok((score(&all, kind), by_scenario, calls, failed))
}

/// What `magma eval` is asked.
pub struct EvalConfig {
    pub suite: Suite,
    pub policy: String,
    pub run: String,
    pub limit: Option<u32>,
    pub jobs: usize,
    pub concurrency: usize,
}

/// The run name `magma eval` uses by default.
pub fn default_run(suite: &str, policy: &str) -> String {
    let p: String = policy.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    format!("eval-{suite}-{p}")
}

/// Runs (or finishes) the suite into the lake, scores it and writes
/// `runs/RUN/eval.json`.
pub fn run_eval(lake: &Lake, cfg: &EvalConfig, progress: &(dyn Fn(u32, u32) + Sync)) -> Result<EvalReport> {
    let gen_cfg = GenConfig {
        run: cfg.run.clone(),
        collector: cfg.suite.collector(),
        plan: cfg.suite.plan(cfg.limit),
        seed: cfg.suite.seed,
        policy: cfg.policy.clone(),
        injection: true,
        branching: 1,
        coach: "none".into(),
        simuser: "template".into(),
        concurrency: cfg.concurrency,
        batch_tasks: crate::generate::BATCH_TASKS,
    };
    let report = run_collection(lake, &gen_cfg, cfg.jobs, true, progress)?;
    let (overall, by_scenario, model_calls, failed_calls) = score_run(lake, &cfg.run, cfg.suite.kind)?;
    let out = EvalReport {
        suite: cfg.suite.name.clone(),
        kind: cfg.suite.kind,
        policy: cfg.policy.clone(),
        run: cfg.run.clone(),
        overall,
        by_scenario,
        failed_calls,
        model_calls,
        collection: report,
    };
    let mut v: Value = serde_json::to_value(&out).expect("report serializes");
    v["seed"] = json!(cfg.suite.seed);
    v["limit"] = json!(cfg.limit);
    let path = lake.run_dir(&cfg.run).join("eval.json");
    write_atomic(&path, format!("{}\n", serde_json::to_string_pretty(&v).expect("json")).as_bytes())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_suites_parse_with_the_papers_sizes() {
        let h = Suite::load("held-out").unwrap();
        assert_eq!(h.kind, SuiteKind::Episodes);
        assert_eq!(h.plan(None).tasks().len(), 279);
        let scenarios: std::collections::BTreeSet<&str> = h.blocks.iter().map(|b| b.scenario.name()).collect();
        assert_eq!(
            scenarios.into_iter().collect::<Vec<_>>(),
            ["color_sorting", "laundry", "make_coffee", "warehouse_sorting"]
        );
        let r = Suite::load("recovery").unwrap();
        assert_eq!(r.kind, SuiteKind::Recovery);
        assert_eq!(r.plan(None).tasks().len(), 60);
        assert_eq!(r.plan(Some(7)).tasks().len(), 7);
    }

    #[test]
    fn malformed_suites_name_file_and_line() {
        let e = Suite::parse("s.toml", "name = \"x\"\nkind = \"episodes\"\nseed = \"a\"\n").unwrap_err();
        assert_eq!(e.to_string(), "s.toml:3: invalid type: string \"a\", expected u64");
        let e = Suite::parse("s.toml", "name = \"x\"\nkind = \"other\"\nseed = 1\n").unwrap_err();
        assert!(e.to_string().starts_with("s.toml:2: unknown variant `other`"), "{e}");
    }
}
