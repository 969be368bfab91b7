//! Collection plans: ordered task blocks (scenario, variant or preset, task
//! count, target-step cap), as in the paper's protocol table. A plan and a
//! run seed fix every task instance: task `i` gets seed
//! `derive(run_seed, "task", i)`, so every collector run with the same seed
//! sees the same tasks.

use magma_replay::rng::derive_seed;
use magma_replay::{Data, GenOptions, TaskSpec};
use magma_schemas::ScenarioId;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Bound on tasks per plan.
pub const PLAN_TASKS_MAX: u32 = 1_000_000;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Block {
    pub name: String,
    pub scenario: String,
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

    fn validate(&self, file: &str) -> Result<()> {
        let mut total: u64 = 0;
        for b in &self.blocks {
            let id = ScenarioId::from_name(&b.scenario).ok_or_else(|| {
                Error::Usage(format!("{file}: block {:?}: unknown scenario {:?}", b.name, b.scenario))
            })?;
            if let Some(p) = b.preset.as_ref().filter(|p| !TaskSpec::preset_names(id).contains(&p.as_str())) {
                return Err(Error::Usage(format!("{file}: block {:?}: scenario {id} has no preset {p:?}", b.name)));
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

    /// `n` tasks cycling over the seven scenarios (the default of `--tasks`).
    pub fn round_robin(n: u32) -> Plan {
        let blocks = (0..n)
            .map(|i| {
                let id = ScenarioId::ALL[i as usize % ScenarioId::ALL.len()];
                Block {
                    name: id.name().into(),
                    scenario: id.name().into(),
                    tasks: 1,
                    steps_cap: 20,
                    variant: None,
                    preset: None,
                }
            })
            .collect();
        Plan { name: format!("round-robin-{n}"), blocks }
    }

    pub fn tasks(&self) -> Vec<PlannedTask> {
        let mut out = Vec::new();
        for b in &self.blocks {
            let scenario = ScenarioId::from_name(&b.scenario).expect("validated");
            for _ in 0..b.tasks {
                out.push(PlannedTask {
                    index: out.len() as u32,
                    block: b.name.clone(),
                    scenario,
                    variant: b.variant.clone(),
                    preset: b.preset.clone(),
                    steps_cap: b.steps_cap,
                });
            }
        }
        out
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
