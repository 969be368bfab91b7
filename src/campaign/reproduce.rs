//! `magma reproduce table2`: the paper's Table 2 protocol run by the
//! stand-ins, beside the paper's numbers. Seven collectors (MAGMA-GEN,
//! Best-of-N, CLEANER, AutoTraj, Expert, and the No-Re-Execution and
//! No-Coaching ablations) on `data/plans/paper-180.toml`, each with the
//! paper's rollout policy (the small stand-in for the 4B, the large one for
//! the 20B) and coach, over several seeds; every number comes from the
//! lake's views (`metrics::run_stats`), averaged over the seeds with the
//! sample standard deviation. The cells the stand-ins were fitted to
//! (`data/calibration/paper.toml`) are marked; every other cell is a
//! prediction.

use std::collections::BTreeMap;
use std::path::Path;

use magma_collect::calibrate::{Targets, load_plan};
use magma_collect::collector::Collector;
use magma_collect::generate::{GenConfig, run_collection};
use magma_lake::Lake;
use serde::Deserialize;
use serde_json::{Value, json};

use anyhow::Result;
use magma_query::metrics::{RunStats, run_stats};
use magma_query::{LakeSession, SessionOptions};

use crate::output::usage;

/// The paper's published numbers (`data/paper/table2.toml`).
pub const PAPER: &str = include_str!("../../data/paper/table2.toml");

/// One method of the table: its label, collector, policy and coach.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Method {
    pub label: &'static str,
    pub collector: Collector,
    pub policy: &'static str,
}

/// The methods, in the table's order. The 4B rollout policy is the small
/// stand-in, the 20B the large one; the coaches are each collector's
/// default (the oracle where the paper uses the 20B as corrector).
pub const METHODS: [Method; 7] = [
    Method { label: "MAGMA-GEN", collector: Collector::MagmaGen, policy: "noisy-oracle:small" },
    Method { label: "Best-of-N", collector: Collector::BestOfN, policy: "noisy-oracle:large" },
    Method { label: "CLEANER", collector: Collector::Cleaner, policy: "noisy-oracle:large" },
    Method { label: "AutoTraj", collector: Collector::Autotraj, policy: "noisy-oracle:large" },
    Method { label: "Expert", collector: Collector::Expert, policy: "noisy-oracle:large" },
    Method { label: "No-Re-Execution", collector: Collector::NoReexec, policy: "noisy-oracle:small" },
    Method { label: "No-Coaching", collector: Collector::NoCoach, policy: "noisy-oracle:small" },
];

/// The statistics of a row, in column order: (key, heading).
pub const STATS: [(&str, &str); 10] = [
    ("large_calls", "20B calls"),
    ("small_calls", "4B calls"),
    ("transitions", "transitions"),
    ("coverage", "stage coverage"),
    ("positives", "positives"),
    ("corrections_validated", "corrections validated"),
    ("recoveries_validated", "recoveries validated"),
    ("validated_share", "validated share"),
    ("transitions_per_positive", "transitions / positive"),
    ("stages_completed", "stages completed"),
];

/// The calls of the small stand-in are the paper's 4B calls; every other
/// model call (the large stand-in, the oracle coach) its 20B calls.
const SMALL_MODEL: &str = "noisy-oracle:small";

/// One statistic of one run (`STATS`).
pub fn stat(s: &RunStats, key: &str) -> Option<f64> {
    let share = |v: i64, p: i64| (p > 0).then(|| v as f64 / p as f64);
    match key {
        "large_calls" => Some(s.calls_where(|_, m| m != SMALL_MODEL) as f64),
        "small_calls" => Some(s.calls_where(|_, m| m == SMALL_MODEL) as f64),
        "transitions" => Some(s.transitions as f64),
        "coverage" => s.coverage,
        "positives" => Some(s.positives as f64),
        "corrections_validated" => (s.proposed[0] > 0).then_some(s.validated[0] as f64),
        "recoveries_validated" => (s.proposed[1] > 0).then_some(s.validated[1] as f64),
        "validated_share" => share(s.validated[0] + s.validated[1], s.proposed[0] + s.proposed[1]),
        "transitions_per_positive" => s.transitions_per_positive(),
        "stages_completed" => Some(s.stages_completed as f64),
        _ => None,
    }
}

#[derive(Deserialize)]
struct PaperFile {
    #[serde(default)]
    collection: BTreeMap<String, BTreeMap<String, toml::Value>>,
    #[serde(default)]
    proposals: BTreeMap<String, BTreeMap<String, toml::Value>>,
}

/// The paper's value of a statistic for a collector, where it publishes one.
pub fn paper_value(collector: &str, key: &str) -> Option<f64> {
    let paper: PaperFile = toml::from_str(PAPER).expect("embedded paper numbers");
    let num = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
    let c = paper.collection.get(collector);
    let p = paper.proposals.get(collector);
    let get = |m: Option<&BTreeMap<String, toml::Value>>, k: &str| m.and_then(|m| m.get(k)).and_then(num);
    match key {
        "transitions_per_positive" => Some(get(c, "transitions")? / get(c, "positives")?),
        "validated_share" => get(p, "validated_share"),
        "large_calls" | "small_calls" | "transitions" | "coverage" | "positives" => get(c, key),
        _ => None,
    }
}

/// Mean and sample standard deviation of the values present.
fn mean_std(xs: &[Option<f64>]) -> Option<(f64, f64)> {
    let v: Vec<f64> = xs.iter().flatten().copied().collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    Some((mean, var.sqrt()))
}

/// The run name of a method and seed in the reproduction's lake.
pub fn run_name(m: &Method, seed: u64) -> String {
    format!("{}-s{seed}", m.collector)
}

/// One row of the result: a method's mean, std and per-seed values.
#[derive(Clone, Debug, PartialEq)]
pub struct MethodResult {
    pub method: Method,
    pub runs: Vec<RunStats>,
    /// By statistic key: (mean, std), or `None` where no run has it.
    pub ours: BTreeMap<&'static str, Option<(f64, f64)>>,
    pub paper: BTreeMap<&'static str, Option<f64>>,
    /// The statistics the stand-ins were fitted to.
    pub fitted: Vec<&'static str>,
}

/// One ordering the paper's results imply, checked on our numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct Ordering {
    pub claim: String,
    /// On the means.
    pub holds: bool,
    /// On each seed, in seed order.
    pub per_seed: Vec<bool>,
}

/// The whole reproduction.
#[derive(Clone, Debug, PartialEq)]
pub struct Reproduction {
    /// The plan's path (`data/plans/paper-180.toml`, the paper's, unless
    /// another was given: the paper's numbers are for that one only).
    pub plan: String,
    pub seeds: Vec<u64>,
    pub methods: Vec<MethodResult>,
    pub orderings: Vec<Ordering>,
    pub seconds: f64,
}

/// Collects every method for every seed into `lake` (a run already there
/// is finished or kept as is: `gen --resume`), then reads the numbers.
/// `plan`: the paper's (`None`) or another plan file.
pub fn reproduce(
    lake_dir: &Path,
    plan: Option<&Path>,
    seeds: &[u64],
    jobs: usize,
    progress: &(dyn Fn(&str, u32, u32) + Sync),
) -> Result<Reproduction> {
    let t0 = std::time::Instant::now();
    if seeds.is_empty() {
        return Err(usage("reproduce needs at least one seed"));
    }
    let targets = Targets::paper();
    let plan_path = plan.map_or_else(|| targets.plan.clone(), |p| p.display().to_string());
    let plan = load_plan(&plan_path)?;
    let lake = Lake::create_or_open(lake_dir)?;
    for &seed in seeds {
        for m in &METHODS {
            let run = run_name(m, seed);
            let cfg = GenConfig { batch_tasks: 64, ..GenConfig::new(&run, m.collector, plan.clone(), seed, m.policy) };
            run_collection(&lake, &cfg, jobs, true, &|d, t| progress(&run, d, t))?;
        }
    }
    let session = LakeSession::open(lake_dir, &SessionOptions::default())?;
    let names: Vec<String> = seeds.iter().flat_map(|&s| METHODS.iter().map(move |m| run_name(m, s))).collect();
    let stats = run_stats(&session, &names)?;
    let mut methods = Vec::new();
    for (i, m) in METHODS.iter().enumerate() {
        let runs: Vec<RunStats> = (0..seeds.len()).map(|k| stats[k * METHODS.len() + i].clone()).collect();
        let mut ours = BTreeMap::new();
        let mut paper = BTreeMap::new();
        for (key, _) in STATS {
            ours.insert(key, mean_std(&runs.iter().map(|r| stat(r, key)).collect::<Vec<_>>()));
            paper.insert(key, paper_value(m.collector.name(), key));
        }
        let fitted = fitted_stats(&targets, m.collector);
        methods.push(MethodResult { method: *m, runs, ours, paper, fitted });
    }
    let orderings = orderings(&methods);
    Ok(Reproduction { plan: plan_path, seeds: seeds.to_vec(), methods, orderings, seconds: t0.elapsed().as_secs_f64() })
}

/// The cells of `collector` that a calibration target fixed.
fn fitted_stats(targets: &Targets, collector: Collector) -> Vec<&'static str> {
    let mut out = Vec::new();
    for p in targets.profiles.values() {
        for t in p.targets.iter().filter(|t| t.collector == Some(collector)) {
            let key = match t.stat.as_str() {
                "coverage" => "coverage",
                "transitions_per_task" => "transitions",
                "positives_per_task" => "positives",
                "calls_per_task" => "large_calls",
                _ => continue,
            };
            out.push(key);
        }
    }
    // Best-of-N's 20B calls are its transitions, one call each.
    if out.contains(&"transitions") && collector == Collector::BestOfN {
        out.push("large_calls");
    }
    out
}

/// The orderings the issue asks to hold (the paper's Tables 2 and 4 and §5).
fn orderings(methods: &[MethodResult]) -> Vec<Ordering> {
    let by = |c: Collector| methods.iter().find(|m| m.method.collector == c).expect("every method");
    let seeds = by(Collector::MagmaGen).runs.len();
    let mut out = Vec::new();
    let mut check = |claim: String, a: Collector, b: Collector, key: &str| {
        let (ma, mb) = (by(a), by(b));
        let mean = |m: &MethodResult| m.ours[key].map_or(f64::NAN, |x| x.0);
        let per_seed =
            (0..seeds).map(|k| stat(&ma.runs[k], key).unwrap_or(f64::NAN) > stat(&mb.runs[k], key).unwrap_or(f64::NAN));
        out.push(Ordering { claim, holds: mean(ma) > mean(mb), per_seed: per_seed.collect() });
    };
    use Collector::{Autotraj, BestOfN, Cleaner, MagmaGen, NoCoach, NoReexec};
    for b in [BestOfN, Cleaner, Autotraj] {
        for (key, what) in [("coverage", "stage coverage"), ("positives", "positive examples")] {
            check(format!("MAGMA-GEN > {} on {what}", by(b).method.label), MagmaGen, b, key);
        }
    }
    check("MAGMA-GEN > No-Re-Execution on positive examples".into(), MagmaGen, NoReexec, "positives");
    check("No-Re-Execution > No-Coaching on positive examples".into(), NoReexec, NoCoach, "positives");
    check("MAGMA-GEN's validated share > CLEANER's".into(), MagmaGen, Cleaner, "validated_share");
    out
}

fn fmt(key: &str, v: f64) -> String {
    match key {
        "coverage" | "validated_share" => format!("{:.2}%", 100.0 * v),
        "transitions_per_positive" => format!("{v:.2}"),
        _ => format!("{v:.0}"),
    }
}

impl Reproduction {
    /// The table as Markdown: per method a paper row and an ours row (mean
    /// ± std), fitted cells marked `*`; then the orderings.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "Table 2 on {}, {} seeds ({}): ours is mean ± std over the seeds; \
             `*` marks a cell the stand-ins were fitted to (data/calibration/paper.toml), every other \
             cell of ours is a prediction.{}\n\n",
            self.plan,
            self.seeds.len(),
            self.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
            if self.plan == Targets::paper().plan {
                ""
            } else {
                " The paper's numbers are for its plan (data/plans/paper-180.toml), not this one."
            }
        ));
        s.push_str("| method | |");
        for (_, h) in STATS {
            s.push_str(&format!(" {h} |"));
        }
        s.push_str("\n|---|---|");
        for _ in STATS {
            s.push_str("---:|");
        }
        s.push('\n');
        for m in &self.methods {
            s.push_str(&format!("| {} | paper |", m.method.label));
            for (key, _) in STATS {
                s.push_str(&format!(" {} |", m.paper[key].map_or_else(|| "—".into(), |v| fmt(key, v))));
            }
            s.push_str(&format!(
                "\n| `{}` {} | ours |",
                m.method.collector,
                m.method.policy.trim_start_matches("noisy-oracle:")
            ));
            for (key, _) in STATS {
                let mark = if m.fitted.contains(&key) { "*" } else { "" };
                let cell = match m.ours[key] {
                    Some((mean, sd)) => format!("{} ± {}{mark}", fmt(key, mean), fmt(key, sd)),
                    None => "—".into(),
                };
                s.push_str(&format!(" {cell} |"));
            }
            s.push('\n');
        }
        s.push_str("\n| ordering (paper) | on the means | per seed |\n|---|---|---|\n");
        for o in &self.orderings {
            let per: Vec<&str> = o.per_seed.iter().map(|&h| if h { "yes" } else { "no" }).collect();
            s.push_str(&format!("| {} | {} | {} |\n", o.claim, if o.holds { "holds" } else { "FAILS" }, per.join(" ")));
        }
        s.push_str(&format!("\n{:.0} s in all.\n", self.seconds));
        s
    }

    /// The same as JSON.
    pub fn json(&self) -> Value {
        let methods: Vec<Value> = self
            .methods
            .iter()
            .map(|m| {
                let ours: serde_json::Map<String, Value> = m
                    .ours
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.map_or(Value::Null, |(a, b)| json!({"mean": a, "std": b}))))
                    .collect();
                let per_run: Vec<Value> = m
                    .runs
                    .iter()
                    .map(|r| {
                        let mut o = serde_json::Map::new();
                        o.insert("run".into(), json!(r.run));
                        o.insert("seed".into(), json!(r.seed));
                        for (k, _) in STATS {
                            o.insert(k.into(), json!(stat(r, k)));
                        }
                        Value::Object(o)
                    })
                    .collect();
                json!({
                    "method": m.method.label,
                    "collector": m.method.collector,
                    "policy": m.method.policy,
                    "paper": m.paper,
                    "ours": ours,
                    "runs": per_run,
                    "fitted": m.fitted,
                })
            })
            .collect();
        let orderings: Vec<Value> = self
            .orderings
            .iter()
            .map(|o| json!({"claim": o.claim, "holds": o.holds, "per_seed": o.per_seed}))
            .collect();
        json!({"plan": self.plan, "seeds": self.seeds, "methods": methods, "orderings": orderings, "seconds": self.seconds})
    }
}
