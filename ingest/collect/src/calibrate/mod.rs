//! `magma calibrate`: fits the noisy-oracle profiles to baseline statistics.
//!
//! The targets are data (`data/calibration/paper.toml`): per profile, the
//! statistics to match (a collector's stage coverage, transitions or
//! positive examples per task on a plan, or a suite's CSR, CGC or recovery
//! rate), each with its value, its scale and the paper's line, and the
//! probabilities the fit may move (`fit`); every other parameter stays as
//! the profile file has it. Only baseline rows are targets: whatever else a
//! reproduction prints is a prediction.
//!
//! The fit is a deterministic pattern search (coordinate steps, halved when
//! no step improves) over the sum of `weight * ((ours - value) / scale)^2`,
//! from the profile's current values. Every evaluation collects in memory
//! through the same dispatch as `magma gen` (`generate::collect_task`) into
//! tallies that count what the SQL views count (tested against the views),
//! with the same seeds every time, so the objective is a deterministic
//! function of the parameters and rerunning the fit gives the same profile.

use std::collections::{BTreeMap, BTreeSet};

use magma_replay::Data;
use magma_schemas::events::Event;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::collector::Collector;
use crate::error::{Error, Result};
use crate::eval::{Suite, SuiteKind};
use crate::generate::{GenConfig, Models, collect_task};
use crate::plan::{Plan, PlannedTask};
use magma_lake::batch::EventSink;
use magma_models::models::{parse_coach, parse_simuser};
use magma_models::policy::{NoisyOracle, Profile};

mod estimate;
mod fit;
mod tally;

use fit::*;
use tally::*;

pub use estimate::{Estimate, estimate};
pub use fit::{Fit, achieved, fit, fitted_header, loss};
pub use tally::{COLLECTOR_STATS, LABEL_FREE, SUITE_STATS, Tally, collection_config, tally};

/// The embedded targets file.
pub const PAPER_TARGETS: (&str, &str) =
    ("data/calibration/paper.toml", include_str!("../../../../data/calibration/paper.toml"));

/// Step below which a parameter is not moved further.
pub const STEP_MIN: f64 = 0.0125;
/// Bound on objective evaluations per profile.
pub const EVALUATIONS_MAX: usize = 200;

/// One statistic to match.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    /// A collector run on the targets' plan (`coverage`,
    /// `transitions_per_task`, `positives_per_task`, `calls_per_task`)...
    #[serde(default)]
    pub collector: Option<Collector>,
    /// ... or a suite scored as `magma eval` scores it (`csr`, `cgc`,
    /// `recovery`).
    #[serde(default)]
    pub suite: Option<String>,
    pub stat: String,
    pub value: f64,
    pub scale: f64,
    #[serde(default = "one")]
    pub weight: f64,
    /// The line of the paper's source the value comes from.
    pub line: u32,
}

fn one() -> f64 {
    1.0
}

/// The targets of one profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileTargets {
    /// The profile file the fit starts from and rewrites.
    pub profile: String,
    /// The probabilities the fit moves (`Profile::PROBABILITIES`).
    pub fit: Vec<String>,
    /// Where the fit starts each of them (the values set by hand before
    /// any fit), so a rerun starts where the first run did and writes the
    /// same file; a parameter not named starts at the profile's value.
    #[serde(default)]
    pub start: BTreeMap<String, f64>,
    #[serde(rename = "target")]
    pub targets: Vec<Target>,
}

/// A targets file (its unknown keys are profile tables: serde cannot deny
/// unknown fields beside a flattened map).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Targets {
    pub plan: String,
    pub seeds: Vec<u64>,
    /// By profile name (`large`, `small`), fitted in this order.
    #[serde(flatten)]
    pub profiles: BTreeMap<String, ProfileTargets>,
}

impl Targets {
    /// Parses a targets file; errors name the file and line.
    pub fn parse(file: &str, text: &str) -> Result<Targets> {
        let t: Targets = toml::from_str(text).map_err(|e| {
            let line = e.span().map_or(1, |s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            Error::Usage(format!("{file}:{line}: {}", e.message().lines().next().unwrap_or("malformed TOML")))
        })?;
        if t.seeds.is_empty() {
            return Err(Error::Usage(format!("{file}: seeds is empty")));
        }
        for (name, p) in &t.profiles {
            for f in &p.fit {
                if !Profile::PROBABILITIES.contains(&f.as_str()) {
                    return Err(Error::Usage(format!(
                        "{file}: [{name}] fit names {f:?}, not a profile probability ({})",
                        Profile::PROBABILITIES.join(", ")
                    )));
                }
            }
            for (f, v) in &p.start {
                if !p.fit.contains(f) || !(0.0..=1.0).contains(v) {
                    return Err(Error::Usage(format!(
                        "{file}: [{name}] start {f:?} = {v}: a start is a fitted probability, in 0..=1"
                    )));
                }
            }
            for t in &p.targets {
                let ok = match (&t.collector, &t.suite) {
                    (Some(c), None) => COLLECTOR_STATS.contains(&t.stat.as_str()) && LABEL_FREE.contains(c),
                    (None, Some(_)) => SUITE_STATS.contains(&t.stat.as_str()),
                    _ => false,
                };
                if !ok || t.scale <= 0.0 {
                    return Err(Error::Usage(format!(
                        "{file}: [{name}] target {:?} of {:?}: a target names a collector ({}) with a stat of {} \
                         or a suite with one of {}, and a positive scale",
                        t.stat,
                        t.collector.map(|c| c.name()).or(t.suite.as_deref()),
                        LABEL_FREE.iter().map(|c| c.name()).collect::<Vec<_>>().join(", "),
                        COLLECTOR_STATS.join(", "),
                        SUITE_STATS.join(", ")
                    )));
                }
            }
        }
        Ok(t)
    }

    /// The profile the fit of `p` starts from: `base` with `p.start` set.
    pub fn start_profile(p: &ProfileTargets, base: &Profile) -> Profile {
        let mut out = base.clone();
        for (k, v) in &p.start {
            out.set(k, *v);
        }
        out
    }

    /// The embedded paper targets.
    pub fn paper() -> Targets {
        Targets::parse(PAPER_TARGETS.0, PAPER_TARGETS.1).expect("embedded targets")
    }

    /// The plan the collector targets run on.
    pub fn load_plan(&self) -> Result<Plan> {
        load_plan(&self.plan)
    }
}

/// A plan by path, or one of the embedded ones.
pub fn load_plan(path: &str) -> Result<Plan> {
    if path == "data/plans/paper-180.toml" {
        return Plan::parse(path, include_str!("../../../../data/plans/paper-180.toml"));
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::Usage(format!("{path}: {e}")))?;
    Plan::parse(path, &text)
}
