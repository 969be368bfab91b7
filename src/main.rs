//! The `magma` command line: a thin layer over the workspace crates. Parses
//! flags, reads files, prints; all logic lives in the libraries.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::io::IsTerminal;

use magma_ingest::Lake;
use magma_ingest::check::check;
use magma_ingest::eval::{EvalConfig, Suite, SuiteKind, default_run, run_eval};
use magma_ingest::generate::{GenConfig, default_coach, run_collection};
use magma_ingest::lake_replay::{node_state, verify};
use magma_ingest::plan::Plan;
use magma_ingest::rebuild::rebuild;
use magma_replay::{Data, GenOptions, TaskSpec, World, scenario_info};
use magma_schemas::ScenarioId;

#[derive(Parser)]
#[command(name = "magma", version, about = "magma-lake: MAGMA-GEN rollout trees as an event-sourced data lake")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the seven scenarios with their tools and rule families.
    Scenarios {
        /// Print tools as JSON schemas (OpenAI `tools` entries) and everything as JSON.
        #[arg(long)]
        json: bool,
        /// Read scenario data from DIR (the layout of `data/`) instead of the embedded copy.
        #[arg(long, value_name = "DIR")]
        data: Option<PathBuf>,
    },
    /// Build one task (generated or preset) and print its full spec as JSON.
    Task {
        #[arg(long)]
        scenario: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A task block of the protocol (e.g. `forbidden`, `team`, `clean_table`).
        #[arg(long)]
        variant: Option<String>,
        /// An exact-task preset instead of a generated task.
        #[arg(long)]
        preset: Option<String>,
        /// Target-step budget of a generated task.
        #[arg(long, default_value_t = 20)]
        steps_cap: u32,
        /// Draw no stage perturbations.
        #[arg(long)]
        no_injection: bool,
        #[arg(long, value_name = "DIR")]
        data: Option<PathBuf>,
    },
    /// Collect rollouts into a lake.
    Gen {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        #[arg(long)]
        run: String,
        /// The collector (this build: rollout, magma-gen, best-of-n, expert, no-coach).
        #[arg(long)]
        collector: String,
        /// B: policy samples per expanded state (magma-gen, no-coach; expert when > 1).
        #[arg(long, default_value_t = 1)]
        branching: u32,
        /// The coach: oracle, none or openai:<base-url>#<model> (default: oracle for magma-gen, none otherwise).
        #[arg(long)]
        coach: Option<String>,
        /// A plan file (TOML task blocks).
        #[arg(long, value_name = "FILE", conflicts_with = "tasks")]
        plan: Option<PathBuf>,
        /// N tasks cycling over the seven scenarios.
        #[arg(long)]
        tasks: Option<u32>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// noisy-oracle:small, noisy-oracle:large or openai:<base-url>#<model>.
        #[arg(long, default_value = "noisy-oracle:small")]
        policy: String,
        /// Worker threads; never changes the lake's bytes.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Finish a run that was interrupted.
        #[arg(long)]
        resume: bool,
        /// Draw no stage perturbations (the no-injection ablation).
        #[arg(long)]
        no_injection: bool,
        /// SimUser: template (built in) or openai:<base-url>#<model>.
        #[arg(long, default_value = "template")]
        simuser: String,
        /// Tasks (so model requests) in flight at once; never changes the lake's structure.
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
    },
    /// Run a policy on a fixed evaluation suite and report CSR, CGC and recovery rate.
    Eval {
        /// The policy: noisy-oracle:small, noisy-oracle:large or openai:<base-url>#<model>.
        #[arg(long)]
        policy: String,
        /// An embedded suite (held-out, recovery) or a suite file (.toml).
        #[arg(long)]
        suite: String,
        /// The lake the evaluation run is written to.
        #[arg(long, value_name = "DIR", default_value = "magma-eval-lake")]
        lake: PathBuf,
        /// The run name (default: eval-SUITE-POLICY).
        #[arg(long)]
        run: Option<String>,
        /// Only the suite's first N tasks (a quick look; recorded in the run).
        #[arg(long)]
        limit: Option<u32>,
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Lake maintenance.
    Lake {
        #[command(subcommand)]
        command: LakeCommand,
    },
    /// Rebuild states from the lake's log.
    Replay {
        #[command(subcommand)]
        command: ReplayCommand,
    },
    /// Run the world on an embedded default: generated tasks of all seven
    /// scenarios played by the privileged expert, each replayed and checked.
    Demo {
        /// Where the demo writes its lake.
        #[arg(long, value_name = "DIR", default_value = "magma-demo-lake")]
        lake: PathBuf,
        /// Tasks per scenario.
        #[arg(long, default_value_t = 4)]
        tasks: u64,
    },
}

#[derive(Subcommand)]
enum LakeCommand {
    /// Regenerate every Parquet table of a run from its MCAP log alone.
    Rebuild {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        #[arg(long)]
        run: String,
    },
    /// Validate a lake: versions, every file readable, MCAP and Parquet agreeing.
    Check {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
    },
}

#[derive(Subcommand)]
enum ReplayCommand {
    /// Rebuild one node's state from the events on its path.
    State {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        #[arg(long)]
        run: String,
        #[arg(long)]
        node: u64,
        #[arg(long)]
        json: bool,
    },
    /// Replay every node of a run and compare with the logged state hashes.
    Verify {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        #[arg(long)]
        run: String,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

fn one_line(e: &anyhow::Error) -> String {
    let parts: Vec<String> = e.chain().map(|c| c.to_string()).collect();
    parts.join(": ").replace('\n', " ")
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scenarios { json, data } => scenarios(json, data.as_deref()),
        Command::Task { scenario, seed, variant, preset, steps_cap, no_injection, data } => {
            let data = load_data(data.as_deref())?;
            let id = parse_scenario(&scenario)?;
            let spec = match preset {
                Some(name) => TaskSpec::preset(id, &name, seed, !no_injection, &data).ok_or_else(|| {
                    anyhow::anyhow!(
                        "scenario {id} has no preset {name:?} (presets: {})",
                        TaskSpec::preset_names(id).join(", ")
                    )
                })??,
                None => TaskSpec::generate(id, seed, &GenOptions { steps_cap, variant }, !no_injection, &data)?,
            };
            println!("{}", serde_json::to_string_pretty(&spec.to_json())?);
            Ok(())
        }
        Command::Demo { lake, tasks } => demo(&lake, tasks),
        Command::Gen {
            lake,
            run,
            collector,
            branching,
            coach,
            plan,
            tasks,
            seed,
            policy,
            jobs,
            resume,
            no_injection,
            simuser,
            concurrency,
        } => {
            let plan = match (plan, tasks) {
                (Some(p), _) => {
                    let text = std::fs::read_to_string(&p).with_context(|| format!("reading plan {}", p.display()))?;
                    Plan::parse(&p.display().to_string(), &text)?
                }
                (None, Some(n)) => Plan::round_robin(n),
                (None, None) => bail!("give --plan FILE or --tasks N"),
            };
            let coach = coach.unwrap_or_else(|| default_coach(&collector).to_string());
            let cfg = GenConfig {
                run: run.clone(),
                collector,
                plan,
                seed,
                policy,
                injection: !no_injection,
                branching,
                coach,
                simuser,
                concurrency,
            };
            cfg.validate()?;
            let lake = Lake::create_or_open(&lake)?;
            let tty = std::io::stderr().is_terminal();
            let progress = |done: u32, total: u32| {
                if tty {
                    eprint!("\r{run}: {done}/{total} tasks");
                }
            };
            let t0 = Instant::now();
            let r = run_collection(&lake, &cfg, jobs, resume, &progress)?;
            if tty {
                eprintln!();
            }
            let coached =
                if r.interventions > 0 { format!(", {} coach interventions", r.interventions) } else { String::new() };
            println!(
                "run {run}: {} tasks in {} batches ({} already committed, {} stale files swept), {} transitions{coached} in {:.2} s",
                r.tasks,
                r.batches,
                r.batches_resumed,
                r.files_swept,
                r.transitions,
                t0.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Eval { policy, suite, lake, run, limit, jobs, concurrency, json } => {
            eval(policy, &suite, &lake, run, limit, jobs, concurrency, json)
        }
        Command::Lake { command: LakeCommand::Rebuild { lake, run } } => {
            let lake = Lake::open(&lake)?;
            let r = rebuild(&lake, &run)?;
            println!(
                "rebuilt {} Parquet files of run {run} from its MCAP log; {} differed from the originals",
                r.files,
                r.changed.len()
            );
            for c in &r.changed {
                println!("  changed: {c}");
            }
            Ok(())
        }
        Command::Lake { command: LakeCommand::Check { lake } } => {
            let lake = Lake::open(&lake)?;
            let r = check(&lake)?;
            println!("{} runs, {} batches, {} files", r.runs, r.batches, r.files);
            for (t, n) in &r.rows {
                println!("  {t:<14} {n:>10} rows");
            }
            for (p, n) in &r.uncommitted {
                println!(
                    "  uncommitted: {p} ({n} events recoverable by a linear scan; `gen --resume` re-runs the batch)"
                );
            }
            if !r.problems.is_empty() {
                for p in &r.problems[1..] {
                    println!("  problem: {p}");
                }
                bail!("{} problem(s); first: {}", r.problems.len(), r.problems[0]);
            }
            println!("ok: MCAP and Parquet agree on every count");
            Ok(())
        }
        Command::Replay { command: ReplayCommand::State { lake, run, node, json } } => {
            let lake = Lake::open(&lake)?;
            let s = node_state(&lake, &run, node)?;
            if s.replayed_hash != s.node.state_hash {
                bail!("node {node}: replayed hash {} differs from the logged {}", s.replayed_hash, s.node.state_hash);
            }
            if json {
                let v = serde_json::json!({
                    "node": s.node,
                    "state_hash": s.replayed_hash,
                    "observation": s.observation,
                    "history": s.history,
                    "privileged": s.world.latent(),
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "node {} (task {}, stage {}, depth {}, origin {})",
                    node,
                    s.node.task,
                    s.node.stage,
                    s.node.depth,
                    s.node.origin.name()
                );
                println!("state hash {} (matches the log)", s.replayed_hash);
                println!("\nobservation:\n  {}", serde_json::to_string(&s.observation)?);
                println!("\nhistory the policy saw ({} messages):", s.history.len());
                for m in &s.history {
                    let calls: Vec<String> =
                        m.tool_calls.iter().map(|c| format!("{}({})", c.function.name, c.function.arguments)).collect();
                    let first = m.content.lines().next().unwrap_or("");
                    println!(
                        "  [{}] {}{}",
                        m.role,
                        first,
                        if calls.is_empty() { String::new() } else { format!(" -> {}", calls.join(", ")) }
                    );
                }
                println!("\nPRIVILEGED (never shown to the policy):\n  {}", serde_json::to_string(&s.world.latent())?);
            }
            Ok(())
        }
        Command::Replay { command: ReplayCommand::Verify { lake, run } } => {
            let lake = Lake::open(&lake)?;
            let v = verify(&lake, &run)?;
            if let Some((node, logged, got)) = v.mismatch {
                bail!(
                    "node {node}: replayed state hash {got} differs from the logged {logged} (after {} nodes)",
                    v.nodes
                );
            }
            println!("run {run}: {} nodes of {} tasks replayed; every state hash matches the log", v.nodes, v.tasks);
            Ok(())
        }
    }
}

fn parse_scenario(name: &str) -> Result<ScenarioId> {
    ScenarioId::from_name(name).ok_or_else(|| {
        let all: Vec<&str> = ScenarioId::ALL.iter().map(|s| s.name()).collect();
        anyhow::anyhow!("unknown scenario {name:?} (one of: {})", all.join(", "))
    })
}

/// The embedded data, or edited copies from `dir` (same layout as `data/`).
fn load_data(dir: Option<&Path>) -> Result<Data> {
    let Some(dir) = dir else { return Ok(Data::embedded().clone()) };
    if !dir.is_dir() {
        bail!("data directory {} does not exist", dir.display());
    }
    let mut files = Vec::new();
    for (id, embedded_name) in Data::embedded_files() {
        let rel = embedded_name.strip_prefix("data/").unwrap_or(embedded_name);
        let path = dir.join(rel);
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        files.push((id, path.display().to_string(), text));
    }
    Ok(Data::parse(&files)?)
}

fn scenarios(json: bool, data: Option<&Path>) -> Result<()> {
    // Loading validates edited data files even when only listing.
    load_data(data)?;
    let infos: Vec<_> = ScenarioId::ALL.into_iter().map(scenario_info).collect();
    if json {
        let out: Vec<serde_json::Value> = infos
            .iter()
            .map(|i| {
                serde_json::json!({
                    "id": i.id,
                    "title": i.title,
                    "tools": i.tools.iter().map(|t| t.json_schema()).collect::<Vec<_>>(),
                    "rule_families": i.rule_families.iter().map(|(n, d)| serde_json::json!({"name": n, "description": d})).collect::<Vec<_>>(),
                    "perturbations": i.perturbations,
                    "attributes": i.attributes,
                    "presets": i.presets,
                    "task_blocks": i.variants,
                    "physics": i.physics,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    for i in infos {
        println!("{} ({}){}", i.title, i.id, if i.physics { "  [rapier3d physics]" } else { "" });
        println!("  tools:");
        for t in &i.tools {
            println!("    {}", t.signature());
        }
        println!("  rule families:");
        for (n, d) in &i.rule_families {
            println!("    {n}: {d}");
        }
        let perts: Vec<&str> = i.perturbations.iter().map(|p| p.name()).collect();
        println!("  uncertainty: {}", if perts.is_empty() { "none".to_string() } else { perts.join(", ") });
        if !i.variants.is_empty() {
            println!("  task blocks: {}", i.variants.join(", "));
        }
        if !i.presets.is_empty() {
            println!("  presets: {}", i.presets.join(", "));
        }
        println!();
    }
    Ok(())
}

fn demo(lake_dir: &Path, tasks: u64) -> Result<()> {
    let t0 = Instant::now();
    println!("1. the world: generated tasks of every scenario, played by the privileged expert and replayed\n");
    let data = Data::embedded();
    println!(
        "{:<18} {:>5} {:>7} {:>9} {:>11} {:>13} {:>8}",
        "scenario", "tasks", "stages", "succeeded", "transitions", "perturbations", "replay"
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
                    bail!("{id} seed {seed}: the expert did not finish");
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
        println!(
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
            bail!("replay of {id} diverged from the live run");
        }
    }
    println!("\n{total_steps} transitions in {:.2} s", t0.elapsed().as_secs_f64());

    println!(
        "\n2. the lake: the same tasks collected on-policy (rollout) and as MAGMA-GEN trees (coach + re-execution)\n"
    );
    let lake = Lake::create_or_open(lake_dir)?;
    let runs = [("demo-rollout", "rollout", "none"), ("demo-magma-gen", "magma-gen", "oracle")];
    for (run, collector, coach) in runs {
        let cfg = GenConfig {
            run: run.into(),
            collector: collector.into(),
            plan: Plan::round_robin((tasks * 7) as u32),
            seed: 1,
            policy: "noisy-oracle:small".into(),
            injection: true,
            branching: 1,
            coach: coach.into(),
            simuser: "template".into(),
            concurrency: 1,
        };
        cfg.validate()?;
        let t1 = Instant::now();
        let r = run_collection(&lake, &cfg, 2, true, &|_, _| {})?;
        println!(
            "   run {run:<15} {:>3} tasks {:>6} transitions ({:.2} s)",
            r.tasks,
            r.transitions,
            t1.elapsed().as_secs_f64()
        );
    }
    let c = check(&lake)?;
    if !c.problems.is_empty() {
        bail!("lake check: {}", c.problems[0]);
    }
    println!("   lake check: {} batches, {} files, MCAP and Parquet agree", c.batches, c.files);
    for (run, _, _) in runs {
        let v = verify(&lake, run)?;
        if let Some((node, logged, got)) = v.mismatch {
            bail!("replay verify {run}: node {node} replayed to {got}, logged {logged}");
        }
        println!("   replay verify {run}: {} nodes replayed from the log, every state hash matches", v.nodes);
    }
    let run = "demo-magma-gen";
    let shown = lake_dir.display();
    println!("\nwhere things are:\n   {shown}/runs/{run}/log/*.mcap       the events (open in Foxglove)");
    println!("   {shown}/tables/*/run={run}/        the Parquet tables (DuckDB, Polars, pyarrow, Spark)");
    println!("\nnext:");
    println!("   magma replay state --lake {shown} --run {run} --node 4294967299");
    println!("   magma task --scenario color_sorting --seed 7");
    println!(
        "   duckdb -c \"select scenario, count(*) from read_parquet('{shown}/tables/tasks/*/*.parquet', hive_partitioning=true) group by 1\""
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn eval(
    policy: String,
    suite: &str,
    lake: &Path,
    run: Option<String>,
    limit: Option<u32>,
    jobs: usize,
    concurrency: usize,
    json: bool,
) -> Result<()> {
    let suite = Suite::load(suite)?;
    let run = run.unwrap_or_else(|| default_run(&suite.name, &policy));
    let lake = Lake::create_or_open(lake)?;
    let tty = std::io::stderr().is_terminal();
    let progress = |done: u32, total: u32| {
        if tty {
            eprint!("\r{run}: {done}/{total} tasks");
        }
    };
    let t0 = Instant::now();
    let cfg = EvalConfig { suite, policy, run: run.clone(), limit, jobs, concurrency };
    let r = run_eval(&lake, &cfg, &progress)?;
    if tty {
        eprintln!();
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    let pct = |x: f64| format!("{:.2}%", 100.0 * x);
    println!(
        "suite {} ({} tasks), policy {}, run {run} in {}",
        r.suite,
        r.overall.tasks,
        r.policy,
        lake.root().display()
    );
    let row = |name: &str, s: &magma_ingest::eval::Scores| match r.kind {
        SuiteKind::Episodes => {
            println!("  {name:<18} {:>5} tasks  CSR {:>7}  CGC {:>7}", s.tasks, pct(s.csr), pct(s.cgc))
        }
        SuiteKind::Recovery => println!(
            "  {name:<18} {:>5} tasks  recovery {:>7} ({} of {} perturbed subgoals)",
            s.tasks,
            pct(s.recovery),
            s.items_succeeded,
            s.items
        ),
    };
    row("all", &r.overall);
    for (k, s) in &r.by_scenario {
        row(k, s);
    }
    if r.failed_calls > 0 {
        println!(
            "  {} of {} model calls had no usable answer (format failures in the log)",
            r.failed_calls, r.model_calls
        );
    }
    println!("  scores in {}; {:.2} s", lake.run_dir(&run).join("eval.json").display(), t0.elapsed().as_secs_f64());
    Ok(())
}
