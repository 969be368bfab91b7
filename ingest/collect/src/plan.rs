//! Collection plans: ordered task blocks (scenario, variant or preset, task
//! count, target-step cap), as in the paper's protocol table. A plan and a
//! run seed fix every task instance: task `i` gets seed
//! `derive(run_seed, "task", i)`, so every collector run with the same seed
//! sees the same tasks. A block of scenario `all` cycles over the seven
//! scenarios (what `--tasks N` runs). Tasks are computed one at a time
//! (`Plan::task`), so a campaign's memory does not grow with its length.

use magma_replay::rng::derive_seed;
use magma_replay::{Data, GenOptions, TaskSpec};
use magma_schemas::ScenarioId;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Bound on tasks per plan: the deterministic clock gives each task a
/// 1000 s slot of nanoseconds in a `u64` from 2026 on, which holds 16.6M
/// slots.
pub const PLAN_TASKS_MAX: u32 = 10_000_000;
/// The block scenario that cycles over `ScenarioId::ALL`, task by task.
pub const ALL_SCENARIOS: &str = "all";

/// A block's scenario, parsed where the plan is read: one of the seven, or
/// `all` (cycling over them task by task). Written as its name, so a plan
/// (and the `run.json` that records it) reads as before.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockScenario {
    All,
    One(ScenarioId),
}

impl BlockScenario {
    pub fn name(self) -> &'static str {
        match self {
            BlockScenario::All => ALL_SCENARIOS,
            BlockScenario::One(id) => id.name(),
        }
    }

    pub fn parse(name: &str) -> std::result::Result<BlockScenario, String> {
        if name == ALL_SCENARIOS {
            return Ok(BlockScenario::All);
        }
        ScenarioId::from_name(name).map(BlockScenario::One).ok_or_else(|| {
            let all: Vec<&str> = ScenarioId::ALL.iter().map(|s| s.name()).collect();
            format!("unknown scenario {name:?} (one of: {}, {ALL_SCENARIOS})", all.join(", "))
        })
    }
}

impl Serialize for BlockScenario {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for BlockScenario {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<BlockScenario, D::Error> {
        let name = String::deserialize(d)?;
        BlockScenario::parse(&name).map_err(serde::de::Error::custom)
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Block {
    pub name: String,
    pub scenario: BlockScenario,
    pub tasks: u32,
    pub steps_cap: u32,
    #[serde(default)]
    pub variant: Option<String>,
    #[serde(default)]
    pub preset: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub name: String,
    #[serde(rename = "block")]
    pub blocks: Vec<Block>,
}

/// One task of a plan.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PlannedTask {
    pub index: u32,
    pub block: String,
    pub scenario: ScenarioId,
    pub variant: Option<String>,
    pub preset: Option<String>,
    pub steps_cap: u32,
}

impl Plan {
    /// Parses a plan file; errors name the file and line.
    pub fn parse(file: &str, text: &str) -> Result<Plan> {
        let plan: Plan = toml::from_str(text).map_err(|e| {
            let line = e.span().map_or(1, |s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            Error::Usage(format!("{file}:{line}: {}", e.message().lines().next().unwrap_or("malformed TOML")))
        })?;
        plan.validate(file)?;
        Ok(plan)
    }

    /// Checks every block (scenario, variant, preset, caps) and the task
    /// count; `file` names the plan in the error.
    pub fn validate(&self, file: &str) -> Result<()> {
        let mut total: u64 = 0;
        for b in &self.blocks {
            let bad = |m: String| Error::Usage(format!("{file}: block {:?}: {m}", b.name));
            if b.variant.is_some() && b.preset.is_some() {
                return Err(bad("a block has a variant or a preset, not both".into()));
            }
            match b.scenario {
                BlockScenario::All if b.variant.is_some() || b.preset.is_some() => {
                    return Err(bad(format!(
                        "scenario {ALL_SCENARIOS:?} cycles over every scenario and takes no variant or preset"
                    )));
                }
                BlockScenario::All => {}
                BlockScenario::One(id) => {
                    if let Some(p) = b.preset.as_ref().filter(|p| !TaskSpec::preset_names(id).contains(&p.as_str())) {
                        let known = TaskSpec::preset_names(id);
                        return Err(bad(format!(
                            "scenario {id} has no preset {p:?} (presets: {})",
                            if known.is_empty() { "none".to_string() } else { known.join(", ") }
                        )));
                    }
                    let variants = magma_replay::scenario_info(id).variants;
                    if let Some(v) = b.variant.as_ref().filter(|v| !variants.contains(&v.as_str())) {
                        return Err(bad(format!(
                            "scenario {id} has no task block {v:?} (blocks: {})",
                            if variants.is_empty() { "none".to_string() } else { variants.join(", ") }
                        )));
                    }
                }
            }
            if b.steps_cap == 0 {
                return Err(Error::Usage(format!("{file}: block {:?}: steps_cap must be positive", b.name)));
            }
            total += b.tasks as u64;
        }
        if total == 0 || total > PLAN_TASKS_MAX as u64 {
            return Err(Error::Usage(format!("{file}: a plan has 1 to {PLAN_TASKS_MAX} tasks, this one {total}")));
        }
        Ok(())
    }

    /// `n` tasks cycling over the seven scenarios (the default of `--tasks`):
    /// one block, whatever `n`.
    pub fn round_robin(n: u32) -> Plan {
        let block = Block {
            name: "round-robin".into(),
            scenario: BlockScenario::All,
            tasks: n,
            steps_cap: 20,
            variant: None,
            preset: None,
        };
        Plan { name: format!("round-robin-{n}"), blocks: vec![block] }
    }

    /// How many tasks the plan has.
    pub fn len(&self) -> u32 {
        self.blocks.iter().map(|b| b.tasks).fold(0u32, u32::saturating_add)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Task `index` (below `len`), computed from the blocks alone.
    pub fn task(&self, index: u32) -> PlannedTask {
        let mut first = 0u32;
        for b in &self.blocks {
            if index - first < b.tasks {
                let scenario = match b.scenario {
                    BlockScenario::All => ScenarioId::ALL[((index - first) as usize) % ScenarioId::ALL.len()],
                    BlockScenario::One(id) => id,
                };
                return PlannedTask {
                    index,
                    block: b.name.clone(),
                    scenario,
                    variant: b.variant.clone(),
                    preset: b.preset.clone(),
                    steps_cap: b.steps_cap,
                };
            }
            first += b.tasks;
        }
        panic!("task {index} is past the plan's {} tasks", self.len())
    }

    /// Tasks `range` of the plan, in order.
    pub fn tasks_in(&self, range: std::ops::Range<u32>) -> Vec<PlannedTask> {
        range.map(|i| self.task(i)).collect()
    }

    /// Every task; for small plans (a campaign takes them batch by batch).
    pub fn tasks(&self) -> Vec<PlannedTask> {
        self.tasks_in(0..self.len())
    }
}

impl PlannedTask {
    pub fn seed(&self, run_seed: u64) -> u64 {
        derive_seed(run_seed, "task", self.index as u64)
    }

    /// The task instance: generated, or the preset.
    pub fn spec(&self, run_seed: u64, injection: bool, data: &Data) -> Result<TaskSpec> {
        let seed = self.seed(run_seed);
        match &self.preset {
            Some(p) => TaskSpec::preset(self.scenario, p, seed, injection, data)
                .ok_or_else(|| Error::Usage(format!("scenario {} has no preset {p:?}", self.scenario)))?
                .map_err(Error::from),
            None => Ok(TaskSpec::generate(
                self.scenario,
                seed,
                &GenOptions { steps_cap: self.steps_cap, variant: self.variant.clone() },
                injection,
                data,
            )?),
        }
    }
}
