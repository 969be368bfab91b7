//! A DataFusion session over one lake: every table registered with its
//! explicit schema and the Hive partition `run`, the sort order the writer
//! guarantees, the views of `sql/`, a memory limit with spilling to a
//! temporary directory, and the read-only guard of `magma query`. The
//! tables read the lake's committed snapshot as of the session's opening
//! (`snapshot::SnapshotStore`): exactly the files commit records name, each
//! checked present with its recorded size, its bytes checked against their
//! hashes as they are read.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::datasource::MemTable;
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl};
use datafusion::error::DataFusionError;
use datafusion::execution::cache::cache_manager::CacheManagerConfig;
use datafusion::execution::disk_manager::{DiskManagerBuilder, DiskManagerMode};
use datafusion::execution::memory_pool::{GreedyMemoryPool, TrackConsumersPool};
use datafusion::execution::object_store::ObjectStoreUrl;
use datafusion::execution::runtime_env::RuntimeEnvBuilder;
use datafusion::logical_expr::{LogicalPlan, SortExpr, col};
use datafusion::prelude::{SQLOptions, SessionConfig, SessionContext};
use magma_lake::Lake;
use magma_lake::lake::resolve_path;
use magma_schemas::events::EventKind;
use magma_schemas::tables::{PARTITION_COLUMN, schema};

use crate::error::{Error, Result, lake_error_in, one_line};
use crate::snapshot::SnapshotStore;
use crate::views::VIEWS;

/// The bound on the memory a query's operators may hold when the machine's
/// memory is unknown: 2 GiB.
pub const MEMORY_LIMIT_FALLBACK: usize = 2 << 30;

/// Default bound on the memory a query's operators may hold before they
/// spill (sorts, aggregations) or fail (a hash join's build side, which
/// DataFusion 56 cannot spill): half the machine's physical memory, else
/// `MEMORY_LIMIT_FALLBACK`. A fixed 2 GiB could not join the transitions of
/// a 10-million-transition lake.
pub fn memory_limit_default() -> usize {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| physical_memory(&m))
        .map_or(MEMORY_LIMIT_FALLBACK, |total| (total / 2).max(256 << 20))
}

/// `MemTotal` of a /proc/meminfo text, in bytes.
fn physical_memory(meminfo: &str) -> Option<usize> {
    let line = meminfo.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// Caps of the session's caches of file listings, file statistics and
/// Parquet footers (see `LakeSession::open`).
const CACHE_LIST_LIMIT: usize = 64 << 20;
const CACHE_STATISTICS_LIMIT: usize = 256 << 20;
const CACHE_METADATA_LIMIT: usize = 1 << 30;

#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Bytes the operators may hold; beyond it they spill or fail.
    pub memory_limit: usize,
    /// Where spill files go (default: a fresh directory under the OS's).
    pub spill_dir: Option<PathBuf>,
    /// Worker threads (default: the machine's cores).
    pub threads: Option<usize>,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions { memory_limit: memory_limit_default(), spill_dir: None, threads: None }
    }
}

/// The column each table's files are sorted by, as written: events are
/// emitted in id order within a batch and a batch covers consecutive tasks,
/// so every file is sorted by `task` then the table's id (ids are
/// `(task << 32) | sequence`). `None` where emission order is not an id
/// order.
pub fn sort_key(kind: EventKind) -> Option<&'static str> {
    match kind {
        EventKind::TaskStarted => Some("task"),
        EventKind::Node => Some("node"),
        EventKind::Transition => Some("child"),
        EventKind::ChatMessage => Some("message"),
        EventKind::ModelCall => Some("call"),
        EventKind::Intervention => Some("intervention"),
        EventKind::Rollout => Some("rollout"),
        // Repair steps are emitted in (intervention, position) order, which
        // no single id column orders strictly.
        EventKind::RunStarted | EventKind::StageStarted | EventKind::RolloutEdge | EventKind::RepairStep => None,
    }
}

/// The tables a session has, by name.
pub fn table_names() -> Vec<&'static str> {
    EventKind::ALL.iter().map(|k| k.table()).collect()
}

/// The schema a table has in SQL: its file schema plus the partition column.
pub fn table_schema(kind: EventKind) -> SchemaRef {
    let mut fields: Vec<Field> = schema(kind).fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new(PARTITION_COLUMN, DataType::Utf8, false));
    Arc::new(Schema::new(fields))
}

pub struct LakeSession {
    ctx: SessionContext,
    runtime: tokio::runtime::Runtime,
    lake: Lake,
    /// The lake's folder, resolved: nothing the session writes goes there.
    root: PathBuf,
    /// Tables with committed files (the rest are empty).
    tables: std::collections::BTreeMap<EventKind, PathBuf>,
}

impl LakeSession {
    /// Opens the lake at `root` and registers its tables and views.
    pub fn open(root: &Path, opts: &SessionOptions) -> Result<LakeSession> {
        LakeSession::open_with(root, None, opts)
    }

    /// Opens a lake on object storage: `cache` is its local copy of the
    /// records (`Remote::mirror`), whose commit records say which files the
    /// tables have; their bytes are read from the remote store as queries
    /// need them, checked as a local lake's are.
    pub fn open_remote(cache: &Lake, remote: &crate::remote::Remote, opts: &SessionOptions) -> Result<LakeSession> {
        LakeSession::open_with(cache.root(), Some(remote), opts)
    }

    fn open_with(root: &Path, remote: Option<&crate::remote::Remote>, opts: &SessionOptions) -> Result<LakeSession> {
        let lake = Lake::open(root)?;
        let resolved = resolve_path(root);
        if let Some(dir) = &opts.spill_dir
            && lake.contains(dir)
        {
            return Err(Error::Usage(format!("the spill directory {} is inside the lake", dir.display())));
        }
        let (store, tables) = snapshot_store(&lake, &resolved, remote)?;
        let threads = opts.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
        let mut builder = tokio::runtime::Builder::new_multi_thread();
        builder.worker_threads(threads.max(1)).thread_name("magma-query");
        if remote.is_some() {
            // The store's HTTP client needs the runtime's I/O and timers.
            builder.enable_all();
        }
        let runtime = builder.build().map_err(|e| Error::Internal(format!("cannot start the query runtime: {e}")))?;
        let disk = match &opts.spill_dir {
            Some(dir) => {
                std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.clone(), message: e.to_string() })?;
                DiskManagerBuilder::default().with_mode(DiskManagerMode::Directories(vec![dir.clone()]))
            }
            None => DiskManagerBuilder::default().with_mode(DiskManagerMode::OsTmpDirectory),
        };
        // One session runs several queries over the same files (`magma
        // metrics` runs three, each planning its views again): list each
        // table once and read each file's footer and statistics once. The
        // default caps (1 MiB of listings, 20 MiB of statistics, 50 MiB of
        // footers) hold a few thousand small files, fewer than a lake of a
        // long campaign has, and an evicting cache re-reads every file per
        // query. The caps bound what the caches may hold, not what they
        // take; the lake's files never change under a session (batches are
        // immutable once committed, and a session reads a fixed snapshot).
        let caches = CacheManagerConfig::default()
            .with_list_files_cache_limit(CACHE_LIST_LIMIT)
            .with_file_statistics_cache_limit(CACHE_STATISTICS_LIMIT)
            .with_metadata_cache_limit(CACHE_METADATA_LIMIT);
        let env = RuntimeEnvBuilder::new()
            .with_cache_manager(caches)
            // First come, first served, up to the limit; an operator that
            // cannot grow spills (or fails, if it cannot spill). A fair pool
            // would cap each spillable operator at an equal share: with three
            // queries' sorts and aggregations open at once, that made the
            // pooling aggregation of a 10M-transition lake spill 650 MB
            // (27 s against 23 s) with most of the limit unused.
            .with_memory_pool(Arc::new(TrackConsumersPool::new(
                GreedyMemoryPool::new(opts.memory_limit),
                std::num::NonZeroUsize::new(3).expect("nonzero"),
            )))
            .with_disk_manager_builder(disk)
            .build_arc()?;
        env.register_object_store(ObjectStoreUrl::local_filesystem().as_ref(), Arc::new(store));
        // DataFusion's own settings can be tuned from the environment
        // (`DATAFUSION_EXECUTION_BATCH_SIZE=32768`, ...); the ones below are
        // the session's and win.
        let config = SessionConfig::from_env()
            .map_err(|e| Error::Usage(format!("a DATAFUSION_* environment variable: {}", one_line(&e))))?
            .with_target_partitions(threads.max(1))
            .with_information_schema(true)
            .set_bool("datafusion.sql_parser.collect_spans", true)
            // A sort reserves this much for its merge phase; keep it within
            // a small limit so that sorts spill instead of failing.
            .set_usize("datafusion.execution.sort_spill_reservation_bytes", (opts.memory_limit / 16).min(10 << 20));
        let ctx = SessionContext::new_with_config_rt(config, env);
        let session = LakeSession { ctx, runtime, lake, root: resolved, tables };
        for kind in EventKind::ALL {
            session.register(kind)?;
        }
        crate::replay_fn::register(&session.ctx, &session.lake);
        for (name, sql) in VIEWS {
            let create = format!("CREATE VIEW {name} AS\n{sql}");
            session
                .block_on(async { session.ctx.sql(&create).await?.collect().await })
                .map_err(|e| Error::Internal(format!("view {name}: {}", one_line(&e))))?;
        }
        Ok(session)
    }

    pub fn lake(&self) -> &Lake {
        &self.lake
    }

    pub fn context(&self) -> &SessionContext {
        &self.ctx
    }

    /// Runs a future on the session's runtime.
    pub fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.runtime.block_on(f)
    }

    fn register(&self, kind: EventKind) -> Result<()> {
        let table: Arc<dyn datafusion::catalog::TableProvider> = match self.tables.get(&kind) {
            // No committed file yet (a lake without coach runs has no
            // interventions): an empty table with the same schema, so
            // queries still plan.
            None => Arc::new(MemTable::try_new(table_schema(kind), vec![vec![]])?),
            Some(dir) => {
                // The folder as the snapshot store lists it: committed files only.
                let url = ListingTableUrl::parse(format!("{}/", dir.display()))?;
                // No footer prefetch: it would read the tail of the last
                // column chunk with the footer, and a segment is checked
                // whole (the footer is then read in two small reads).
                let format = ParquetFormat::default().with_metadata_size_hint(None);
                let mut options = ListingOptions::new(Arc::new(format))
                    .with_file_extension(".parquet")
                    .with_table_partition_cols(vec![(PARTITION_COLUMN.to_string(), DataType::Utf8)]);
                if let Some(key) = sort_key(kind) {
                    let order: Vec<SortExpr> = if kind == EventKind::TaskStarted {
                        vec![col("task").sort(true, false)]
                    } else {
                        vec![col("task").sort(true, false), col(key).sort(true, false)]
                    };
                    options = options.with_file_sort_order(vec![order]);
                }
                let config = ListingTableConfig::new(url).with_listing_options(options).with_schema(schema(kind));
                Arc::new(ListingTable::try_new(config)?)
            }
        };
        self.ctx.register_table(kind.table(), table)?;
        Ok(())
    }

    /// Runs `sql` and collects its result. Without `allow_write`, DDL, DML
    /// and `COPY` are refused; with it, they act on this session (views,
    /// memory tables, `COPY` to a file) but never on the lake's tables,
    /// which only `magma gen` appends to.
    pub fn query(&self, sql: &str, allow_write: bool) -> Result<(SchemaRef, Vec<RecordBatch>)> {
        self.block_on(run_query(self.ctx.clone(), sql.to_string(), allow_write, self.root.clone()))
    }

    /// Runs read-only queries at once on the session's threads and returns
    /// their results in order: independent queries over the same files
    /// (`magma metrics`) keep both cores busy where one query's plan has a
    /// serial phase (a hash join's build side, a final aggregation).
    pub fn query_all(&self, sqls: &[String]) -> Vec<Result<(SchemaRef, Vec<RecordBatch>)>> {
        let tasks: Vec<_> = sqls
            .iter()
            .map(|sql| self.runtime.spawn(run_query(self.ctx.clone(), sql.clone(), false, self.root.clone())))
            .collect();
        tasks
            .into_iter()
            .map(|t| match self.block_on(t) {
                Ok(r) => r,
                Err(e) => Err(Error::Query(format!("query task failed: {e}"))),
            })
            .collect()
    }
}

async fn run_query(
    ctx: SessionContext,
    sql: String,
    allow_write: bool,
    lake_root: PathBuf,
) -> Result<(SchemaRef, Vec<RecordBatch>)> {
    let sql = sql.as_str();
    // The request's SQL is a query error with its position; an error of
    // the lake's (a damaged file found while reading) keeps its kind.
    let failed = |e: DataFusionError| match lake_error_in(&e) {
        Some(_) => Error::DataFusion(e),
        None => Error::Query(describe(&e, sql)),
    };
    let plan = ctx.state().create_logical_plan(sql).await.map_err(failed)?;
    if !allow_write {
        SQLOptions::new()
            .with_allow_ddl(false)
            .with_allow_dml(false)
            .verify_plan(&plan)
            .map_err(|e| Error::Query(format!("{} (queries are read-only; pass --allow-write)", describe(&e, sql))))?;
    } else if let LogicalPlan::Dml(d) = &plan
        && table_names().contains(&d.table_name.table())
    {
        return Err(Error::Query(format!(
            "table {} belongs to the lake and only `magma gen` appends to it",
            d.table_name.table()
        )));
    } else {
        crate::snapshot::refuse_lake_targets(&plan, &lake_root).map_err(Error::Query)?;
    }
    let df = ctx.execute_logical_plan(plan).await.map_err(failed)?;
    let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
    let batches = df.collect().await.map_err(failed)?;
    Ok((schema, batches))
}

/// The snapshot store of `lake` (resolved to `root`): every committed
/// Parquet file, checked present with its recorded size (on a remote lake,
/// read from its store, and checked as it is read); and the tables that
/// have any, with their folders under `root`.
fn snapshot_store(
    lake: &Lake,
    root: &Path,
    remote: Option<&crate::remote::Remote>,
) -> Result<(SnapshotStore, std::collections::BTreeMap<EventKind, PathBuf>)> {
    let snapshot = lake.snapshot()?;
    let mut local = Vec::new();
    let mut remote_files = Vec::new();
    let mut tables = std::collections::BTreeMap::new();
    for (_, _, f) in snapshot.files() {
        let Some(kind) = f.table() else { continue };
        tables.entry(kind).or_insert_with(|| root.join("tables").join(kind.table()));
        if remote.is_some() {
            remote_files.push((root.join(&f.path), f));
            continue;
        }
        let p = lake.committed_path(f)?;
        let md = std::fs::metadata(&p).map_err(|e| Error::Io { path: p.clone(), message: e.to_string() })?;
        local.push((root.join(&f.path), f, md));
    }
    let store = match remote {
        Some(r) => SnapshotStore::remote(root.to_path_buf(), remote_files, r.new_store()?, r.url()),
        None => SnapshotStore::new(root.to_path_buf(), local),
    }
    .map_err(Error::Usage)?;
    Ok((store, tables))
}

/// `s` as a SQL string literal.
pub fn sql_literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// A query error as one line, with the position it points at when
/// DataFusion knows it (parser errors carry it in their text; planning
/// errors in their diagnostic's span).
fn describe(e: &DataFusionError, sql: &str) -> String {
    let msg = one_line(e);
    if msg.contains("at Line:") {
        return msg;
    }
    if msg.contains("found: EOF") {
        let line = sql.trim_end().lines().count().max(1);
        let column = sql.trim_end().lines().last().map_or(0, |l| l.chars().count()) + 1;
        return format!("{msg} (at the end of the query, line {line}, column {column})");
    }
    let span = e.diagnostic().and_then(|d| d.span.or_else(|| d.notes.iter().find_map(|n| n.span)));
    match span {
        Some(s) => format!("{msg} (at line {}, column {})", s.start.line, s.start.column),
        None => msg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_total_is_read_from_meminfo() {
        let m = "MemTotal:       24576000 kB\nMemFree:        1000 kB\n";
        assert_eq!(physical_memory(m), Some(24576000 * 1024));
        assert_eq!(physical_memory("MemFree: 3 kB\n"), None);
        assert_eq!(physical_memory("MemTotal: lots kB\n"), None);
        assert!(memory_limit_default() >= 256 << 20);
    }
}
