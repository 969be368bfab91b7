//! The command line's grammar: every subcommand and flag, parsed by clap.
//! Closed sets of values (collectors, scenarios, formats, dialects) are
//! `ValueEnum`s of the libraries, so a wrong value is clap's one-line usage
//! error with the list of possible values.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use magma_collect::collector::Collector;
use magma_query::export::ExportFormat;
use magma_query::format::Format;
use magma_query::remote::{LakeLocation, S3Url};
use magma_query::views::Dialect;
use magma_schemas::ScenarioId;

#[derive(Parser)]
#[command(name = "magma", version, about = "magma-lake: MAGMA-GEN rollout trees as an event-sourced data lake")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// List the seven scenarios with their tools and rule families.
    Scenarios(ScenariosArgs),
    /// Build one task (generated or preset) and print its full spec as JSON.
    Task(TaskArgs),
    /// Collect rollouts into a lake.
    Gen(GenArgs),
    /// Run a policy on a fixed evaluation suite and report CSR, CGC and recovery rate.
    Eval(EvalArgs),
    /// Fit the noisy-oracle stand-ins' profiles: to the paper's baseline rows
    /// (data/calibration/paper.toml, the default), or to a run logged in a lake.
    Calibrate(CalibrateArgs),
    /// Run one of the paper's tables with the stand-ins and print it beside the paper's.
    Reproduce {
        #[command(subcommand)]
        command: ReproduceCommand,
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
    Query(QueryArgs),
    /// The paper's Table 2 (collection resources and data yield) for runs side by side.
    Metrics(MetricsArgs),
    /// Export a run's selected (state, action) pairs as an SFT dataset.
    Export {
        #[command(subcommand)]
        command: ExportCommand,
    },
    /// A static HTML report of a lake (Table 2, charts, task list, rollout trees
    /// with each node's chat and replayed state) that opens from disk with no network.
    Report(ReportArgs),
    /// The whole job on an embedded default: the world checked, a plan over all
    /// seven scenarios collected by magma-gen, best-of-n and expert, the lake
    /// checked and replayed, the metrics table, an SFT export, an HTML report.
    Demo(DemoArgs),
}

#[derive(Subcommand)]
pub enum ReproduceCommand {
    /// Table 2 (collection resources and data yield) on data/plans/paper-180.toml: MAGMA-GEN,
    /// Best-of-N, CLEANER, AutoTraj, Expert, No-Re-Execution and No-Coaching over several
    /// seeds, mean ± std beside the paper's numbers, fitted cells marked.
    Table2(ReproduceTable2Args),
}

#[derive(Subcommand)]
pub enum ExportCommand {
    /// Hugging Face TRL prompt-completion shards (data/train-*-of-*.parquet or
    /// .jsonl.zst) with a dataset card; byte-identical when repeated.
    Sft(ExportSftArgs),
    /// Trace every row of an exported dataset (Parquet or JSONL shards and its card) back to the
    /// lake: lineage ids, prompt and completion against replay, state hashes along the path,
    /// rollouts and successes against subtree_success, the card's counts. One summary line;
    /// exits non-zero naming the first bad row and the check it failed.
    Verify(ExportVerifyArgs),
}

#[derive(Subcommand)]
pub enum LakeCommand {
    /// Regenerate every Parquet table of a run from its MCAP log alone.
    Rebuild(LakeRebuildArgs),
    /// Validate a lake: versions, every committed file's hashes, every file readable, MCAP and
    /// Parquet agreeing; files no commit names are listed as stray (readers never see them).
    Check(LakeCheckArgs),
    /// List the committed files (one absolute path a line): exactly what DuckDB, Polars or Spark
    /// must read to see the lake `magma query` sees (README: "Outside engines").
    Files(LakeFilesArgs),
    /// Print the metric views as `CREATE OR REPLACE TEMPORARY VIEW` statements for another SQL
    /// engine, in the order they build on each other (README: "Outside engines").
    Views(LakeViewsArgs),
    /// Remove a run and all its files; it leaves every reader's view at once. Refused while a
    /// writer holds the run.
    DropRun(LakeDropRunArgs),
    /// Upload a lake's committed batches to object storage (s3://BUCKET/PREFIX), each batch's
    /// commit record after its files, so a reader never sees half a batch; files already there
    /// are not sent again, so a push interrupted and run again completes it.
    Push(LakePushArgs),
}

#[derive(Subcommand)]
pub enum ReplayCommand {
    /// Rebuild one node's state from the events on its path.
    State(ReplayStateArgs),
    /// Replay every node of a run and compare with the logged state hashes.
    Verify(ReplayVerifyArgs),
}

#[derive(Args)]
pub struct ScenariosArgs {
    /// Print tools as JSON schemas (OpenAI `tools` entries) and everything as JSON.
    #[arg(long)]
    pub json: bool,
    /// Read scenario data from DIR (the layout of `data/`) instead of the embedded copy.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

#[derive(Args)]
pub struct TaskArgs {
    #[arg(long)]
    pub scenario: ScenarioId,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A task block of the protocol (e.g. `forbidden`, `team`, `clean_table`).
    #[arg(long)]
    pub variant: Option<String>,
    /// An exact-task preset instead of a generated task.
    #[arg(long)]
    pub preset: Option<String>,
    /// Target-step budget of a generated task.
    #[arg(long, default_value_t = 20)]
    pub steps_cap: u32,
    /// Draw no stage perturbations.
    #[arg(long)]
    pub no_injection: bool,
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

#[derive(Args)]
pub struct GenArgs {
    #[arg(long, value_name = "DIR")]
    pub lake: PathBuf,
    #[arg(long)]
    pub run: String,
    /// The collector (`--help` says what each one does).
    #[arg(long, value_enum, required_unless_present = "extend")]
    pub collector: Option<Collector>,
    /// B: policy samples at every expanded state (magma-gen, no-reexec; expert when > 1).
    /// Default 1; with --extend, the run's.
    #[arg(long)]
    pub branching: Option<u32>,
    /// The coach: oracle, none or openai:<base-url>#<model> (default: oracle for magma-gen, cleaner, autotraj and
    /// no-reexec, which need one; none otherwise).
    #[arg(long)]
    pub coach: Option<String>,
    /// A plan file (TOML task blocks).
    #[arg(long, value_name = "FILE", conflicts_with = "tasks")]
    pub plan: Option<PathBuf>,
    /// N tasks cycling over the seven scenarios.
    #[arg(long)]
    pub tasks: Option<u32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// noisy-oracle:small, noisy-oracle:large, noisy-oracle:PATH (a profile file, as
    /// `magma calibrate` writes) or openai:<base-url>#<model> (comma-separated base URLs: a pool of
    /// endpoints serving the model; so for --coach and --simuser).
    #[arg(long, default_value = "noisy-oracle:small")]
    pub policy: String,
    /// Worker threads; never changes the lake's bytes.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Finish a run that was interrupted.
    #[arg(long)]
    pub resume: bool,
    /// Draw no stage perturbations (the no-injection ablation).
    #[arg(long)]
    pub no_injection: bool,
    /// Re-execute from the lake: rebuild each --from-node state (or each node --from-sql
    /// returns) of the existing run --run by replay, expand it with the run's policy and coach,
    /// and commit the new branches as a new batch of the same run. The same nodes (or query)
    /// and --branching again add nothing.
    #[arg(long, requires = "from", conflicts_with_all = ["collector", "plan", "tasks", "resume", "batch_tasks"])]
    pub extend: bool,
    /// A node id to expand (with --extend); repeatable.
    #[arg(long, value_name = "ID", requires = "extend", group = "from")]
    pub from_node: Vec<u64>,
    /// A query whose `node` column (and `run`, when the lake has several runs) names the nodes
    /// to expand (with --extend), e.g. "SELECT run, child AS node FROM transitions WHERE ...".
    #[arg(long, value_name = "SQL", requires = "extend", group = "from")]
    pub from_sql: Option<String>,
    /// --from-sql with the query read from FILE.
    #[arg(long, value_name = "FILE", requires = "extend", group = "from")]
    pub from_sql_file: Option<PathBuf>,
    /// SimUser: template (built in) or openai:<base-url>#<model>.
    #[arg(long, default_value = "template")]
    pub simuser: String,
    /// Model requests in flight across the campaign (tasks are started to keep them so); never
    /// changes the lake's structure.
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Consecutive tasks per batch: the unit of commit and of --resume, and one Parquet file per
    /// table. Larger batches mean fewer, larger files (faster SQL) and more work lost to a kill.
    #[arg(long, default_value_t = magma_collect::generate::BATCH_TASKS)]
    pub batch_tasks: usize,
    /// Collect only shard K of N (K from 0) of the plan, into the same run as the other shards:
    /// batch b is shard b mod N's. `auto`: from SLURM_ARRAY_TASK_ID (placed by
    /// SLURM_ARRAY_TASK_MIN/STEP/COUNT) or JOB_COMPLETION_INDEX with MAGMA_SHARD_COUNT.
    /// --resume resumes this shard.
    #[arg(long, value_name = "K/N|auto", conflicts_with = "extend")]
    pub shard: Option<String>,
}

#[derive(Args)]
pub struct EvalArgs {
    /// The policy: noisy-oracle:small, noisy-oracle:large or openai:<base-url>#<model>.
    #[arg(long)]
    pub policy: String,
    /// An embedded suite (held-out, recovery) or a suite file (.toml).
    #[arg(long)]
    pub suite: String,
    /// The lake the evaluation run is written to.
    #[arg(long, value_name = "DIR", default_value = "magma-eval-lake")]
    pub lake: PathBuf,
    /// The run name (default: eval-SUITE-POLICY).
    #[arg(long)]
    pub run: Option<String>,
    /// Only the suite's first N tasks (a quick look; recorded in the run).
    #[arg(long)]
    pub limit: Option<u32>,
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct CalibrateArgs {
    /// A targets file (default: the embedded data/calibration/paper.toml).
    #[arg(long, value_name = "FILE", conflicts_with = "lake")]
    pub targets: Option<PathBuf>,
    /// Fit only these profiles of the targets file (default: all of them).
    #[arg(long = "profile", value_name = "NAME", conflicts_with = "lake")]
    pub profiles: Vec<String>,
    /// Where the fitted profiles go: a directory (one NAME.toml per profile; default: the paths
    /// the targets file names) or, with --lake, a file.
    #[arg(long, value_name = "PATH")]
    pub out: Option<PathBuf>,
    /// Fit a profile to what a run of this lake logged (its failure classes, their
    /// persistence across retries and siblings, attempt lengths) instead.
    #[arg(long, value_name = "DIR", requires = "run")]
    pub lake: Option<PathBuf>,
    /// The run to fit (with --lake).
    #[arg(long, requires = "lake")]
    pub run: Option<String>,
    /// The fitted profile's name (with --lake; default: the run's name).
    #[arg(long, requires = "lake")]
    pub name: Option<String>,
}

#[derive(Args)]
pub struct QueryArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// The SQL: tables runs, tasks, stages, nodes, transitions, model_calls,
    /// interventions, rollouts, rollout_edges; views subtree_success,
    /// selected, stage_progress, stage_coverage, proposals, budget.
    pub sql: String,
    /// table, csv or json.
    #[arg(long, value_enum, default_value = "table")]
    pub format: Format,
    /// Allow DDL, DML and COPY (they only change this session, never the lake's files).
    #[arg(long)]
    pub allow_write: bool,
    /// Bytes the query's operators may hold before spilling to a temporary directory
    /// (default: half the machine's memory).
    #[arg(long, value_name = "BYTES")]
    pub memory_limit: Option<usize>,
    /// Worker threads and partitions (default: the machine's cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

#[derive(Args)]
pub struct MetricsArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// Runs to show (default: every run of the lake).
    #[arg(long = "run", value_name = "NAME")]
    pub runs: Vec<String>,
    /// Bytes the queries' operators may hold (default: half the machine's memory).
    #[arg(long, value_name = "BYTES")]
    pub memory_limit: Option<usize>,
}

#[derive(Args)]
pub struct ReportArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// Runs to show (default: every run of the lake).
    #[arg(long = "run", value_name = "NAME")]
    pub runs: Vec<String>,
    /// The report's directory (created, or an earlier report replaced).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct DemoArgs {
    /// Where the demo writes its lake.
    #[arg(long, value_name = "DIR", default_value = "magma-demo-lake")]
    pub lake: PathBuf,
    /// Where the demo writes its SFT export.
    #[arg(long, value_name = "DIR", default_value = "magma-demo-sft")]
    pub out: PathBuf,
    /// Tasks per scenario in the world check (step 1).
    #[arg(long, default_value_t = 4)]
    pub tasks: u64,
    /// Where the demo writes its HTML report.
    #[arg(long, value_name = "DIR", default_value = "magma-demo-report")]
    pub report: PathBuf,
}

#[derive(Args)]
pub struct ReproduceTable2Args {
    /// Seeds 1..=N.
    #[arg(long, default_value_t = 4, conflicts_with = "seed")]
    pub seeds: u64,
    /// These seeds instead (repeatable).
    #[arg(long, value_name = "S")]
    pub seed: Vec<u64>,
    /// The lake the runs go to (kept; runs already there are reused).
    #[arg(long, value_name = "DIR", default_value = "magma-table2-lake")]
    pub lake: PathBuf,
    /// Another plan than the paper's (data/plans/paper-180.toml); the
    /// paper's numbers are printed beside it all the same.
    #[arg(long, value_name = "FILE")]
    pub plan: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct ExportSftArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    #[arg(long)]
    pub run: String,
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// parquet or jsonl (zstd-compressed JSON lines).
    #[arg(long, value_enum, default_value = "parquet")]
    pub format: ExportFormat,
    /// Rows per shard.
    #[arg(long, value_name = "N", default_value_t = magma_query::export::SHARD_ROWS_DEFAULT)]
    pub shard_rows: usize,
}

#[derive(Args)]
pub struct ExportVerifyArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// The exported dataset (the directory holding README.md and data/).
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
}

#[derive(Args)]
pub struct LakeRebuildArgs {
    #[arg(long, value_name = "DIR")]
    pub lake: PathBuf,
    #[arg(long)]
    pub run: String,
}

#[derive(Args)]
pub struct LakeCheckArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// Also repair: remove stray files, rebuild damaged Parquet files from their batch's MCAP
    /// log where the log is intact, finish interrupted drops (runs being written are skipped).
    #[arg(long)]
    pub repair: bool,
}

#[derive(Args)]
pub struct LakeFilesArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (its files listed as s3:// URLs).
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    /// Only these runs (repeatable; default every run).
    #[arg(long)]
    pub run: Vec<String>,
    /// Only this table's Parquet files (`transitions`, ...), or `log` for the MCAP logs.
    #[arg(long)]
    pub table: Option<String>,
    /// A JSON array instead: run, batch, table, path (in the lake), location (absolute),
    /// records, bytes, blake3 of each file.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct LakeViewsArgs {
    /// Also define, first, an empty view for each table this lake has no committed file of
    /// (so the views build on a lake without, say, an `autotraj` run's `repair_steps`).
    #[arg(long, value_name = "DIR")]
    pub lake: Option<PathBuf>,
    /// duckdb, spark or datafusion.
    #[arg(long, value_enum, default_value = "duckdb")]
    pub dialect: Dialect,
    /// A JSON array of {"name", "sql"} instead (statements without their `;`).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct LakePushArgs {
    /// The local lake.
    #[arg(long, value_name = "DIR")]
    pub lake: PathBuf,
    /// Where to: s3://BUCKET/PREFIX (credentials and endpoint from the AWS_* environment).
    #[arg(long, value_name = "S3", value_parser = S3Url::parse)]
    pub to: S3Url,
}

#[derive(Args)]
pub struct LakeDropRunArgs {
    #[arg(long, value_name = "DIR")]
    pub lake: PathBuf,
    #[arg(long)]
    pub run: String,
}

#[derive(Args)]
pub struct ReplayStateArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    #[arg(long)]
    pub run: String,
    #[arg(long)]
    pub node: u64,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct ReplayVerifyArgs {
    /// The lake: a folder, or s3://BUCKET/PREFIX (README: "Object storage").
    #[arg(long, value_name = "DIR|S3")]
    pub lake: LakeLocation,
    #[arg(long)]
    pub run: String,
}
