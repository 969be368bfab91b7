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
use magma_query::export::{ExportFormat, export_sft};
use magma_query::format::{Format, render};
use magma_query::metrics::table2;
use magma_query::{LakeSession, SessionOptions};
use magma_replay::{Data, GenOptions, TaskSpec, World, scenario_info};
use magma_schemas::ScenarioId;

/// mimalloc instead of glibc's malloc: query execution allocates and frees
/// small buffers per batch and per group (BENCHMARKS.md, metrics profile).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
        /// The collector: rollout, magma-gen, best-of-n (10 retries per subgoal), expert (B=1
        /// rollouts; B>1 trees without a coach), no-coach, cleaner (immediate replacement at the
        /// first visible error, then relaunch, 10 attempts), autotraj (one post-hoc repair of each
        /// failed rollout, not executed), no-reexec (magma-gen with proposals kept as labels).
        #[arg(long, required_unless_present = "extend")]
        collector: Option<String>,
        /// B: policy samples per expanded state (magma-gen, no-coach, no-reexec; expert when > 1).
        /// Default 1; with --extend, the run's.
        #[arg(long)]
        branching: Option<u32>,
        /// The coach: oracle, none or openai:<base-url>#<model> (default: oracle for magma-gen, cleaner, autotraj and
        /// no-reexec, which need one; none otherwise).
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
        /// Re-execute from the lake: rebuild each --from-node state (or each node --from-sql
        /// returns) of the existing run --run by replay, expand it with the run's policy and coach,
        /// and commit the new branches as a new batch of the same run. The same nodes (or query)
        /// and --branching again add nothing.
        #[arg(long, requires = "from", conflicts_with_all = ["collector", "plan", "tasks", "resume", "batch_tasks"])]
        extend: bool,
        /// A node id to expand (with --extend); repeatable.
        #[arg(long, value_name = "ID", requires = "extend", group = "from")]
        from_node: Vec<u64>,
        /// A query whose `node` column (and `run`, when the lake has several runs) names the nodes
        /// to expand (with --extend), e.g. "SELECT run, child AS node FROM transitions WHERE ...".
        #[arg(long, value_name = "SQL", requires = "extend", group = "from")]
        from_sql: Option<String>,
        /// --from-sql with the query read from FILE.
        #[arg(long, value_name = "FILE", requires = "extend", group = "from")]
        from_sql_file: Option<PathBuf>,
        /// SimUser: template (built in) or openai:<base-url>#<model>.
        #[arg(long, default_value = "template")]
        simuser: String,
        /// Tasks (so model requests) in flight at once; never changes the lake's structure.
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// Consecutive tasks per batch: the unit of commit and of --resume, and one Parquet file per
        /// table. Larger batches mean fewer, larger files (faster SQL) and more work lost to a kill.
        #[arg(long, default_value_t = magma_ingest::generate::BATCH_TASKS)]
        batch_tasks: usize,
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
    /// Run SQL over a lake's tables and views (read-only unless --allow-write).
    Query {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        /// The SQL: tables runs, tasks, stages, nodes, transitions, model_calls,
        /// interventions, rollouts, rollout_edges; views subtree_success,
        /// selected, stage_coverage, proposals, budget.
        sql: String,
        /// table, csv or json.
        #[arg(long, default_value = "table")]
        format: String,
        /// Allow DDL, DML and COPY (they only change this session, never the lake's files).
        #[arg(long)]
        allow_write: bool,
        /// Bytes the query's operators may hold before spilling to a temporary directory
        /// (default: half the machine's memory).
        #[arg(long, value_name = "BYTES")]
        memory_limit: Option<usize>,
        /// Worker threads and partitions (default: the machine's cores).
        #[arg(long, value_name = "N")]
        threads: Option<usize>,
    },
    /// The paper's Table 2 (collection resources and data yield) for runs side by side.
    Metrics {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        /// Runs to show (default: every run of the lake).
        #[arg(long = "run", value_name = "NAME")]
        runs: Vec<String>,
        /// Bytes the queries' operators may hold (default: half the machine's memory).
        #[arg(long, value_name = "BYTES")]
        memory_limit: Option<usize>,
    },
    /// Export a run's selected (state, action) pairs as an SFT dataset.
    Export {
        #[command(subcommand)]
        command: ExportCommand,
    },
    /// The whole job on an embedded default: the world checked, a plan over all
    /// seven scenarios collected by magma-gen, best-of-n and expert, the lake
    /// checked and replayed, the metrics table, an SFT export.
    Demo {
        /// Where the demo writes its lake.
        #[arg(long, value_name = "DIR", default_value = "magma-demo-lake")]
        lake: PathBuf,
        /// Where the demo writes its SFT export.
        #[arg(long, value_name = "DIR", default_value = "magma-demo-sft")]
        out: PathBuf,
        /// Tasks per scenario in the world check (step 1).
        #[arg(long, default_value_t = 4)]
        tasks: u64,
    },
}

#[derive(Subcommand)]
enum ExportCommand {
    /// Hugging Face TRL prompt-completion shards (data/train-*-of-*.parquet or
    /// .jsonl.zst) with a dataset card; byte-identical when repeated.
    Sft {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        #[arg(long)]
        run: String,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// parquet or jsonl (zstd-compressed JSON lines).
        #[arg(long, default_value = "parquet")]
        format: String,
        /// Rows per shard.
        #[arg(long, value_name = "N", default_value_t = magma_query::export::SHARD_ROWS_DEFAULT)]
        shard_rows: usize,
    },
    /// Trace every row of an exported dataset (Parquet or JSONL shards and its card) back to the
    /// lake: lineage ids, prompt and completion against replay, state hashes along the path,
    /// rollouts and successes against subtree_success, the card's counts. One summary line;
    /// exits non-zero naming the first bad row and the check it failed.
    Verify {
        #[arg(long, value_name = "DIR")]
        lake: PathBuf,
        /// The exported dataset (the directory holding README.md and data/).
        #[arg(long, value_name = "DIR")]
        dataset: PathBuf,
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

/// No transparent huge pages for this process. Where the system's policy
/// lets them (`madvise` or `always`), anonymous memory faults in 2 MiB
/// pages, each zeroed whole by the kernel on first touch: on a
/// 10M-transition lake `magma metrics` spent a sixth of its samples in
/// `clear_page_erms` under `do_huge_pmd_anonymous_page` (hash tables and
/// batches that are built, freed and rebuilt). With this call: 9.5 s of
/// system time against 16 to 18 s, and 21 to 24 s of wall time against 29 s
/// (BENCHMARKS.md).
fn no_transparent_huge_pages() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with PR_SET_THP_DISABLE takes integer arguments only
    // and changes nothing but this process's page-size policy.
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}

fn main() -> ExitCode {
    no_transparent_huge_pages();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// The embedded default plan of `magma demo`.
const DEMO_PLAN: &str = include_str!("../data/plans/demo.toml");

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
        Command::Demo { lake, out, tasks } => demo(&lake, &out, tasks),
        Command::Query { lake, sql, format, allow_write, memory_limit, threads } => {
            let format = Format::parse(&format)?;
            let mut opts = SessionOptions { threads, ..SessionOptions::default() };
            opts.memory_limit = memory_limit.unwrap_or(opts.memory_limit);
            let session = LakeSession::open(&lake, &opts)?;
            let (schema, batches) = session.query(&sql, allow_write)?;
            print!("{}", render(&schema, &batches, format)?);
            Ok(())
        }
        Command::Export { command: ExportCommand::Sft { lake, run, out, format, shard_rows } } => {
            let format = ExportFormat::parse(&format)?;
            let session = LakeSession::open(&lake, &SessionOptions::default())?;
            let r = export_sft(&session, &run, &out, format, shard_rows)?;
            println!("exported {} rows of run {run} to {}:", r.rows, out.display());
            for f in &r.files {
                println!("  {}", f.display());
            }
            Ok(())
        }
        Command::Export { command: ExportCommand::Verify { lake, dataset } } => {
            let session = LakeSession::open(&lake, &SessionOptions::default())?;
            let v = magma_query::export_verify::verify_export(&session, &dataset)?;
            println!("{}", v.summary());
            match (&v.first, &v.card) {
                (Some(f), _) => bail!("{f}"),
                (None, Some(card)) => bail!("the dataset card: {card}"),
                (None, None) => Ok(()),
            }
        }
        Command::Metrics { lake, runs, memory_limit } => {
            let mut opts = SessionOptions::default();
            opts.memory_limit = memory_limit.unwrap_or(opts.memory_limit);
            let session = LakeSession::open(&lake, &opts)?;
            print!("{}", table2(&session, &runs)?.render());
            Ok(())
        }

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
            extend,
            from_node,
            from_sql,
            from_sql_file,
            simuser,
            concurrency,
            batch_tasks,
        } => {
            if extend {
                let t0 = Instant::now();
                let sql = match from_sql_file {
                    Some(f) => Some(std::fs::read_to_string(&f).with_context(|| format!("reading {}", f.display()))?),
                    None => from_sql,
                };
                let r = match sql {
                    Some(sql) => magma_query::extend_sql::extend_from_sql(&lake, &run, &sql, branching)?,
                    None => magma_ingest::extend::extend(&Lake::open(&lake)?, &run, &from_node, branching)?,
                };
                if r.already {
                    println!("run {run}: extension {} is already committed; nothing added", r.batch);
                } else {
                    println!(
                        "run {run}: extension {} adds {} nodes, {} transitions, {} branches, {} coach interventions in {:.2} s",
                        r.batch,
                        r.nodes,
                        r.transitions,
                        r.branches,
                        r.interventions,
                        t0.elapsed().as_secs_f64()
                    );
                }
                return Ok(());
            }
            let collector = collector.expect("clap: --collector is required without --extend");
            let branching = branching.unwrap_or(1);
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
                batch_tasks,
            };
            cfg.validate()?;
            let lake = Lake::create_or_open(&lake)?;
            let tty = std::io::stderr().is_terminal();
            let bar = Progress::new(&run, tty);
            let progress = |done: u32, total: u32| bar.tick(done, total);
            let t0 = Instant::now();
            let r = run_collection(&lake, &cfg, jobs, resume, &progress)?;
            bar.finish();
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
                println!("{}", serde_json::to_string_pretty(&s.to_json())?);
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
            if let Some((node, position)) = v.chat_mismatch {
                bail!("node {node}: the logged chat differs from the replayed one at position {position}");
            }
            println!(
                "run {run}: {} nodes of {} tasks replayed; every state hash matches the log, and so do all {} chat messages",
                v.nodes, v.tasks, v.messages
            );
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

fn demo(lake_dir: &Path, out: &Path, tasks: u64) -> Result<()> {
    let plan = Plan::parse("demo.toml", DEMO_PLAN)?;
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
        "\n2. collection: the demo plan ({} tasks over all seven scenarios), three collectors\n",
        plan.tasks().len()
    );
    let lake = Lake::create_or_open(lake_dir)?;
    let jobs = std::thread::available_parallelism().map_or(2, |n| n.get());
    let runs = [
        ("demo-magma-gen", "magma-gen", "noisy-oracle:small", "oracle"),
        ("demo-best-of-n", "best-of-n", "noisy-oracle:large", "none"),
        ("demo-expert", "expert", "noisy-oracle:large", "none"),
    ];
    for (run, collector, policy, coach) in runs {
        let cfg = GenConfig {
            run: run.into(),
            collector: collector.into(),
            plan: plan.clone(),
            seed: 1,
            policy: policy.into(),
            injection: true,
            branching: 1,
            coach: coach.into(),
            simuser: "template".into(),
            concurrency: 1,
            batch_tasks: magma_ingest::generate::BATCH_TASKS,
        };
        cfg.validate()?;
        let t1 = Instant::now();
        let r = run_collection(&lake, &cfg, jobs, true, &|_, _| {})?;
        println!(
            "   {run:<15} {collector:<10} {policy:<19} {:>3} tasks {:>6} transitions {:>4} interventions ({:.2} s)",
            r.tasks,
            r.transitions,
            r.interventions,
            t1.elapsed().as_secs_f64()
        );
    }

    println!("\n3. integrity: the lake checked, every node of every run replayed from the log\n");
    let c = check(&lake)?;
    if !c.problems.is_empty() {
        bail!("lake check: {}", c.problems[0]);
    }
    println!("   lake check: {} batches, {} files, MCAP and Parquet agree", c.batches, c.files);
    for (run, ..) in runs {
        let v = verify(&lake, run)?;
        if let Some((node, logged, got)) = v.mismatch {
            bail!("replay verify {run}: node {node} replayed to {got}, logged {logged}");
        }
        if let Some((node, position)) = v.chat_mismatch {
            bail!(
                "replay verify {run}: node {node}: the logged chat differs from the replayed one at position {position}"
            );
        }
        println!(
            "   replay verify {run:<15} {:>6} nodes, every state hash matches the log, and every chat message",
            v.nodes
        );
    }

    println!("\n4. metrics (SQL over the lake): the paper's Table 2 for the three runs\n");
    let session = LakeSession::open(lake_dir, &SessionOptions::default())?;
    let names: Vec<String> = runs.iter().map(|r| r.0.to_string()).collect();
    for line in table2(&session, &names)?.render().lines() {
        println!("   {line}");
    }

    let run = "demo-magma-gen";
    println!("\n5. export: the selected (state, action) pairs of {run} as TRL prompt-completion shards\n");
    let r = export_sft(&session, run, out, ExportFormat::Parquet, magma_query::export::SHARD_ROWS_DEFAULT)?;
    let by_origin = r.counts.iter().fold(std::collections::BTreeMap::<&str, usize>::new(), |mut m, ((_, o, _), n)| {
        *m.entry(o.as_str()).or_default() += n;
        m
    });
    let origins: Vec<String> = by_origin.iter().map(|(o, n)| format!("{n} {o}")).collect();
    println!("   {} rows ({}) in {}", r.rows, origins.join(", "), out.display());
    println!("\ndone in {:.1} s\n", t0.elapsed().as_secs_f64());

    let shown = lake_dir.display();
    println!("where things are:");
    println!("   {shown}/runs/RUN/log/*.mcap        the events, one channel per kind (open in Foxglove)");
    println!("   {shown}/tables/TABLE/run=RUN/      the Parquet tables (DataFusion, DuckDB, Polars, pyarrow, Spark)");
    println!("   {}/data/train-*.parquet   the SFT shards, with a dataset card in README.md", out.display());
    println!("\nnext:");
    println!(
        "   magma query --lake {shown} \"SELECT origin, COUNT(*) FROM selected WHERE run = '{run}' GROUP BY origin\""
    );
    println!("   magma query --lake {shown} \"SELECT * FROM proposals\"");
    println!("   magma replay state --lake {shown} --run {run} --node 4294967299");
    println!(
        "   magma gen --lake {shown} --run mine --collector magma-gen --plan data/plans/paper-180.toml --jobs {jobs}"
    );
    println!("   magma metrics --lake {shown}");
    Ok(())
}

/// `magma gen`'s progress on stderr: on a terminal a bar redrawn in place
/// (tasks done / total, elapsed, rate, estimated time left), at most every
/// `PROGRESS_REDRAW_MS`; otherwise a plain line every `PROGRESS_LINE_S`
/// seconds, so short runs print nothing and logs of long ones stay short.
struct Progress {
    run: String,
    tty: bool,
    t0: Instant,
    /// (when last drawn, tasks done at the first tick: the rate counts this
    /// invocation's tasks, not those a resumed run had committed)
    state: std::sync::Mutex<(Option<Instant>, Option<u32>)>,
}

const PROGRESS_REDRAW_MS: u128 = 100;
const PROGRESS_LINE_S: u64 = 30;
const PROGRESS_BAR_WIDTH: usize = 24;

impl Progress {
    fn new(run: &str, tty: bool) -> Progress {
        Progress { run: run.to_string(), tty, t0: Instant::now(), state: std::sync::Mutex::new((None, None)) }
    }

    fn tick(&self, done: u32, total: u32) {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let first = *st.1.get_or_insert(done);
        let now = Instant::now();
        let due = match (self.tty, st.0) {
            (true, None) => true,
            (true, Some(t)) => now.duration_since(t).as_millis() >= PROGRESS_REDRAW_MS || done == total,
            (false, last) => now.duration_since(last.unwrap_or(self.t0)).as_secs() >= PROGRESS_LINE_S,
        };
        if !due {
            return;
        }
        st.0 = Some(now);
        let secs = self.t0.elapsed().as_secs_f64();
        let rate = (done - first.min(done)) as f64 / secs.max(1e-9);
        let eta = if rate > 0.0 && done < total {
            format!(", {} left", hms((total - done) as f64 / rate))
        } else {
            String::new()
        };
        if self.tty {
            let filled =
                if total == 0 { PROGRESS_BAR_WIDTH } else { done as usize * PROGRESS_BAR_WIDTH / total as usize };
            let bar: String = (0..PROGRESS_BAR_WIDTH).map(|i| if i < filled { '#' } else { '-' }).collect();
            eprint!("\r{} [{bar}] {done}/{total} tasks, {}, {rate:.2} tasks/s{eta}\x1b[K", self.run, hms(secs));
        } else {
            eprintln!("{}: {done}/{total} tasks, {}, {rate:.2} tasks/s{eta}", self.run, hms(secs));
        }
    }

    fn finish(&self) {
        if self.tty {
            eprintln!();
        }
    }
}

/// `1h02m03s`, `2m03s` or `3.4s`.
fn hms(secs: f64) -> String {
    let s = secs.round() as u64;
    match s {
        _ if s >= 3600 => format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60),
        _ if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{secs:.1}s"),
    }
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
