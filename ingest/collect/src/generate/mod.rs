//! `magma gen`: runs a collector over a plan into the lake. Tasks are grouped
//! into fixed batches (`--batch-tasks` consecutive tasks, `BATCH_TASKS` by default); each batch runs on
//! one rayon worker, writes its own files and commits on its own. The content
//! of a batch depends only on its tasks, so the lake is byte-identical
//! whatever `--jobs` is, and a resumed run equals an uninterrupted one.
//!
//! Everything that can be checked is checked before the run exists (flags,
//! the plan, the first task of every block, model specs), so a bad request
//! never uses up a run name. Tasks are built batch by batch from the plan,
//! so memory does not grow with the plan's length. A served model whose
//! endpoint is down stops the campaign (`health`): batches committed so far
//! are kept, the ones cut short are not committed and `--resume` runs them.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};

use magma_replay::Data;
use magma_schemas::FORMAT_VERSION;
use magma_schemas::events::{EVENTS_VERSION, Event, RunStarted};
use rayon::prelude::*;
use serde_json::{Value, json};

use crate::baselines::{BEST_OF_N, collect_best_of_n, collect_expert};
use crate::collect::{TaskRun, collect_rollout};
use crate::collector::Collector;
use crate::concurrent::{CONCURRENCY_MAX, Gate, map_ordered};
use crate::error::{Error, Result};
use crate::magma_gen::{BRANCHING_MAX, collect_magma_gen, collect_no_reexec, limits_json};
use crate::plan::{Plan, PlannedTask};
use crate::repair::{CLEANER_ATTEMPTS, collect_autotraj, collect_cleaner};
use magma_lake::batch::{BatchWriter, EventSink, VecSink};
use magma_lake::lake::{Holder, Lake, WriterLock};
use magma_lake::record::Recorder;
use magma_lake::shard::Shard;
use magma_models::coach::{Coach, OracleCoach};
use magma_models::health::Watch;
use magma_models::models::{COACHES, is_coach, parse_coach, parse_policy, parse_simuser};
use magma_models::policy::Policy;
use magma_models::simuser::SimUser;

mod open;

use open::*;

pub use open::{committed_tasks, settings_diff};

/// Tasks per batch by default: the most a killed run can lose per worker.
/// Each batch writes one MCAP file and one Parquet file per table, so a
/// campaign of many tasks reads better with larger batches (`--batch-tasks`).
pub const BATCH_TASKS: usize = 8;
/// Bound on `--batch-tasks`: a batch's rows are buffered in memory until it
/// commits.
pub const BATCH_TASKS_MAX: usize = 4096;
/// Tasks in flight per request of the budget, at most: tasks between two
/// requests are started in their place.
pub const TASKS_PER_REQUEST: usize = 2;
/// Bound on `--jobs`.
pub const JOBS_MAX: usize = 256;
#[derive(Clone, Debug, PartialEq)]
pub struct GenConfig {
    pub run: String,
    pub collector: Collector,
    pub plan: Plan,
    pub seed: u64,
    pub policy: String,
    pub injection: bool,
    /// `B`: policy samples per expanded state.
    pub branching: u32,
    /// `oracle`, `none` or `openai:<base-url>#<model>`.
    pub coach: String,
    /// `template` (the built-in SimUser) or `openai:<base-url>#<model>`.
    pub simuser: String,
    /// Model requests in flight across the campaign (`--concurrency`), with
    /// as many tasks started as keep them so; never changes the lake's
    /// structure, so `run.json` does not record it.
    pub concurrency: usize,
    /// Consecutive tasks per batch (`--batch-tasks`): the unit of commit, of
    /// `--resume` and of the lake's files. Recorded in `run.json`.
    pub batch_tasks: usize,
}

impl GenConfig {
    /// A collection of `plan` with `collector`'s default coach, injection
    /// on, `B = 1`, the template SimUser, one request at a time and the
    /// default batch size: what `magma calibrate`, `magma reproduce` and
    /// the demo collect.
    pub fn new(run: &str, collector: Collector, plan: Plan, seed: u64, policy: &str) -> GenConfig {
        GenConfig {
            run: run.into(),
            collector,
            plan,
            seed,
            policy: policy.into(),
            injection: true,
            branching: 1,
            coach: collector.default_coach().into(),
            simuser: "template".into(),
            concurrency: 1,
            batch_tasks: BATCH_TASKS,
        }
    }

    /// What `run.json` records: everything that shapes the run (not `--jobs`,
    /// which never changes the result).
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "run": self.run,
            "collector": self.collector.name(),
            "seed": self.seed,
            "policy": self.policy,
            "coach": self.coach,
            "branching": self.branching,
            "injection": self.injection,
            "batch_tasks": self.batch_tasks,
            "plan": self.plan,
            "format": FORMAT_VERSION,
            "events_version": EVENTS_VERSION,
            "versions": magma_lake::versions(),
        });
        if self.coach == "oracle" {
            v["coach_params"] = OracleCoach::default().params();
        }
        // A stand-in's profile is data that can change (a recalibration, a
        // user's file): the run records every parameter it was collected with.
        if let Some(profile) = self.policy.strip_prefix("noisy-oracle:")
            && let Ok(p) = magma_models::policy::Profile::load(profile)
        {
            v["policy_profile"] = serde_json::to_value(&p).expect("a profile serializes");
        }
        // Recorded only when not the default, so earlier run.json files stay
        // resumable byte for byte.
        if self.simuser != "template" {
            v["simuser"] = json!(self.simuser);
        }
        let served = [&self.policy, &self.coach, &self.simuser];
        if served.iter().any(|s| magma_models::openai::Endpoint::is_spec(s)) {
            v["openai"] = magma_models::openai::Settings::from_env().map(|s| s.to_json()).unwrap_or(Value::Null);
        }
        if self.uses_tree() {
            v["limits"] = limits_json();
        }
        if matches!(self.collector, Collector::BestOfN | Collector::NoCoach) {
            v["best_of_n"] = json!(BEST_OF_N);
        }
        if self.collector == Collector::Cleaner {
            v["cleaner_attempts"] = json!(CLEANER_ATTEMPTS);
        }
        v
    }

    /// Whether the collector runs the magma-gen expansion control.
    pub fn uses_tree(&self) -> bool {
        self.collector.uses_tree(self.branching)
    }

    /// The settings the run actually uses: `no-coach` runs without a coach
    /// whatever `--coach` says. Validates first.
    pub fn effective(&self) -> Result<GenConfig> {
        self.validate()?;
        let mut cfg = self.clone();
        cfg.coach = cfg.collector.effective_coach(&cfg.coach);
        Ok(cfg)
    }

    /// Checks the flags together; one-line usage errors.
    pub fn validate(&self) -> Result<()> {
        magma_lake::lake::check_name("run", &self.run)?;
        self.plan.validate(&format!("plan {:?}", self.plan.name))?;
        if !is_coach(&self.coach) {
            return Err(Error::Usage(format!("unknown coach {:?} (known: {})", self.coach, COACHES.join(", "))));
        }
        if self.concurrency == 0 || self.concurrency > CONCURRENCY_MAX {
            return Err(Error::Usage(format!("--concurrency must be 1..={CONCURRENCY_MAX}, got {}", self.concurrency)));
        }
        if self.batch_tasks == 0 || self.batch_tasks > BATCH_TASKS_MAX {
            return Err(Error::Usage(format!("--batch-tasks must be 1..={BATCH_TASKS_MAX}, got {}", self.batch_tasks)));
        }
        if self.branching == 0 || self.branching > BRANCHING_MAX {
            return Err(Error::Usage(format!("--branching must be 1..={BRANCHING_MAX}, got {}", self.branching)));
        }
        self.collector.check(self.branching, &self.coach)
    }
}

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GenReport {
    pub tasks: u32,
    pub batches: usize,
    pub batches_resumed: usize,
    pub files_swept: usize,
    pub transitions: u64,
    /// Coach consultations (magma-gen, no-reexec), replacements (cleaner)
    /// or post-hoc repairs (autotraj) in the batches this invocation ran.
    pub interventions: u64,
}

fn batch_name(b: usize) -> String {
    format!("batch-{b:06}")
}

/// Runs (or, with `resume`, finishes) a collection. `progress(done, total)`
/// is called as tasks finish.
pub fn run_collection(
    lake: &Lake,
    cfg: &GenConfig,
    jobs: usize,
    resume: bool,
    progress: &(dyn Fn(u32, u32) + Sync),
) -> Result<GenReport> {
    run_shard(lake, cfg, None, jobs, resume, progress)
}

/// `run_collection` of one shard's batches (`magma_lake::shard`), or of all of
/// them with `None`. A shard joins the run its first shard started: its
/// settings must be the run's (`run.json`) and its count the run's
/// (`shards.json`), checked before it writes anything; `resume` is per
/// shard. `progress` counts the shard's tasks.
pub fn run_shard(
    lake: &Lake,
    cfg: &GenConfig,
    shard: Option<Shard>,
    jobs: usize,
    resume: bool,
    progress: &(dyn Fn(u32, u32) + Sync),
) -> Result<GenReport> {
    let cfg = &cfg.effective()?;
    if jobs == 0 || jobs > JOBS_MAX {
        return Err(Error::Usage(format!("--jobs must be 1..={JOBS_MAX}")));
    }
    let Models { policy, coach, simuser } = Models::parse(cfg)?;
    let data = Data::embedded();
    check_blocks(&cfg.plan, cfg.seed, cfg.injection, data)?;
    let config = cfg.to_json();
    let mut report = GenReport::default();
    // One writer per run (or per shard), from here to the last commit.
    let lock = match shard {
        Some(s) => open_shard(lake, cfg, &config, s, resume, &mut report)?,
        None => open_run(lake, cfg, &config, resume, &mut report)?,
    };
    let committed: std::collections::BTreeSet<String> = lake.commits(&cfg.run)?.into_iter().map(|c| c.batch).collect();
    let plan_tasks = cfg.plan.len();
    if !committed.contains("run") && lock.covers("run") {
        let mut w = BatchWriter::begin(lake, &cfg.run, "run", vec![])?;
        w.emit(
            magma_schemas::events::log_time(0, 0) - 1,
            &Event::RunStarted(RunStarted {
                run: cfg.run.clone(),
                format: FORMAT_VERSION,
                collector: cfg.collector.name().into(),
                seed: cfg.seed,
                policy: cfg.policy.clone(),
                coach: cfg.coach.clone(),
                tasks: plan_tasks,
                config: config.clone(),
                versions: magma_lake::versions(),
            }),
        )?;
        w.commit()?;
    }
    // Batches are index ranges of the plan; a batch builds its tasks when it
    // runs, so nothing here grows with the plan.
    let per = cfg.batch_tasks as u32;
    let batch_count = plan_tasks.div_ceil(per) as usize;
    let range = |b: usize| (b as u32 * per)..((b as u32 + 1) * per).min(plan_tasks);
    let ours = |b: &usize| lock.covers(&batch_name(*b));
    let is_pending = |b: &usize| ours(b) && !committed.contains(&batch_name(*b));
    let owned: Vec<usize> = (0..batch_count).filter(ours).collect();
    report.batches = owned.len();
    report.batches_resumed = owned.len() - owned.iter().filter(|b| is_pending(b)).count();
    report.tasks = owned.iter().map(|&b| range(b).len() as u32).sum();
    let total = report.tasks;
    let done = AtomicU32::new(owned.iter().filter(|b| !is_pending(b)).map(|&b| range(b).len() as u32).sum());
    progress(done.load(Ordering::Relaxed), total);
    // `--concurrency` requests in flight across the campaign (every served
    // call takes a permit of the scheduler), and tasks started as needed to
    // keep them so: `--concurrency` tasks, and with a served model up to
    // `TASKS_PER_REQUEST` times more while the budget has room (a task
    // between two requests, simulating, sends nothing).
    magma_models::pool::scheduler().set_limit(cfg.concurrency);
    let served = [&cfg.policy, &cfg.coach, &cfg.simuser].iter().any(|s| magma_models::openai::Endpoint::is_spec(s));
    // At 1, one task at a time: the server sees the calls in the log's order.
    let ceiling = if served && cfg.concurrency > 1 { cfg.concurrency * TASKS_PER_REQUEST } else { cfg.concurrency };
    let gate =
        Gate::elastic(jobs.max(cfg.concurrency), jobs.max(ceiling), || magma_models::pool::scheduler().has_room());
    // Enough batch workers, each running up to a batch's tasks on their own
    // threads; the gate bounds the total.
    let per_batch = ceiling.min(cfg.batch_tasks);
    // Twice the batches the gate can keep busy, so the next batch's tasks
    // take the permits a batch's stragglers free.
    let workers = if ceiling > 1 { jobs.max(2 * ceiling.div_ceil(cfg.batch_tasks)) } else { jobs };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers)
        .build()
        .map_err(|e| Error::Internal(format!("cannot start {jobs} workers: {e}")))?;
    let models = Models { policy, coach, simuser };
    // The served endpoints, and the batches held back from their commit
    // while an endpoint's last calls failed (`health`).
    let watch = Watch::new([
        models.policy.health(),
        models.coach.as_deref().and_then(|c| c.health()),
        models.simuser.as_deref().and_then(|s| s.health()),
    ]);
    let held: Mutex<Vec<BatchWriter>> = Mutex::new(Vec::new());
    let release = || -> Result<()> {
        watch.check()?;
        if watch.settled() {
            let ready = std::mem::take(&mut *held.lock().unwrap_or_else(|e| e.into_inner()));
            for w in ready {
                w.commit()?;
            }
        }
        Ok(())
    };
    let outcome: Result<(u64, u64)> = pool.install(|| {
        (0..batch_count)
            .into_par_iter()
            .filter(is_pending)
            .map(|b| {
                let chunk = cfg.plan.tasks_in(range(b));
                let mut w =
                    BatchWriter::begin(lake, &cfg.run, &batch_name(b), chunk.iter().map(|t| t.index).collect())?;
                let (mut n, mut iv) = (0, 0);
                let run_task = |t: &PlannedTask, sink: &mut dyn EventSink| -> Result<(u64, u64)> {
                    // A task that began or ran while an endpoint went down
                    // is cut short: its batch must not commit.
                    watch.check()?;
                    let c = collect_task(cfg, &models, t, data, sink)?;
                    watch.check()?;
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                    Ok((c.transitions, c.interventions))
                };
                if per_batch <= 1 {
                    for t in chunk.iter() {
                        let (dn, div) = gate.with(|| run_task(t, &mut w))?;
                        (n, iv) = (n + dn, iv + div);
                        release()?;
                    }
                } else {
                    // Each task into its own buffer, then into the batch in
                    // task order.
                    let buffered = map_ordered(&chunk, per_batch, &gate, |t| {
                        let mut sink = VecSink::default();
                        run_task(t, &mut sink).map(|c| (sink, c))
                    });
                    for r in buffered {
                        let (sink, (dn, div)) = r?;
                        for (time, e) in &sink.0 {
                            w.emit(*time, e)?;
                        }
                        (n, iv) = (n + dn, iv + div);
                    }
                }
                // A batch whose last calls failed waits for the endpoint's
                // verdict: an answer commits it, a dead endpoint drops it.
                if watch.settled() {
                    w.commit()?;
                } else {
                    held.lock().unwrap_or_else(|e| e.into_inner()).push(w);
                }
                release()?;
                Ok((n, iv))
            })
            .try_reduce(|| (0, 0), |a, b| Ok((a.0 + b.0, a.1 + b.1)))
    });
    if let Err(why) = watch.check() {
        let kept = lake.commits(&cfg.run).map_or(0, |c| {
            c.iter().filter(|c| magma_lake::shard::batch_number(&c.batch).is_some() && lock.covers(&c.batch)).count()
        });
        let of = owned.len();
        return Err(Error::ModelServer(format!(
            "{why}; {kept} of {of} batches committed, the rest runs with --resume once the server answers \
             (bound: {})",
            magma_models::openai::FAILURES_ENV
        )));
    }
    let (n, iv) = outcome?;
    // The campaign ended inside a run of failures shorter than the bound:
    // those calls are data.
    for w in held.into_inner().unwrap_or_else(|e| e.into_inner()) {
        w.commit()?;
    }
    report.transitions = n;
    report.interventions = iv;
    Ok(report)
}

/// The models a collection uses, parsed once from its specs.
pub struct Models {
    pub policy: Box<dyn Policy>,
    pub coach: Option<Box<dyn Coach>>,
    pub simuser: Option<Box<dyn SimUser>>,
}

impl Models {
    /// The policy, coach and SimUser `cfg` names.
    pub fn parse(cfg: &GenConfig) -> Result<Models> {
        Ok(Models {
            policy: parse_policy(&cfg.policy)?,
            coach: parse_coach(&cfg.coach)?,
            simuser: parse_simuser(&cfg.simuser)?,
        })
    }
}

/// What the collection of one task did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TaskCounts {
    pub transitions: u64,
    /// Coach consultations, replacements or repairs.
    pub interventions: u64,
}

/// Runs `cfg`'s collector (validated: `GenConfig::effective`) on task `t`
/// into `sink`: the one dispatch every collection shares (`magma gen` into
/// the lake, `magma calibrate` into its tallies).
pub fn collect_task(
    cfg: &GenConfig,
    models: &Models,
    t: &PlannedTask,
    data: &Data,
    sink: &mut dyn EventSink,
) -> Result<TaskCounts> {
    let spec = Arc::new(t.spec(cfg.seed, cfg.injection, data)?);
    let mut rec = Recorder::new(&cfg.run, t.index, sink);
    let mut tr = TaskRun::new(&mut rec, spec, cfg.seed, models.policy.as_ref());
    tr.simuser = models.simuser.as_deref();
    let coach = models.coach.as_deref();
    // Validated (`Collector::check`): a collector that needs a coach has one.
    let needs_coach =
        || coach.ok_or_else(|| Error::Internal(format!("the {} collector runs without a coach", cfg.collector)));
    let interventions = match cfg.collector {
        Collector::MagmaGen => collect_magma_gen(&mut tr, t, cfg.branching, coach)?.interventions,
        Collector::BestOfN | Collector::NoCoach => {
            collect_best_of_n(&mut tr, t)?;
            0
        }
        Collector::Expert => collect_expert(&mut tr, t, cfg.branching)?.interventions,
        Collector::NoReexec => collect_no_reexec(&mut tr, t, cfg.branching, needs_coach()?)?.interventions,
        Collector::Cleaner => collect_cleaner(&mut tr, t, needs_coach()?)?.replacements,
        Collector::Autotraj => collect_autotraj(&mut tr, t, needs_coach()?)?.repairs,
        Collector::Recovery => {
            crate::baselines::collect_recovery(&mut tr, t)?;
            0
        }
        Collector::Rollout => {
            collect_rollout(&mut tr, t)?;
            0
        }
    };
    Ok(TaskCounts { transitions: tr.stats.transitions, interventions })
}
