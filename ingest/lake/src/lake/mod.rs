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

mod commit;
mod lock;
mod sweep;

pub use commit::{
    Commit, CommitFile, LOG_TABLE, ListedFile, Segment, Snapshot, digest, file_digest, segment_digest, segments_of,
};
use lock::try_lock;
pub use lock::{Holder, WriterLock};
pub use sweep::Dropped;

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
