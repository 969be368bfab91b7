//! The lake's layout on disk, its commit protocol, the writer lock and
//! the committed snapshot readers see.
//!
//! ```text
//! LAKE/lake.json                        format versions
//! LAKE/runs/RUN/run.json                config, seeds, versions
//! LAKE/runs/RUN/writer.lock             the run's one-writer lock (empty when free)
//! LAKE/runs/RUN/shards.json             a sharded run's partition (written once)
//! LAKE/runs/RUN/shards/K.lock           shard K's writer lock (empty when free)
//! LAKE/runs/RUN/log/BATCH.mcap          the events (source of truth)
//! LAKE/runs/RUN/commits/BATCH.json      commit records
//! LAKE/runs/RUN/staging/BATCH/          a batch being written (never read)
//! LAKE/tables/TABLE/run=RUN/BATCH.parquet
//! ```
//!
//! A batch's files are written and synced under `staging/`, outside every
//! directory a reader lists, then renamed into place; the batch becomes
//! visible when its commit record is renamed into `commits/`. Readers read
//! exactly the files commit records name (`Lake::snapshot`), after checking
//! each is there with its recorded size; a commit record holds the blake3 of
//! each file and, for Parquet, of each segment (column chunk, and the
//! footer with the page indexes), so that readers verify the bytes they
//! read. Anything no commit names is stray: a batch in progress, or one a
//! kill interrupted; `Lake::sweep` removes it under the writer lock.
//!
//! One writer per run: `gen`, `--resume`, `--extend`, `lake rebuild`,
//! `lake check --repair` and `lake drop-run` take an OS lock (`flock`) on
//! `writer.lock`; the kernel releases it when the process dies. A shard
//! (`gen --shard K/N`) holds `writer.lock` shared and `shards/K.lock`
//! exclusively, so the N shards of a run write at once, two processes
//! never write one shard, and no whole-run writer starts while a shard
//! runs. A shard writes only its own batches (`crate::shard`) and sweeps
//! only theirs; `run.json` and `shards.json` are created once, by a hard
//! link that fails when the file exists, and every shard compares them
//! with its own.

use std::collections::BTreeSet;
use std::fs;
use std::io::{Read, Seek, Write};
use std::path::{Component, Path, PathBuf};

use magma_schemas::FORMAT_VERSION;
use magma_schemas::events::{EVENTS_VERSION, EventKind};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, IoContext, Result};
use crate::shard::{Partition, Shard};

pub const LAKE_FILE: &str = "lake.json";
pub const TMP_PREFIX: &str = ".tmp-";
/// The run's lock file, in its folder.
pub const LOCK_FILE: &str = "writer.lock";
/// A sharded run's partition, in its folder.
pub const SHARDS_FILE: &str = "shards.json";
/// The folder of a run's shard locks (`K.lock`), in its folder.
pub const SHARD_LOCKS: &str = "shards";
/// The folder of a run being dropped (`runs/.drop-RUN`): out of every
/// reader's view, its table files not yet deleted.
pub const DROP_PREFIX: &str = ".drop-";
/// Hex digits kept of a segment's blake3: 64 bits, against accidental
/// damage (the whole file's 256-bit hash is beside them).
pub const SEGMENT_HASH_HEX: usize = 16;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LakeManifest {
    pub format: u32,
    pub events_version: u32,
    pub created_by: String,
}

impl LakeManifest {
    pub fn current() -> LakeManifest {
        LakeManifest { format: FORMAT_VERSION, events_version: EVENTS_VERSION, created_by: crate::library_string() }
    }
}

/// A byte range of a committed file and its hash: the range ends at `.0`
/// and starts where the previous one ended (the first at 0); `.1` is the
/// first `SEGMENT_HASH_HEX` hex digits of the range's blake3.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment(pub u64, pub String);

/// One file a commit makes visible. Unknown keys are refused: a damaged
/// key name would otherwise drop its value silently (`segments` has a
/// default).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommitFile {
    /// Path relative to the lake root.
    pub path: String,
    /// Messages (MCAP) or rows (Parquet).
    pub records: u64,
    pub bytes: u64,
    /// blake3 of the whole file.
    pub blake3: String,
    /// Parquet: the file cut at every column chunk's bounds (the last
    /// segment holds the page indexes and the footer), each with its hash,
    /// so a reader verifies what it reads without hashing the whole file.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<Segment>,
}

/// The record that makes a batch visible.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Commit {
    pub batch: String,
    /// Task indices the batch covers (empty for the run batch).
    pub tasks: Vec<u32>,
    pub files: Vec<CommitFile>,
}

#[derive(Clone, Debug)]
pub struct Lake {
    root: PathBuf,
}

/// Writes `bytes` to `path` through a synced temporary file and a rename,
/// then syncs the directory so the rename survives a power loss.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().expect("lake paths have a parent");
    fs::create_dir_all(dir).at(dir)?;
    let name = path.file_name().expect("file name").to_string_lossy();
    let tmp = dir.join(format!("{TMP_PREFIX}{name}"));
    let mut f = fs::File::create(&tmp).at(&tmp)?;
    f.write_all(bytes).at(&tmp)?;
    f.sync_all().at(&tmp)?;
    drop(f);
    fs::rename(&tmp, path).at(path)?;
    sync_dir(dir)
}

/// Creates `path` with `bytes` unless it exists, atomically on a local or
/// network file system (a hard link from a synced temporary file of this
/// process fails when the name is taken): whether this call created it.
/// Two processes creating one file at once: one creates it, the other
/// reads what it holds.
pub fn create_once(path: &Path, bytes: &[u8]) -> Result<bool> {
    let dir = path.parent().expect("lake paths have a parent");
    fs::create_dir_all(dir).at(dir)?;
    let name = path.file_name().expect("file name").to_string_lossy();
    let tmp = dir.join(format!("{TMP_PREFIX}{name}.{}", std::process::id()));
    let mut f = fs::File::create(&tmp).at(&tmp)?;
    f.write_all(bytes).at(&tmp)?;
    f.sync_all().at(&tmp)?;
    drop(f);
    let linked = fs::hard_link(&tmp, path);
    fs::remove_file(&tmp).at(&tmp)?;
    match linked {
        Ok(()) => sync_dir(dir).map(|()| true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(Error::Io { path: path.to_path_buf(), err: e }),
    }
}

/// The batch a file of a run's log, tables or commit records belongs to:
/// its name without the temporary prefix and the extension.
pub fn batch_of_file(name: &str) -> Option<&str> {
    let name = name.strip_prefix(TMP_PREFIX).unwrap_or(name);
    [".mcap", ".parquet", ".json"].iter().find_map(|ext| name.strip_suffix(ext)).filter(|b| !b.is_empty())
}

/// Makes the entries of `dir` (renames into it) durable.
pub fn sync_dir(dir: &Path) -> Result<()> {
    fs::File::open(dir).and_then(|d| d.sync_all()).at(dir)
}

pub fn file_digest(path: &Path) -> Result<(u64, String)> {
    let bytes = fs::read(path).at(path)?;
    Ok((bytes.len() as u64, digest(&bytes)))
}

/// blake3 of `bytes`, in hex.
pub fn digest(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex().to_string()
}

/// The short hash a segment records.
pub fn segment_digest(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex()[..SEGMENT_HASH_HEX].to_string()
}

/// `bytes` cut at `bounds` (offsets inside it, any order), each piece with
/// its hash.
pub fn segments_of(bytes: &[u8], bounds: impl IntoIterator<Item = u64>) -> Vec<Segment> {
    let len = bytes.len() as u64;
    let mut ends: BTreeSet<u64> = bounds.into_iter().filter(|&b| b > 0 && b < len).collect();
    ends.insert(len);
    let mut start = 0u64;
    let mut out = Vec::with_capacity(ends.len());
    for end in ends {
        out.push(Segment(end, segment_digest(&bytes[start as usize..end as usize])));
        start = end;
    }
    out
}

impl CommitFile {
    /// The file's segments as (start, end, hash).
    pub fn ranges(&self) -> impl Iterator<Item = (u64, u64, &str)> {
        let starts = std::iter::once(0).chain(self.segments.iter().map(|s| s.0));
        starts.zip(&self.segments).map(|(start, s)| (start, s.0, s.1.as_str()))
    }

    /// Checks `bytes` (the whole file) against the record: size, hash and
    /// every segment. The first difference, as a message.
    pub fn verify(&self, bytes: &[u8]) -> std::result::Result<(), String> {
        if self.is_parquet() && self.segments.is_empty() {
            return Err("its commit record holds no segment hashes for it: the commit record is damaged".into());
        }
        if bytes.len() as u64 != self.bytes {
            return Err(format!("{} bytes where its commit recorded {}", bytes.len(), self.bytes));
        }
        if digest(bytes) != self.blake3 {
            let bad: Vec<String> = self
                .ranges()
                .filter(|(a, b, h)| segment_digest(&bytes[*a as usize..*b as usize]) != *h)
                .map(|(a, b, _)| format!("{a}..{b}"))
                .collect();
            return Err(if bad.is_empty() && self.ranges().next().is_some() {
                "contents differ from the blake3 its commit recorded, though every segment matches: the commit \
                 record is damaged"
                    .to_string()
            } else if bad.is_empty() {
                "contents differ from the blake3 its commit recorded".to_string()
            } else {
                format!("contents differ from the blake3 its commit recorded (bytes {})", bad.join(", "))
            });
        }
        if let Some((a, b, _)) = self.ranges().find(|(a, b, h)| segment_digest(&bytes[*a as usize..*b as usize]) != *h)
        {
            // The file is as committed (its blake3 matches): the record's
            // segment list is what was damaged.
            return Err(format!(
                "bytes {a}..{b} differ from the segment hash its commit recorded, though the file's blake3 matches: \
                 the commit record is damaged"
            ));
        }
        Ok(())
    }

    pub fn is_parquet(&self) -> bool {
        self.path.ends_with(".parquet")
    }

    /// The table a Parquet file belongs to (`tables/TABLE/run=RUN/...`).
    pub fn table(&self) -> Option<EventKind> {
        let mut parts = self.path.split('/');
        (parts.next() == Some("tables")).then(|| parts.next().and_then(EventKind::from_table)).flatten()
    }
}

/// A run or batch name: letters, digits, `-`, `_`, `.`, not starting with `.`.
pub fn check_name(kind: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(Error::Usage(format!("invalid {kind} name {name:?} (letters, digits, '-', '_', '.')")))
    }
}

/// The process that holds (or last held) a run's writer lock, from the
/// lock file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Holder {
    pub pid: u32,
    /// The command it runs (`gen`, `lake rebuild`, ...).
    pub what: String,
}

impl Holder {
    fn parse(text: &str) -> Option<Holder> {
        let (pid, what) = text.trim().split_once(' ').unwrap_or((text.trim(), ""));
        Some(Holder { pid: pid.parse().ok()?, what: what.to_string() })
    }

    /// The holder a lock file names, if any.
    pub fn parse_file(path: &Path) -> Option<Holder> {
        let mut text = String::new();
        fs::File::open(path).ok()?.read_to_string(&mut text).ok()?;
        Holder::parse(&text)
    }

    /// `pid N (`magma COMMAND`)`, for refusals.
    pub fn describe(&self) -> String {
        if self.what.is_empty() {
            format!("pid {}", self.pid)
        } else {
            format!("pid {} (`magma {}`)", self.pid, self.what)
        }
    }

    /// Whether the process still exists (Linux: its /proc entry); assumed
    /// alive where that cannot be told.
    pub fn alive(&self) -> bool {
        if cfg!(target_os = "linux") { Path::new("/proc").join(self.pid.to_string()).exists() } else { true }
    }
}

/// The writer lock of one run, or of one shard of it: held while alive,
/// released by `Drop` or by the kernel when the process dies. The file
/// holds `PID COMMAND` while held and is emptied on release, so a finished
/// lake's bytes do not depend on who wrote it.
#[derive(Debug)]
pub struct WriterLock {
    file: fs::File,
    path: PathBuf,
    /// A shard's lock: its shard, and the run's lock held shared beside it
    /// (its bytes untouched: the shards' holders are in their own files).
    shard: Option<(Shard, fs::File)>,
}

impl WriterLock {
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The shard this lock lets its holder write; `None`: the whole run.
    pub fn shard(&self) -> Option<Shard> {
        self.shard.as_ref().map(|(s, _)| *s)
    }

    /// Whether the holder may write batch `batch`.
    pub fn covers(&self, batch: &str) -> bool {
        self.shard().is_none_or(|s| s.owns_batch(batch))
    }
}

impl Drop for WriterLock {
    fn drop(&mut self) {
        let _ = self.file.set_len(0);
        let _ = self.file.unlock();
        if let Some((_, run)) = &self.shard {
            let _ = run.unlock();
        }
    }
}

/// `path` made absolute with every symlink and `..` resolved, as far as it
/// exists; the components below the deepest existing ancestor are taken
/// as written (they name nothing yet, so no symlink can redirect them).
pub fn resolve_path(path: &Path) -> PathBuf {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().map(|d| d.join(path)).unwrap_or_else(|_| path.to_path_buf())
    };
    let mut cur = PathBuf::from("/");
    let mut exists = true;
    for c in abs.components() {
        match c {
            Component::Prefix(p) => cur = PathBuf::from(p.as_os_str()),
            Component::RootDir => cur.push("/"),
            Component::CurDir => {}
            Component::ParentDir => {
                // `cur` is canonical while it exists, so its parent is the
                // physical one.
                cur.pop();
                exists = cur.exists();
            }
            Component::Normal(n) => {
                let next = cur.join(n);
                if exists && fs::symlink_metadata(&next).is_ok() {
                    cur = fs::canonicalize(&next).unwrap_or(next);
                } else {
                    exists = false;
                    cur = next;
                }
            }
        }
    }
    cur
}

/// A reader's view of the lake: every run's commit records, read once.
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// (run, its commits in batch order), runs sorted.
    pub runs: Vec<(String, Vec<Commit>)>,
}

impl Snapshot {
    /// Every committed file, with its run and batch.
    pub fn files(&self) -> impl Iterator<Item = (&str, &Commit, &CommitFile)> {
        self.runs
            .iter()
            .flat_map(|(r, cs)| cs.iter().flat_map(move |c| c.files.iter().map(move |f| (r.as_str(), c, f))))
    }
}

/// One committed file, as `magma lake files` lists it: what an outside
/// engine (DuckDB, Polars, Spark) must read, and nothing else, to see the
/// lake a `magma query` started now would see.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ListedFile {
    pub run: String,
    pub batch: String,
    /// The Parquet table, or `log` for the batch's MCAP log.
    pub table: String,
    /// Relative to the lake root, as in the commit record.
    pub path: String,
    pub records: u64,
    pub bytes: u64,
    pub blake3: String,
}

/// What `Lake::listing` accepts as a table: every Parquet table, and `log`.
pub const LOG_TABLE: &str = "log";

/// What `Lake::drop_run` removed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Dropped {
    pub batches: usize,
    pub files: usize,
    /// A drop interrupted earlier was finished first.
    pub finished_earlier: bool,
}

impl Lake {
    /// Opens the lake at `root`, creating it if it does not exist.
    pub fn create_or_open(root: &Path) -> Result<Lake> {
        let manifest = root.join(LAKE_FILE);
        if !manifest.exists() {
            // Another process creating the same lake at this moment leaves
            // only its temporary manifest.
            let foreign = root.exists()
                && fs::read_dir(root).at(root)?.any(|e| {
                    e.is_ok_and(|e| !e.file_name().to_string_lossy().starts_with(&format!("{TMP_PREFIX}{LAKE_FILE}")))
                });
            if foreign && !manifest.exists() {
                return Err(Error::Usage(format!(
                    "{} exists, is not empty and is not a lake (no {LAKE_FILE})",
                    root.display()
                )));
            }
            fs::create_dir_all(root).at(root)?;
            // A temporary name of this process's own, so that two processes
            // creating one lake both succeed (with the same bytes).
            let text = serde_json::to_vec_pretty(&LakeManifest::current()).expect("manifest");
            let tmp = root.join(format!("{TMP_PREFIX}{LAKE_FILE}.{}", std::process::id()));
            let mut f = fs::File::create(&tmp).at(&tmp)?;
            f.write_all(&text).at(&tmp)?;
            f.sync_all().at(&tmp)?;
            drop(f);
            fs::rename(&tmp, &manifest).at(&manifest)?;
            sync_dir(root)?;
        }
        let lake = Lake::open(root)?;
        // Temporary manifests of creators killed before their rename.
        for (p, pid) in lake.temporary_manifests()? {
            if !(Holder { pid, what: String::new() }).alive() {
                fs::remove_file(&p).at(&p)?;
            }
        }
        Ok(lake)
    }

    /// Opens an existing lake, checking its format version.
    pub fn open(root: &Path) -> Result<Lake> {
        let manifest = root.join(LAKE_FILE);
        if !root.is_dir() {
            return Err(Error::Usage(format!("no lake at {}", root.display())));
        }
        let text = fs::read(&manifest)
            .map_err(|_| Error::Usage(format!("{} is not a lake (no {LAKE_FILE})", root.display())))?;
        let m: LakeManifest = serde_json::from_slice(&text).map_err(|e| Error::corrupt(&manifest, e))?;
        if m.format != FORMAT_VERSION || m.events_version != EVENTS_VERSION {
            return Err(Error::corrupt(
                &manifest,
                format!(
                    "unknown format version {}/{} (this build reads {FORMAT_VERSION}/{EVENTS_VERSION})",
                    m.format, m.events_version
                ),
            ));
        }
        Ok(Lake { root: root.to_path_buf() })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The temporary manifests in the lake's folder (`.tmp-lake.json.PID`),
    /// with their creators' pids.
    pub fn temporary_manifests(&self) -> Result<Vec<(PathBuf, u32)>> {
        let prefix = format!("{TMP_PREFIX}{LAKE_FILE}.");
        let mut out = Vec::new();
        for e in fs::read_dir(&self.root).at(&self.root)? {
            let e = e.at(&self.root)?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix(&prefix).and_then(|p| p.parse().ok()) {
                out.push((e.path(), pid));
            }
        }
        out.sort();
        Ok(out)
    }

    pub fn run_dir(&self, run: &str) -> PathBuf {
        self.root.join("runs").join(run)
    }

    pub fn log_dir(&self, run: &str) -> PathBuf {
        self.run_dir(run).join("log")
    }

    pub fn commits_dir(&self, run: &str) -> PathBuf {
        self.run_dir(run).join("commits")
    }

    /// Where a run's batches are written before their commit.
    pub fn staging_root(&self, run: &str) -> PathBuf {
        self.run_dir(run).join("staging")
    }

    pub fn staging_dir(&self, run: &str, batch: &str) -> PathBuf {
        self.staging_root(run).join(batch)
    }

    pub fn lock_path(&self, run: &str) -> PathBuf {
        self.run_dir(run).join(LOCK_FILE)
    }

    /// Shard `index`'s lock file.
    pub fn shard_lock_path(&self, run: &str, index: u32) -> PathBuf {
        self.run_dir(run).join(SHARD_LOCKS).join(format!("{index}.lock"))
    }

    /// Whether `path` is one of `run`'s lock files (the run's, a shard's).
    pub fn is_lock_file(&self, run: &str, path: &Path) -> bool {
        path == self.lock_path(run)
            || (path.parent() == Some(self.run_dir(run).join(SHARD_LOCKS).as_path())
                && path.extension().is_some_and(|e| e == "lock"))
    }

    /// The batch a file of `run` (relative to the lake) belongs to: its
    /// folder's name under staging, else its own name's stem.
    pub fn batch_of(&self, run: &str, rel: &str) -> Option<String> {
        let staging = self.rel(&self.staging_root(run));
        if let Some(under) = rel.strip_prefix(&staging).and_then(|r| r.strip_prefix('/')) {
            return under.split('/').next().filter(|b| !b.is_empty()).map(str::to_string);
        }
        let name = rel.rsplit('/').next()?;
        // The run's own records (run.json and its temporaries) are no batch.
        if rel.strip_prefix(&self.rel(&self.run_dir(run))).is_some_and(|r| r.matches('/').count() == 1) {
            return None;
        }
        batch_of_file(name).map(str::to_string)
    }

    pub fn partition_path(&self, run: &str) -> PathBuf {
        self.run_dir(run).join(SHARDS_FILE)
    }

    /// The folder of a half-dropped run.
    pub fn drop_dir(&self, run: &str) -> PathBuf {
        self.root.join("runs").join(format!("{DROP_PREFIX}{run}"))
    }

    pub fn table_dir(&self, table: &str, run: &str) -> PathBuf {
        self.root.join("tables").join(table).join(format!("run={run}"))
    }

    pub fn tables_root(&self) -> PathBuf {
        self.root.join("tables")
    }

    pub fn rel(&self, path: &Path) -> String {
        path.strip_prefix(&self.root).unwrap_or(path).to_string_lossy().replace('\\', "/")
    }

    pub fn abs(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }

    /// Whether `path` (resolved: symlinks, `..`, relative to the working
    /// directory) is the lake's folder or inside it.
    pub fn contains(&self, path: &Path) -> bool {
        resolve_path(path).starts_with(resolve_path(&self.root))
    }

    /// Runs in the lake, sorted.
    pub fn runs(&self) -> Result<Vec<String>> {
        let dir = self.root.join("runs");
        if !dir.exists() {
            return Ok(Vec::new());
        }
        let mut out = Vec::new();
        for e in fs::read_dir(&dir).at(&dir)? {
            let e = e.at(&dir)?;
            let name = e.file_name().to_string_lossy().into_owned();
            // A dot name is no run (run names cannot start with a dot): a
            // run being dropped.
            if !name.starts_with('.') && e.path().join("run.json").exists() {
                out.push(name);
            }
        }
        out.sort();
        Ok(out)
    }

    pub fn has_run(&self, run: &str) -> bool {
        self.run_dir(run).join("run.json").exists()
    }

    /// Fails with a usage error naming the known runs if `run` is not one.
    pub fn require_run(&self, run: &str) -> Result<()> {
        check_name("run", run)?;
        if self.has_run(run) {
            return Ok(());
        }
        let runs = self.runs()?;
        Err(Error::Usage(format!(
            "unknown run {run:?} in {} (runs: {})",
            self.root.display(),
            if runs.is_empty() { "none".to_string() } else { runs.join(", ") }
        )))
    }

    pub fn write_run_config(&self, run: &str, config: &Value) -> Result<()> {
        check_name("run", run)?;
        write_atomic(&self.run_dir(run).join("run.json"), &serde_json::to_vec_pretty(config).expect("config"))
    }

    /// Writes `run.json` unless it exists (the first shard of a run to
    /// start writes it, the same bytes `write_run_config` would); whether
    /// this call wrote it.
    pub fn create_run_config(&self, run: &str, config: &Value) -> Result<bool> {
        check_name("run", run)?;
        create_once(&self.run_dir(run).join("run.json"), &serde_json::to_vec_pretty(config).expect("config"))
    }

    /// A sharded run's partition, if one of its shards started.
    pub fn partition(&self, run: &str) -> Result<Option<Partition>> {
        let p = self.partition_path(run);
        match fs::read(&p) {
            Ok(text) => serde_json::from_slice(&text).map(Some).map_err(|e| Error::corrupt(&p, e)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::Io { path: p, err: e }),
        }
    }

    /// Checks that `shard` partitions `run` as its other shards do; with
    /// `create`, records the partition if no shard did yet. A one-line
    /// refusal otherwise: shards of different counts would own the same
    /// batches.
    pub fn agree_partition(&self, run: &str, shard: Shard, create: bool) -> Result<()> {
        let want = Partition::of(shard);
        if create {
            let mut text = serde_json::to_vec_pretty(&want).expect("partition");
            text.push(b'\n');
            create_once(&self.partition_path(run), &text)?;
        }
        match self.partition(run)? {
            Some(p) if p == want => Ok(()),
            Some(p) if p.rule != want.rule => Err(Error::Usage(format!(
                "run {run:?} is partitioned by another rule ({:?}, in {}); this build partitions by {:?}",
                p.rule,
                self.partition_path(run).display(),
                want.rule
            ))),
            Some(p) => Err(Error::Usage(format!(
                "run {run:?} is collected in {} shards ({}), not {}: --shard {shard} would share batches with them; \
                 give --shard K/{}",
                p.count,
                self.partition_path(run).display(),
                shard.count,
                p.count
            ))),
            None => Ok(()),
        }
    }

    /// The run's settings. Once the run batch is committed, they must equal
    /// the config its `run_started` event logged (a flipped digit in
    /// `run.json` otherwise changed a seed silently; found by the fuzzer).
    pub fn read_run_config(&self, run: &str) -> Result<Value> {
        self.require_run(run)?;
        let p = self.run_dir(run).join("run.json");
        let text = fs::read(&p).at(&p)?;
        let config: Value = serde_json::from_slice(&text).map_err(|e| Error::corrupt(&p, e))?;
        if self.commits_dir(run).join("run.json").exists() {
            let log = self.log_dir(run).join("run.mcap");
            let logged = crate::mcap_log::read_all(&log)?.into_iter().find_map(|(_, e)| match e {
                magma_schemas::events::Event::RunStarted(r) => Some(r.config),
                _ => None,
            });
            if logged.as_ref() != Some(&config) {
                return Err(Error::corrupt(&p, format!("differs from the settings logged in {}", log.display())));
            }
        }
        Ok(config)
    }

    /// The commit records of `run`, sorted by batch name.
    pub fn commits(&self, run: &str) -> Result<Vec<Commit>> {
        let dir = self.commits_dir(run);
        if !dir.exists() {
            return Ok(Vec::new());
        }
        let mut names: Vec<PathBuf> = Vec::new();
        for e in fs::read_dir(&dir).at(&dir)? {
            let p = e.at(&dir)?.path();
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if name.ends_with(".json") && !name.starts_with(TMP_PREFIX) {
                names.push(p);
            }
        }
        names.sort();
        names
            .into_iter()
            .map(|p| {
                let text = fs::read(&p).at(&p)?;
                let c: Commit = serde_json::from_slice(&text).map_err(|e| Error::corrupt(&p, e))?;
                // A record is named after its batch.
                if p.file_stem().is_none_or(|s| s.to_string_lossy() != c.batch) {
                    return Err(Error::corrupt(&p, format!("names batch {:?}", c.batch)));
                }
                // Segment bounds rise strictly and end at the file's size:
                // readers slice files by them.
                for f in &c.files {
                    let mut prev = 0;
                    for seg in &f.segments {
                        if seg.0 <= prev || seg.0 > f.bytes {
                            return Err(Error::corrupt(
                                &p,
                                format!("{}: segment bound {} out of order (file of {} bytes)", f.path, seg.0, f.bytes),
                            ));
                        }
                        prev = seg.0;
                    }
                    if !f.segments.is_empty() && prev != f.bytes {
                        return Err(Error::corrupt(
                            &p,
                            format!("{}: segments end at {prev}, not at {} bytes", f.path, f.bytes),
                        ));
                    }
                }
                Ok(c)
            })
            .collect()
    }

    /// Writes a commit record: the batch is visible from its rename on.
    /// One line of JSON (a record of a large batch holds many segments).
    pub fn commit(&self, run: &str, commit: &Commit) -> Result<()> {
        let path = self.commits_dir(run).join(format!("{}.json", commit.batch));
        let mut text = serde_json::to_vec(commit).expect("commit");
        text.push(b'\n');
        write_atomic(&path, &text)
    }

    /// Every run's commit records, as of now: what a reader reads.
    pub fn snapshot(&self) -> Result<Snapshot> {
        let mut out = Snapshot::default();
        for run in self.runs()? {
            let commits = self.commits(&run)?;
            out.runs.push((run, commits));
        }
        Ok(out)
    }

    /// The committed files of `runs` (every run when empty), of one table
    /// (a Parquet table, or `LOG_TABLE`) or all, in snapshot order (run,
    /// batch, file): one snapshot, as a reader takes it, each file checked
    /// there with its recorded size. A batch is listed whole or not at all;
    /// nothing of a run being written past its last commit, nothing stray.
    pub fn listing(&self, runs: &[String], table: Option<&str>) -> Result<Vec<ListedFile>> {
        self.listing_checked(runs, table, true)
    }

    /// `listing`, the files checked there (`present`) or not: the local copy
    /// of a remote lake holds its records, not its files, which the remote
    /// has whole once their record is there.
    pub fn listing_checked(&self, runs: &[String], table: Option<&str>, present: bool) -> Result<Vec<ListedFile>> {
        if let Some(t) = table
            && t != LOG_TABLE
            && EventKind::from_table(t).is_none()
        {
            let mut known: Vec<&str> = EventKind::ALL.iter().map(|k| k.table()).collect();
            known.sort();
            return Err(Error::Usage(format!("unknown table {t:?} (tables: {}, and {LOG_TABLE})", known.join(", "))));
        }
        for r in runs {
            self.require_run(r)?;
        }
        let snap = self.snapshot()?;
        let mut out = Vec::new();
        for (run, commit, f) in snap.files() {
            if !runs.is_empty() && !runs.iter().any(|r| r == run) {
                continue;
            }
            let t = f.table().map_or(LOG_TABLE, |k| k.table());
            if table.is_some_and(|want| want != t) {
                continue;
            }
            if present {
                self.committed_path(f)?;
            }
            out.push(ListedFile {
                run: run.to_string(),
                batch: commit.batch.clone(),
                table: t.to_string(),
                path: f.path.clone(),
                records: f.records,
                bytes: f.bytes,
                blake3: f.blake3.clone(),
            });
        }
        Ok(out)
    }

    /// The path of a committed file after checking that it is there with
    /// the size its commit recorded: what every reader checks before
    /// reading (a stat, not a hash).
    pub fn committed_path(&self, f: &CommitFile) -> Result<PathBuf> {
        let p = self.abs(&f.path);
        match fs::metadata(&p) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(Error::corrupt(&p, format!("a committed file is missing; {}", self.damage_hint(f))))
            }
            Err(e) => Err(Error::Io { path: p, err: e }),
            Ok(m) if m.len() != f.bytes => Err(Error::corrupt(
                &p,
                format!("{} bytes where its commit recorded {}; {}", m.len(), f.bytes, self.damage_hint(f)),
            )),
            Ok(_) => Ok(p),
        }
    }

    /// A committed file's bytes, checked against its whole hash.
    pub fn read_verified(&self, f: &CommitFile) -> Result<Vec<u8>> {
        let p = self.committed_path(f)?;
        let bytes = fs::read(&p).at(&p)?;
        f.verify(&bytes).map_err(|m| Error::corrupt(&p, format!("{m}; {}", self.damage_hint(f))))?;
        Ok(bytes)
    }

    /// What to do about a damaged committed file.
    pub fn damage_hint(&self, f: &CommitFile) -> String {
        let lake = self.root.display();
        if f.is_parquet() {
            format!("`magma lake check --lake {lake} --repair` rebuilds it from the run's MCAP log")
        } else {
            format!(
                "the log is the source of truth and cannot be rebuilt; `magma lake check --lake {lake}` lists the damage"
            )
        }
    }

    /// Takes the writer lock of `run` (creating the run's folder), or
    /// refuses in one line naming the process that holds it (a whole-run
    /// writer, or the shards writing it). `what` is the command, recorded
    /// for that message.
    pub fn lock_writer(&self, run: &str, what: &str) -> Result<WriterLock> {
        check_name("run", run)?;
        let dir = self.run_dir(run);
        fs::create_dir_all(&dir).at(&dir)?;
        let Some(lock) = try_lock(&self.lock_path(run), what)? else {
            return Err(Error::Usage(format!(
                "run {run:?} is being written by {}; one writer per run: wait for it to finish or stop it",
                self.writers_waiting(run)
            )));
        };
        self.refuse_dropping(run)?;
        Ok(lock)
    }

    /// Takes the writer lock of shard `shard` of `run` (creating the run's
    /// folder): the run's lock shared, then the shard's exclusively. Refuses
    /// in one line, naming the process, while a whole-run writer holds the
    /// run or another process the shard.
    pub fn lock_shard(&self, run: &str, shard: Shard, what: &str) -> Result<WriterLock> {
        check_name("run", run)?;
        let dir = self.run_dir(run);
        fs::create_dir_all(&dir).at(&dir)?;
        let path = self.lock_path(run);
        let run_lock =
            fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).at(&path)?;
        match run_lock.try_lock_shared() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Err(Error::Usage(format!(
                    "run {run:?} is being written by {}, which holds the whole run; shard {shard} waits for it to \
                     finish",
                    self.writers_waiting(run)
                )));
            }
            Err(fs::TryLockError::Error(e)) => return Err(Error::Io { path, err: e }),
        }
        self.refuse_dropping(run)?;
        let shard_path = self.shard_lock_path(run, shard.index);
        fs::create_dir_all(self.run_dir(run).join(SHARD_LOCKS)).at(&dir)?;
        let Some(mut lock) = try_lock(&shard_path, what)? else {
            let who = (0..50)
                .find_map(|i| {
                    if i > 0 {
                        std::thread::sleep(std::time::Duration::from_millis(10));
                    }
                    Holder::parse_file(&shard_path)
                })
                .map_or("another process".to_string(), |h| h.describe());
            return Err(Error::Usage(format!(
                "shard {shard} of run {run:?} is being written by {who}; one writer per shard: wait for it to finish \
                 or stop it"
            )));
        };
        lock.shard = Some((shard, run_lock));
        Ok(lock)
    }

    fn refuse_dropping(&self, run: &str) -> Result<()> {
        if self.drop_dir(run).exists() {
            return Err(Error::Usage(format!(
                "run {run:?} was being dropped when that stopped; `magma lake drop-run --lake {} --run {run}` finishes it",
                self.root.display()
            )));
        }
        Ok(())
    }

    /// The process named in `run`'s lock file, if any (the holder when it
    /// is alive; a writer that died leaves its pid until the next one).
    pub fn holder(&self, run: &str) -> Option<Holder> {
        Holder::parse_file(&self.lock_path(run))
    }

    /// The processes named in `run`'s shard lock files, by shard index.
    pub fn shard_holders(&self, run: &str) -> Vec<(u32, Holder)> {
        let Ok(entries) = fs::read_dir(self.run_dir(run).join(SHARD_LOCKS)) else { return Vec::new() };
        let mut out: Vec<(u32, Holder)> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let index = name.strip_suffix(".lock")?.parse().ok()?;
                Some((index, Holder::parse_file(&e.path())?))
            })
            .collect();
        out.sort_by_key(|(i, _)| *i);
        out
    }

    /// The live writers of `run`, told from their lock files without
    /// touching the locks (a reader probing one could make a starting
    /// writer fail): the whole-run writer (`None`) or its shards
    /// (`Some(index)`), by index.
    pub fn live_writers(&self, run: &str) -> Vec<(Option<u32>, Holder)> {
        let mut out: Vec<(Option<u32>, Holder)> = self.active_run_writer(run).map(|h| (None, h)).into_iter().collect();
        out.extend(self.shard_holders(run).into_iter().filter(|(_, h)| h.alive()).map(|(i, h)| (Some(i), h)));
        out
    }

    /// A live writer of `run` (the whole run's or a shard's).
    pub fn active_writer(&self, run: &str) -> Option<Holder> {
        self.live_writers(run).into_iter().next().map(|(_, h)| h)
    }

    fn active_run_writer(&self, run: &str) -> Option<Holder> {
        self.holder(run).filter(Holder::alive)
    }

    /// Who holds `run`'s lock, for a refusal: the holder, given a moment
    /// to write its pid after taking the lock, or the live shards.
    fn writers_waiting(&self, run: &str) -> String {
        for _ in 0..50 {
            if let Some(h) = self.active_run_writer(run) {
                return h.describe();
            }
            let shards: Vec<String> = self
                .shard_holders(run)
                .into_iter()
                .filter(|(_, h)| h.alive())
                .map(|(i, h)| format!("shard {i}: {}", h.describe()))
                .collect();
            if !shards.is_empty() {
                return format!("{} shard(s) ({})", shards.len(), shards.join(", "));
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        // A holder this host cannot see alive (another host's), or none.
        self.holder(run).map_or("another process".to_string(), |h| h.describe())
    }

    /// The table folders of `run`.
    fn table_dirs(&self, run: &str) -> Vec<PathBuf> {
        EventKind::ALL.iter().map(|k| self.table_dir(k.table(), run)).collect()
    }

    /// Removes everything of `run` that no commit names and `lock` covers:
    /// staging, temporary files and files renamed into place by a batch
    /// killed before its commit record. Under the run's writer lock, all of
    /// it; under a shard's, only what belongs to the shard's batches (the
    /// other shards are writing theirs), and no temporary file of the run's
    /// own records (`lake check --repair` removes those). Returns the
    /// removed files.
    pub fn sweep(&self, run: &str, lock: &WriterLock) -> Result<Vec<PathBuf>> {
        let committed: BTreeSet<String> =
            self.commits(run)?.iter().flat_map(|c| c.files.iter().map(|f| f.path.clone())).collect();
        let mut removed = Vec::new();
        let staging = self.staging_root(run);
        if staging.exists() && lock.shard().is_none() {
            removed.extend(files_under(&staging)?);
            fs::remove_dir_all(&staging).at(&staging)?;
        } else if staging.exists() {
            for e in fs::read_dir(&staging).at(&staging)? {
                let p = e.at(&staging)?.path();
                if p.is_dir() && p.file_name().is_some_and(|n| lock.covers(&n.to_string_lossy())) {
                    removed.extend(files_under(&p)?);
                    fs::remove_dir_all(&p).at(&p)?;
                }
            }
        }
        // Temporary files of the run's own records (run.json, eval.json).
        for e in fs::read_dir(self.run_dir(run)).at(&self.run_dir(run))? {
            let p = e.at(&self.run_dir(run))?.path();
            if lock.shard().is_none()
                && p.is_file()
                && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with(TMP_PREFIX))
            {
                fs::remove_file(&p).at(&p)?;
                removed.push(p);
            }
        }
        let mut dirs = vec![self.log_dir(run), self.commits_dir(run)];
        dirs.extend(self.table_dirs(run));
        for d in dirs {
            if !d.exists() {
                continue;
            }
            let is_commit_dir = d == self.commits_dir(run);
            for p in files_under(&d)? {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let keep = if is_commit_dir {
                    !name.starts_with(TMP_PREFIX) && p.parent() == Some(d.as_path())
                } else {
                    committed.contains(&self.rel(&p))
                };
                let ours = lock.shard().is_none() || batch_of_file(&name).is_some_and(|b| lock.covers(b));
                if !keep && ours {
                    fs::remove_file(&p).at(&p)?;
                    removed.push(p);
                }
            }
        }
        removed.sort();
        Ok(removed)
    }

    /// Removes `run` and every file of it. The run leaves every reader's
    /// view at once (its folder is renamed to a dot name, which no reader
    /// lists), then its table files are deleted; a drop that is stopped
    /// half way is finished by the next one (or `lake check --repair`),
    /// and no writer starts on the name meanwhile. Refused while a writer
    /// holds the run's lock. A query that took its snapshot before the
    /// rename and reads a file after its deletion fails with the
    /// missing-file error.
    pub fn drop_run(&self, run: &str) -> Result<Dropped> {
        check_name("run", run)?;
        let mut out = Dropped::default();
        let marker = self.drop_dir(run);
        if marker.exists() {
            if self.has_run(run) {
                return Err(Error::Usage(format!(
                    "run {run:?} exists beside an unfinished drop of an earlier run of that name ({}); remove one by hand",
                    marker.display()
                )));
            }
            self.finish_drop(run, None, &mut out)?;
            out.finished_earlier = true;
            return Ok(out);
        }
        self.require_run(run)?;
        let lock = self.lock_writer(run, "lake drop-run")?;
        out.batches = self.commits(run)?.len();
        // The lock file moves with the folder: the lock stays held.
        fs::rename(self.run_dir(run), &marker).at(&marker)?;
        sync_dir(&self.root.join("runs"))?;
        self.finish_drop(run, Some(lock), &mut out).map(|()| out)
    }

    /// Deletes the table files of a run whose folder is already renamed to
    /// its drop name, then that folder. `lock` is the run's writer lock if
    /// the caller holds it.
    fn finish_drop(&self, run: &str, lock: Option<WriterLock>, out: &mut Dropped) -> Result<()> {
        let marker = self.drop_dir(run);
        let _lock = match lock {
            Some(l) => l,
            None => try_lock(&marker.join(LOCK_FILE), "lake drop-run")?
                .ok_or_else(|| Error::Usage(format!("run {run:?} is being dropped by another process; wait for it")))?,
        };
        for d in self.table_dirs(run) {
            if d.exists() {
                out.files += files_under(&d)?.len();
                fs::remove_dir_all(&d).at(&d)?;
            }
        }
        out.files += files_under(&marker.join("log"))?.len();
        fs::remove_dir_all(&marker).at(&marker)?;
        sync_dir(&self.root.join("runs"))
    }
}

/// Takes the lock on `path` (creating the file) and records this process
/// in it, or `None` if another open file holds it.
fn try_lock(path: &Path, what: &str) -> Result<Option<WriterLock>> {
    let mut file = fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path).at(path)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => return Ok(None),
        Err(fs::TryLockError::Error(e)) => return Err(Error::Io { path: path.to_path_buf(), err: e }),
    }
    file.set_len(0).at(path)?;
    file.rewind().at(path)?;
    file.write_all(format!("{} {what}\n", std::process::id()).as_bytes()).at(path)?;
    Ok(Some(WriterLock { file, path: path.to_path_buf(), shard: None }))
}

/// Every file under `dir` (recursively), sorted; none if it does not exist.
pub fn files_under(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if !dir.exists() {
        return Ok(out);
    }
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).at(&d)? {
            let e = e.at(&d)?;
            let p = e.path();
            if e.file_type().at(&p)?.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_cut_a_file_at_its_bounds_and_verify_names_the_bad_range() {
        let check = |len: usize, bounds: &[u64], ends: &[u64]| {
            let bytes: Vec<u8> = (0..len).map(|i| i as u8).collect();
            let segs = segments_of(&bytes, bounds.iter().copied());
            assert_eq!(segs.iter().map(|s| s.0).collect::<Vec<_>>(), ends, "{bounds:?}");
            let f = CommitFile {
                path: "tables/nodes/run=r/b.parquet".into(),
                records: 1,
                bytes: len as u64,
                blake3: digest(&bytes),
                segments: segs,
            };
            assert_eq!(f.verify(&bytes), Ok(()));
            f
        };
        check(10, &[], &[10]);
        // Out-of-range, zero and repeated bounds are dropped.
        check(10, &[0, 4, 4, 10, 12, 7], &[4, 7, 10]);
        let f = check(100, &[4, 40, 60], &[4, 40, 60, 100]);
        assert_eq!(f.ranges().map(|(a, b, _)| (a, b)).collect::<Vec<_>>(), [(0, 4), (4, 40), (40, 60), (60, 100)]);
        let mut bad: Vec<u8> = (0..100).map(|i| i as u8).collect();
        bad[45] ^= 1;
        assert_eq!(f.verify(&bad), Err("contents differ from the blake3 its commit recorded (bytes 40..60)".into()));
        assert_eq!(f.verify(&bad[..99]), Err("99 bytes where its commit recorded 100".into()));
        assert_eq!(f.table(), Some(EventKind::Node));
    }

    #[test]
    fn paths_resolve_symlinks_and_dot_dots_before_the_lake_decides() {
        let dir = std::env::temp_dir().join(format!("magma-resolve-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("lake/tables")).unwrap();
        fs::create_dir_all(dir.join("elsewhere")).unwrap();
        std::os::unix::fs::symlink(dir.join("lake/tables"), dir.join("link")).unwrap();
        let root = fs::canonicalize(&dir).unwrap();
        let check = |p: &str, want: &str| assert_eq!(resolve_path(&dir.join(p)), root.join(want), "{p}");
        check("lake/tables/new/x.csv", "lake/tables/new/x.csv");
        check("elsewhere/../lake/x", "lake/x");
        check("link/nodes/y", "lake/tables/nodes/y");
        check("link/../z", "lake/z");
        // Past a name that does not exist, `..` is lexical.
        assert_eq!(resolve_path(&dir.join("new/../../x")), root.parent().unwrap().join("x"));
        let lake = Lake { root: dir.join("lake") };
        assert!(lake.contains(&dir.join("link/a")));
        assert!(lake.contains(&dir.join("elsewhere/../lake")));
        assert!(!lake.contains(&dir.join("elsewhere/lake")));
        assert!(!lake.contains(&dir.join("lakeside")));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_lock_file_names_its_holder() {
        let check = |text: &str, want: Option<(u32, &str)>| {
            assert_eq!(Holder::parse(text), want.map(|(pid, what)| Holder { pid, what: what.into() }), "{text:?}");
        };
        check("1234 gen --resume\n", Some((1234, "gen --resume")));
        check("77\n", Some((77, "")));
        check("", None);
        check("gen", None);
        assert!(Holder { pid: std::process::id(), what: String::new() }.alive());
    }
}
