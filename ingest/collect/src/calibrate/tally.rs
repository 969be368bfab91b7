//! A collection counted in memory (`Tally`): every evaluation of the fit runs
//! the collectors through `generate::collect_task` into a sink that counts
//! what the views count (stages planned, reached and completed, transitions,
//! positive examples, model calls by role), tested against the views.

use super::*;

/// The statistics of a collector target.
pub const COLLECTOR_STATS: &[&str] = &["coverage", "transitions_per_task", "positives_per_task", "calls_per_task"];

/// The statistics of a suite target.
pub const SUITE_STATS: &[&str] = &["csr", "cgc", "recovery"];

/// Collectors whose positive examples are validated selections only (no
/// labels), which the in-memory tally counts as `selected` does.
pub const LABEL_FREE: &[Collector] = &[
    Collector::BestOfN,
    Collector::Expert,
    Collector::NoCoach,
    Collector::MagmaGen,
    Collector::Cleaner,
    Collector::Rollout,
];

/// What the views would say of one collection, counted from its events as
/// they are emitted.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Tally {
    pub tasks: u64,
    pub stages_planned: u64,
    pub stages_reached: u64,
    pub stages_completed: u64,
    pub transitions: u64,
    /// Rows of `selected` (validated: states on an edge of a successful rollout).
    pub positives: u64,
    /// Model calls by role.
    pub calls: BTreeMap<String, u64>,
    /// Per task: its scenario, its stages and the policy rollouts' success
    /// by stage (what `magma eval` scores).
    pub episodes: BTreeMap<u32, (String, u32, BTreeMap<u32, bool>)>,
}

impl Tally {
    fn merge(mut self, o: Tally) -> Tally {
        self.tasks += o.tasks;
        self.stages_planned += o.stages_planned;
        self.stages_reached += o.stages_reached;
        self.stages_completed += o.stages_completed;
        self.transitions += o.transitions;
        self.positives += o.positives;
        for (k, v) in o.calls {
            *self.calls.entry(k).or_default() += v;
        }
        self.episodes.extend(o.episodes);
        self
    }

    /// `stage_coverage.coverage`.
    pub fn coverage(&self) -> f64 {
        ratio(self.stages_reached as f64, self.stages_planned as f64)
    }

    /// A collector statistic (`COLLECTOR_STATS`).
    pub fn stat(&self, stat: &str) -> f64 {
        let per_task = |x: u64| ratio(x as f64, self.tasks as f64);
        match stat {
            "coverage" => self.coverage(),
            "transitions_per_task" => per_task(self.transitions),
            "positives_per_task" => per_task(self.positives),
            "calls_per_task" => per_task(self.calls.values().sum()),
            other => panic!("no collector statistic {other:?}"),
        }
    }
}

pub(super) fn ratio(a: f64, b: f64) -> f64 {
    if b == 0.0 { 0.0 } else { a / b }
}

/// Tallies one task's events as they are emitted (ids are task-scoped, so
/// the sets stay one task's size).
#[derive(Default)]
pub(super) struct TallySink {
    tally: Tally,
    reached: BTreeSet<u32>,
    completed: BTreeSet<u32>,
    successful: BTreeSet<u64>,
    positive: BTreeSet<u64>,
}

impl EventSink for TallySink {
    fn emit(&mut self, _: u64, event: &Event) -> magma_lake::Result<()> {
        let t = &mut self.tally;
        match event {
            Event::TaskStarted(e) => {
                t.tasks += 1;
                t.stages_planned += e.stages as u64;
                t.episodes.insert(e.task, (e.scenario.clone(), e.stages, BTreeMap::new()));
            }
            Event::StageStarted(e) => {
                self.reached.insert(e.stage);
            }
            Event::Transition(_) => t.transitions += 1,
            Event::ModelCall(m) => *t.calls.entry(m.role.name().to_string()).or_default() += 1,
            Event::Rollout(r) => {
                if r.success {
                    self.successful.insert(r.rollout);
                    self.completed.insert(r.stage);
                }
                if let Some(e) = t.episodes.get_mut(&r.task) {
                    e.2.insert(r.stage, r.success);
                }
            }
            Event::RolloutEdge(e) if self.successful.contains(&e.rollout) => {
                self.positive.insert(e.node);
            }
            _ => {}
        }
        Ok(())
    }
}

impl TallySink {
    fn finish(mut self) -> Tally {
        self.tally.stages_reached = self.reached.len() as u64;
        self.tally.stages_completed = self.completed.len() as u64;
        self.tally.positives = self.positive.len() as u64;
        self.tally
    }
}

/// Collects `tasks` with `cfg` and `models` in memory (tasks in parallel,
/// each into its own tally) and adds the tallies up.
pub fn tally(cfg: &GenConfig, models: &Models, tasks: &[PlannedTask]) -> Result<Tally> {
    let cfg = cfg.effective()?;
    let data = Data::embedded();
    tasks
        .par_iter()
        .map(|t| {
            let mut sink = TallySink::default();
            collect_task(&cfg, models, t, data, &mut sink)?;
            Ok(sink.finish())
        })
        .try_reduce(Tally::default, |a, b| Ok(a.merge(b)))
}

/// The configuration of a calibration collection: the collector with the
/// coach and branching it runs with in the paper's protocol.
pub fn collection_config(collector: Collector, plan: Plan, seed: u64, policy: &str) -> GenConfig {
    GenConfig::new(&format!("calibrate-{collector}-{seed}"), collector, plan, seed, policy)
}

/// The models of `cfg` with `profile` as the policy.
pub(super) fn models_with(cfg: &GenConfig, profile: &Profile) -> Result<Models> {
    Ok(Models {
        policy: Box::new(NoisyOracle { profile: profile.clone() }),
        coach: parse_coach(&cfg.coach)?,
        simuser: parse_simuser(&cfg.simuser)?,
    })
}

/// A suite's score (`SUITE_STATS`) from its tally, as `magma eval` computes it.
pub(super) fn suite_stat(tally: &Tally, kind: SuiteKind, stat: &str) -> f64 {
    let scores = crate::eval::score_episodes(tally.episodes.values().map(|(_, n, r)| (*n, r)), kind);
    match stat {
        "csr" => scores.csr,
        "cgc" => scores.cgc,
        "recovery" => scores.recovery,
        other => panic!("no suite statistic {other:?}"),
    }
}
