//! `magma gen` (a collection, or `--extend` of an existing run) and
//! `magma eval` (a policy on a fixed suite).

use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use magma_collect::eval::{EvalConfig, Scores, Suite, SuiteKind, default_run, run_eval};
use magma_collect::extend::{Extended, Source, extend_from};
use magma_collect::generate::{GenConfig, run_shard};
use magma_collect::plan::{PLAN_TASKS_MAX, Plan};
use magma_lake::Lake;
use magma_lake::shard::Shard;
use magma_query::extend_sql::query_nodes;
use magma_query::{LakeSession, SessionOptions};

use crate::cli::{EvalArgs, GenArgs};
use crate::output::{internal, usage};
use crate::progress::Progress;

pub fn gen_command(a: GenArgs) -> Result<()> {
    if a.extend {
        return extend(a);
    }
    let collector = a.collector.ok_or_else(|| internal("clap lets --collector be absent only with --extend"))?;
    let plan = match (&a.plan, a.tasks) {
        (Some(p), _) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading plan {}", p.display()))?;
            Plan::parse(&p.display().to_string(), &text)?
        }
        (None, Some(n)) if n == 0 || n > PLAN_TASKS_MAX => {
            return Err(usage(format!("--tasks must be 1..={PLAN_TASKS_MAX}, got {n}")));
        }
        (None, Some(n)) => Plan::round_robin(n),
        (None, None) => return Err(usage("give --plan FILE or --tasks N")),
    };
    let cfg = GenConfig {
        run: a.run.clone(),
        collector,
        plan,
        seed: a.seed,
        policy: a.policy,
        injection: !a.no_injection,
        branching: a.branching.unwrap_or(1),
        coach: a.coach.unwrap_or_else(|| collector.default_coach().to_string()),
        simuser: a.simuser,
        concurrency: a.concurrency,
        batch_tasks: a.batch_tasks,
    };
    cfg.validate()?;
    let shard = a.shard.as_deref().map(|s| Shard::parse(s, &|v| std::env::var(v).ok())).transpose()?;
    let lake = Lake::create_or_open(&a.lake)?;
    let bar = Progress::new(&a.run, std::io::stderr().is_terminal());
    let progress = |done: u32, total: u32| bar.tick(done, total);
    let t0 = Instant::now();
    let r = bar.on_a_clock(|| run_shard(&lake, &cfg, shard, a.jobs, a.resume, &progress));
    bar.finish();
    let r = r?;
    let coached =
        if r.interventions > 0 { format!(", {} coach interventions", r.interventions) } else { String::new() };
    let of = shard.map_or(String::new(), |s| format!("shard {s} of "));
    outln!(
        "{of}run {}: {} tasks in {} batches ({} already committed, {} stale files swept), {} transitions{coached} in {:.2} s",
        a.run,
        r.tasks,
        r.batches,
        r.batches_resumed,
        r.files_swept,
        r.transitions,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `gen --extend`: re-executes from nodes of an existing run.
fn extend(a: GenArgs) -> Result<()> {
    let t0 = Instant::now();
    let run = &a.run;
    let sql = match &a.from_sql_file {
        Some(f) => Some(std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?),
        None => a.from_sql.clone(),
    };
    let r = match sql {
        Some(sql) => extend_from_sql(&a.lake, run, &sql, a.branching)?,
        None => magma_collect::extend::extend(&Lake::open(&a.lake)?, run, &a.from_node, a.branching)?,
    };
    if r.already {
        outln!("run {run}: extension {} is already committed; nothing added", r.batch);
    } else {
        outln!(
            "run {run}: extension {} adds {} nodes, {} transitions, {} branches, {} coach interventions in {:.2} s",
            r.batch,
            r.nodes,
            r.transitions,
            r.branches,
            r.interventions,
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Extends `run` of the lake at `root` under every node `sql` returns.
fn extend_from_sql(root: &Path, run: &str, sql: &str, branching: Option<u32>) -> Result<Extended> {
    // A query read from a file ends with a newline the same query typed
    // inline does not have; both name one extension.
    let sql = sql.trim();
    let lake = Lake::open(root)?;
    lake.require_run(run)?;
    let nodes = || -> magma_collect::Result<Vec<u64>> {
        let found = LakeSession::open(root, &SessionOptions::default()).and_then(|s| query_nodes(&s, sql, run));
        found.map_err(|e| magma_collect::Error::Usage(e.to_string()))
    };
    Ok(extend_from(&lake, run, Source::Query { sql, nodes: &nodes }, branching)?)
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let EvalArgs { policy, suite, lake, run, limit, jobs, concurrency, json } = a;
    let suite = Suite::load(&suite)?;
    let run = run.unwrap_or_else(|| default_run(&suite.name, &policy));
    let lake = Lake::create_or_open(&lake)?;
    let bar = Progress::new(&run, std::io::stderr().is_terminal());
    let progress = |done: u32, total: u32| bar.tick(done, total);
    let t0 = Instant::now();
    let cfg = EvalConfig { suite, policy, run: run.clone(), limit, jobs, concurrency };
    let r = bar.on_a_clock(|| run_eval(&lake, &cfg, &progress));
    bar.finish();
    let r = r?;
    if json {
        outln!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    let pct = |x: f64| format!("{:.2}%", 100.0 * x);
    outln!(
        "suite {} ({} tasks), policy {}, run {run} in {}",
        r.suite,
        r.overall.tasks,
        r.policy,
        lake.root().display()
    );
    let row = |name: &str, s: &Scores| -> Result<()> {
        match r.kind {
            SuiteKind::Episodes => {
                outln!("  {name:<18} {:>5} tasks  CSR {:>7}  CGC {:>7}", s.tasks, pct(s.csr), pct(s.cgc))
            }
            SuiteKind::Recovery => outln!(
                "  {name:<18} {:>5} tasks  recovery {:>7} ({} of {} perturbed subgoals)",
                s.tasks,
                pct(s.recovery),
                s.items_succeeded,
                s.items
            ),
        }
        Ok(())
    };
    row("all", &r.overall)?;
    for (k, s) in &r.by_scenario {
        row(k, s)?;
    }
    if r.failed_calls > 0 {
        outln!(
            "  {} of {} model calls had no usable answer (format failures in the log)",
            r.failed_calls,
            r.model_calls
        );
    }
    outln!("  scores in {}; {:.2} s", lake.run_dir(&run).join("eval.json").display(), t0.elapsed().as_secs_f64());
    Ok(())
}
