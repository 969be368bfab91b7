//! `magma demo`: the whole job on an embedded default, each step printed:
//! the world played by the expert and replayed, a plan over all seven
//! scenarios collected by three collectors, the lake checked and replayed,
//! the metrics, an SFT export and an HTML report.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use magma_collect::collector::Collector;
use magma_collect::generate::{GenConfig, run_collection};
use magma_collect::plan::Plan;
use magma_lake::Lake;
use magma_lake::check::check;
use magma_lake::lake_replay::verify;
use magma_query::export::{ExportFormat, export_sft};
use magma_query::metrics::table2;
use magma_query::report::write_report;
use magma_query::{LakeSession, SessionOptions};
use magma_replay::{Data, GenOptions, TaskSpec, World};
use magma_schemas::ScenarioId;

use crate::cli::DemoArgs;
use crate::output::{data, internal};

/// The embedded default plan of `magma demo`.
const DEMO_PLAN: &str = include_str!("../data/plans/demo.toml");

pub fn demo(a: DemoArgs) -> Result<()> {
    let DemoArgs { lake: lake_dir, out, tasks, report } = a;
    let (lake_dir, out, report) = (lake_dir.as_path(), out.as_path(), report.as_path());
    let plan = Plan::parse("demo.toml", DEMO_PLAN)?;
    let t0 = Instant::now();
    world_check(tasks)?;

    outln!("\n2. collection: the demo plan ({} tasks over all seven scenarios), three collectors\n", plan.len());
    let lake = Lake::create_or_open(lake_dir)?;
    let jobs = std::thread::available_parallelism().map_or(2, |n| n.get());
    let runs = [
        ("demo-magma-gen", Collector::MagmaGen, "noisy-oracle:small", "oracle"),
        ("demo-best-of-n", Collector::BestOfN, "noisy-oracle:large", "none"),
        ("demo-expert", Collector::Expert, "noisy-oracle:large", "none"),
    ];
    for (run, collector, policy, coach) in runs {
        let cfg = GenConfig { coach: coach.into(), ..GenConfig::new(run, collector, plan.clone(), 1, policy) };
        cfg.validate()?;
        let t1 = Instant::now();
        let r = run_collection(&lake, &cfg, jobs, true, &|_, _| {})?;
        outln!(
            "   {run:<15} {:<10} {policy:<19} {:>3} tasks {:>6} transitions {:>4} interventions ({:.2} s)",
            collector.name(),
            r.tasks,
            r.transitions,
            r.interventions,
            t1.elapsed().as_secs_f64()
        );
    }

    outln!("\n3. integrity: the lake checked, every node of every run replayed from the log\n");
    let c = check(&lake)?;
    if !c.problems.is_empty() {
        return Err(data(lake.root(), format!("lake check: {}", c.problems[0])));
    }
    outln!("   lake check: {} batches, {} files, MCAP and Parquet agree", c.batches, c.files);
    for (run, ..) in runs {
        let v = verify(&lake, run)?;
        if let Some((node, logged, got)) = v.mismatch {
            return Err(data(&lake.log_dir(run), format!("node {node} replayed to {got}, logged {logged}")));
        }
        if let Some((node, position)) = v.chat_mismatch {
            let why = format!("node {node}: the logged chat differs from the replayed one at position {position}");
            return Err(data(&lake.log_dir(run), why));
        }
        outln!(
            "   replay verify {run:<15} {:>6} nodes, every state hash matches the log, and every chat message",
            v.nodes
        );
    }

    outln!("\n4. metrics (SQL over the lake): the paper's Table 2 for the three runs\n");
    let session = LakeSession::open(lake_dir, &SessionOptions::default())?;
    let names: Vec<String> = runs.iter().map(|r| r.0.to_string()).collect();
    for line in table2(&session, &names)?.render().lines() {
        outln!("   {line}");
    }

    let run = "demo-magma-gen";
    outln!("\n5. export: the selected (state, action) pairs of {run} as TRL prompt-completion shards\n");
    let r = export_sft(&session, run, out, ExportFormat::Parquet, magma_query::export::SHARD_ROWS_DEFAULT)?;
    let by_origin = r.counts.iter().fold(std::collections::BTreeMap::<&str, usize>::new(), |mut m, ((_, o, _), n)| {
        *m.entry(o.as_str()).or_default() += n;
        m
    });
    let origins: Vec<String> = by_origin.iter().map(|(o, n)| format!("{n} {o}")).collect();
    outln!("   {} rows ({}) in {}", r.rows, origins.join(", "), out.display());

    outln!("\n6. report: the runs as a static HTML report (charts, task list, rollout trees)\n");
    let r = write_report(&session, &names, report)?;
    outln!("   {} tasks, {} nodes, {} files in {}", r.tasks, r.nodes, r.files, report.display());
    outln!("\ndone in {:.1} s\n", t0.elapsed().as_secs_f64());

    let shown = lake_dir.display();
    outln!("where things are:");
    outln!("   {shown}/runs/RUN/log/*.mcap        the events, one channel per kind (open in Foxglove)");
    outln!("   {shown}/tables/TABLE/run=RUN/      the Parquet tables (DataFusion, DuckDB, Polars, pyarrow, Spark)");
    outln!("   {}/data/train-*.parquet   the SFT shards, with a dataset card in README.md", out.display());
    outln!("   {}           the HTML report (opens from disk, no network)", report.join("index.html").display());
    outln!("\nnext:");
    outln!(
        "   magma query --lake {shown} \"SELECT origin, COUNT(*) FROM selected WHERE run = '{run}' GROUP BY origin\""
    );
    outln!("   magma query --lake {shown} \"SELECT * FROM proposals\"");
    outln!("   magma replay state --lake {shown} --run {run} --node 4294967299");
    outln!(
        "   magma gen --lake {shown} --run mine --collector magma-gen --plan data/plans/paper-180.toml --jobs {jobs}"
    );
    outln!("   magma metrics --lake {shown}");
    Ok(())
}

/// Step 1: `tasks` generated tasks of every scenario played by the
/// privileged expert, each replayed from its spec and actions alone to the
/// same state hashes.
fn world_check(tasks: u64) -> Result<()> {
    let t0 = Instant::now();
    outln!("1. the world: generated tasks of every scenario, played by the privileged expert and replayed\n");
    let data = Data::embedded();
    outln!(
        "{:<18} {:>5} {:>7} {:>9} {:>11} {:>13} {:>8}",
        "scenario",
        "tasks",
        "stages",
        "succeeded",
        "transitions",
        "perturbations",
        "replay"
    );
    let mut total_steps = 0u64;
    for id in ScenarioId::ALL {
        let (mut stages, mut ok, mut steps, mut perts) = (0usize, 0usize, 0u64, 0usize);
        let mut replay_ok = true;
        for seed in 0..tasks {
            let spec =
                Arc::new(TaskSpec::generate(id, seed, &GenOptions { steps_cap: 20, variant: None }, true, data)?);
            let mut w = World::new(spec.clone());
            let mut actions = Vec::new();
            let mut hashes = Vec::new();
            while !w.done() {
                perts += if w.stage_steps() == 0 { w.perturbations().len() } else { 0 };
                let a = w.expert_action();
                w.step(&a);
                actions.push(a);
                hashes.push(w.hash());
                if actions.len() > 5_000 {
                    return Err(internal(format!("{id} seed {seed}: the expert did not finish")));
                }
            }
            stages += w.verdicts().len();
            ok += w.verdicts().iter().filter(|v| v.success).count();
            steps += actions.len() as u64;
            // Replay from the spec and the actions alone must give the same hashes.
            let mut r = World::new(spec);
            for (a, h) in actions.iter().zip(&hashes) {
                r.step(a);
                replay_ok &= r.hash() == *h;
            }
        }
        total_steps += steps;
        outln!(
            "{:<18} {:>5} {:>7} {:>9} {:>11} {:>13} {:>8}",
            id.name(),
            tasks,
            stages,
            ok,
            steps,
            perts,
            if replay_ok { "ok" } else { "MISMATCH" }
        );
        if !replay_ok {
            return Err(internal(format!("replay of {id} diverged from the live run")));
        }
    }
    outln!("\n{total_steps} transitions in {:.2} s", t0.elapsed().as_secs_f64());
    Ok(())
}
