//! `magma gen`: runs a collector over a plan into the lake. Tasks are grouped
//! into fixed batches (`--batch-tasks` consecutive tasks, `BATCH_TASKS` by default); each batch runs on
//! one rayon worker, writes its own files and commits on its own. The content
//! of a batch depends only on its tasks, so the lake is byte-identical
//! whatever `--jobs` is, and a resumed run equals an uninterrupted one.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};

use magma_replay::Data;
use magma_schemas::FORMAT_VERSION;
use magma_schemas::events::{EVENTS_VERSION, Event, RunStarted};
use rayon::prelude::*;
use serde_json::{Value, json};

use crate::baselines::{BEST_OF_N, collect_best_of_n, collect_expert, collect_no_coach};
use crate::batch::{BatchWriter, EventSink, VecSink};
use crate::coach::{COACHES, OracleCoach, is_coach, parse_coach};
use crate::collect::{TaskRun, collect_rollout};
use crate::concurrent::{CONCURRENCY_MAX, Gate, map_ordered};
use crate::error::{Error, Result};
use crate::lake::Lake;
use crate::magma_gen::{BRANCHING_MAX, collect_magma_gen, collect_no_reexec, limits_json};
use crate::plan::{Plan, PlannedTask};
use crate::policy::parse_policy;
use crate::record::Recorder;
use crate::repair::{CLEANER_ATTEMPTS, collect_autotraj, collect_cleaner};
use crate::simuser::parse_simuser;

/// Tasks per batch by default: the most a killed run can lose per worker.
/// Each batch writes one MCAP file and one Parquet file per table, so a
/// campaign of many tasks reads better with larger batches (`--batch-tasks`).
pub const BATCH_TASKS: usize = 8;
/// Bound on `--batch-tasks`: a batch's rows are buffered in memory until it
/// commits.
pub const BATCH_TASKS_MAX: usize = 4096;
/// Bound on `--jobs`.
pub const JOBS_MAX: usize = 256;
/// The collectors this build has.
pub const COLLECTORS: &[&str] =
    &["rollout", "magma-gen", "best-of-n", "expert", "no-coach", "cleaner", "autotraj", "no-reexec", "recovery"];

/// The coach a collector uses when `--coach` is not given.
pub fn default_coach(collector: &str) -> &'static str {
    match collector {
        "magma-gen" | "cleaner" | "autotraj" | "no-reexec" => "oracle",
        _ => "none",
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct GenConfig {
    pub run: String,
    pub collector: String,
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
    /// Tasks in flight at once (`--concurrency`); never changes the lake's
    /// structure, so `run.json` does not record it.
    pub concurrency: usize,
    /// Consecutive tasks per batch (`--batch-tasks`): the unit of commit, of
    /// `--resume` and of the lake's files. Recorded in `run.json`.
    pub batch_tasks: usize,
}

impl GenConfig {
    /// What `run.json` records: everything that shapes the run (not `--jobs`,
    /// which never changes the result).
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "run": self.run,
            "collector": self.collector,
            "seed": self.seed,
            "policy": self.policy,
            "coach": self.coach,
            "branching": self.branching,
            "injection": self.injection,
            "batch_tasks": self.batch_tasks,
            "plan": self.plan,
            "format": FORMAT_VERSION,
            "events_version": EVENTS_VERSION,
            "versions": crate::versions(),
        });
        if self.coach == "oracle" {
            v["coach_params"] = OracleCoach::default().params();
        }
        // Recorded only when not the default, so earlier run.json files stay
        // resumable byte for byte.
        if self.simuser != "template" {
            v["simuser"] = json!(self.simuser);
        }
        let served = [&self.policy, &self.coach, &self.simuser];
        if served.iter().any(|s| crate::openai::Endpoint::is_spec(s)) {
            v["openai"] = crate::openai::Settings::from_env().map(|s| s.to_json()).unwrap_or(Value::Null);
        }
        if self.uses_tree() {
            v["limits"] = limits_json();
        }
        if self.collector == "best-of-n" {
            v["best_of_n"] = json!(BEST_OF_N);
        }
        if self.collector == "cleaner" {
            v["cleaner_attempts"] = json!(CLEANER_ATTEMPTS);
        }
        v
    }

    /// Whether the collector runs the magma-gen expansion control.
    pub fn uses_tree(&self) -> bool {
        match self.collector.as_str() {
            "magma-gen" | "no-coach" | "no-reexec" => true,
            "expert" => self.branching > 1,
            _ => false,
        }
    }

    /// The settings the run actually uses: `no-coach` runs without a coach
    /// whatever `--coach` says. Validates first.
    pub fn effective(&self) -> Result<GenConfig> {
        self.validate()?;
        let mut cfg = self.clone();
        if cfg.collector == "no-coach" {
            cfg.coach = "none".into();
        }
        Ok(cfg)
    }

    /// Checks the flags together; one-line usage errors.
    pub fn validate(&self) -> Result<()> {
        if !COLLECTORS.contains(&self.collector.as_str()) {
            return Err(Error::Usage(format!(
                "unknown collector {:?} (this build has: {})",
                self.collector,
                COLLECTORS.join(", ")
            )));
        }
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
        if self.collector == "recovery" && (self.branching != 1 || self.coach != "none") {
            return Err(Error::Usage(
                "the recovery collector (magma eval's recovery suite) takes neither --branching nor a coach".into(),
            ));
        }
        if self.collector == "rollout" && (self.branching != 1 || self.coach != "none") {
            return Err(Error::Usage(
                "the rollout collector takes neither --branching (it is 1) nor a coach (--coach none)".into(),
            ));
        }
        if self.collector == "expert" && self.coach != "none" {
            return Err(Error::Usage(
                "the expert collector takes no coach (--coach none); it is the tree without one at --branching > 1"
                    .into(),
            ));
        }
        if matches!(self.collector.as_str(), "cleaner" | "autotraj") && (self.branching != 1 || self.coach == "none") {
            return Err(Error::Usage(format!(
                "the {} collector takes no --branching (it is 1) and needs a coach (--coach oracle)",
                self.collector
            )));
        }
        if self.collector == "no-reexec" && self.coach == "none" {
            return Err(Error::Usage(
                "the no-reexec ablation keeps coach proposals as labels: it needs a coach (--coach oracle)".into(),
            ));
        }
        if self.collector == "best-of-n" && (self.branching != 1 || self.coach != "none") {
            return Err(Error::Usage(
                "the best-of-n collector takes neither --branching (it retries instead) nor a coach (--coach none)"
                    .into(),
            ));
        }
        Ok(())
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
    let cfg = &cfg.effective()?;
    if jobs == 0 || jobs > JOBS_MAX {
        return Err(Error::Usage(format!("--jobs must be 1..={JOBS_MAX}")));
    }
    let policy = parse_policy(&cfg.policy)?;
    let coach = parse_coach(&cfg.coach)?;
    let simuser = parse_simuser(&cfg.simuser)?;
    let config = cfg.to_json();
    let mut report = GenReport::default();
    // One writer per run, from here to the last commit.
    let lock = lake.lock_writer(&cfg.run, if resume { "gen --resume" } else { "gen" })?;
    if lake.has_run(&cfg.run) {
        if !resume {
            return Err(Error::Usage(format!(
                "run {:?} already exists in {} and no process is writing it; `--resume` with the same flags finishes it, `magma lake drop-run` removes it",
                cfg.run,
                lake.root().display()
            )));
        }
        let stored = lake.read_run_config(&cfg.run)?;
        if stored != config {
            return Err(Error::Usage(format!(
                "run {:?} was started with other settings; resume it with the same flags (stored: {})",
                cfg.run,
                magma_schemas::canonical_json(&stored)
            )));
        }
        report.files_swept = lake.sweep(&cfg.run, &lock)?.len();
    } else {
        lake.write_run_config(&cfg.run, &config)?;
        lake.sweep(&cfg.run, &lock)?;
    }
    let committed: std::collections::BTreeSet<String> = lake.commits(&cfg.run)?.into_iter().map(|c| c.batch).collect();
    let tasks = cfg.plan.tasks();
    report.tasks = tasks.len() as u32;
    if !committed.contains("run") {
        let mut w = BatchWriter::begin(lake, &cfg.run, "run", vec![])?;
        w.emit(
            magma_schemas::events::log_time(0, 0) - 1,
            &Event::RunStarted(RunStarted {
                run: cfg.run.clone(),
                format: FORMAT_VERSION,
                collector: cfg.collector.clone(),
                seed: cfg.seed,
                policy: cfg.policy.clone(),
                coach: cfg.coach.clone(),
                tasks: tasks.len() as u32,
                config: config.clone(),
                versions: crate::versions(),
            }),
        )?;
        w.commit()?;
    }
    let batches: Vec<(usize, &[PlannedTask])> = tasks.chunks(cfg.batch_tasks).enumerate().collect();
    report.batches = batches.len();
    let pending: Vec<&(usize, &[PlannedTask])> =
        batches.iter().filter(|(b, _)| !committed.contains(&batch_name(*b))).collect();
    report.batches_resumed = batches.len() - pending.len();
    let done = AtomicU32::new((report.batches_resumed * cfg.batch_tasks).min(tasks.len()) as u32);
    let total = tasks.len() as u32;
    progress(done.load(Ordering::Relaxed), total);
    let data = Data::embedded();
    // `--concurrency` tasks in flight: enough batch workers, each running up
    // to a batch's tasks on their own threads; the gate bounds the total.
    let per_batch = cfg.concurrency.min(cfg.batch_tasks);
    // Twice the batches the gate can keep busy, so the next batch's tasks
    // take the permits a batch's stragglers free.
    let workers = if cfg.concurrency > 1 { jobs.max(2 * cfg.concurrency.div_ceil(cfg.batch_tasks)) } else { jobs };
    let gate = Gate::new(jobs.max(cfg.concurrency));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers)
        .build()
        .map_err(|e| Error::Usage(format!("cannot start {jobs} workers: {e}")))?;
    let counts: Vec<(u64, u64)> = pool.install(|| {
        pending
            .par_iter()
            .map(|(b, chunk)| {
                let mut w =
                    BatchWriter::begin(lake, &cfg.run, &batch_name(*b), chunk.iter().map(|t| t.index).collect())?;
                let (mut n, mut iv) = (0, 0);
                let run_task = |t: &PlannedTask, sink: &mut dyn EventSink| -> Result<(u64, u64)> {
                    let (mut n, mut iv) = (0, 0);
                    let spec = Arc::new(t.spec(cfg.seed, cfg.injection, data)?);
                    let mut rec = Recorder::new(&cfg.run, t.index, sink);
                    let mut tr = TaskRun::new(&mut rec, spec, cfg.seed, policy.as_ref());
                    tr.simuser = simuser.as_deref();
                    match cfg.collector.as_str() {
                        "magma-gen" => {
                            iv += collect_magma_gen(&mut tr, t, cfg.branching, coach.as_deref())?.interventions;
                        }
                        "best-of-n" => {
                            collect_best_of_n(&mut tr, t)?;
                        }
                        "expert" => {
                            iv += collect_expert(&mut tr, t, cfg.branching)?.interventions;
                        }
                        "no-coach" => {
                            iv += collect_no_coach(&mut tr, t, cfg.branching)?.interventions;
                        }
                        "no-reexec" => {
                            let coach = coach.as_deref().expect("validated: no-reexec has a coach");
                            iv += collect_no_reexec(&mut tr, t, cfg.branching, coach)?.interventions;
                        }
                        "cleaner" => {
                            let coach = coach.as_deref().expect("validated: cleaner has a coach");
                            iv += collect_cleaner(&mut tr, t, coach)?.replacements;
                        }
                        "autotraj" => {
                            let coach = coach.as_deref().expect("validated: autotraj has a coach");
                            iv += collect_autotraj(&mut tr, t, coach)?.repairs;
                        }
                        "recovery" => crate::eval::collect_recovery(&mut tr, t)?,
                        _ => collect_rollout(&mut tr, t)?,
                    }
                    n += tr.stats.transitions;
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                    Ok((n, iv))
                };
                if per_batch <= 1 {
                    for t in chunk.iter() {
                        let (dn, div) = gate.with(|| run_task(t, &mut w))?;
                        (n, iv) = (n + dn, iv + div);
                    }
                } else {
                    // Each task into its own buffer, then into the batch in
                    // task order.
                    let buffered = map_ordered(chunk, per_batch, &gate, |t| {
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
                w.commit()?;
                Ok((n, iv))
            })
            .collect::<Result<Vec<(u64, u64)>>>()
    })?;
    report.transitions = counts.iter().map(|c| c.0).sum();
    report.interventions = counts.iter().map(|c| c.1).sum();
    Ok(report)
}

/// Tasks of a run that committed batches cover, for reports.
pub fn committed_tasks(lake: &Lake, run: &str) -> Result<BTreeMap<u32, String>> {
    let mut out = BTreeMap::new();
    for c in lake.commits(run)? {
        for t in c.tasks {
            out.insert(t, c.batch.clone());
        }
    }
    Ok(out)
}
