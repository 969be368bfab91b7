//! The lake's layout on disk and its commit protocol.
//!
//! ```text
//! LAKE/lake.json                        format versions
//! LAKE/runs/RUN/run.json                config, seeds, versions
//! LAKE/runs/RUN/log/BATCH.mcap          the events (source of truth)
//! LAKE/runs/RUN/commits/BATCH.json      commit records
//! LAKE/tables/TABLE/run=RUN/BATCH.parquet
//! ```
//!
//! A batch's files are written under a `.tmp-` name, synced, and renamed into
//! place; the batch becomes visible when its commit record is renamed into
//! `commits/`. Anything without a commit record is garbage from a killed run
//! and is removed by `Lake::sweep` before a resume.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use magma_schemas::FORMAT_VERSION;
use magma_schemas::events::EVENTS_VERSION;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, IoContext, Result};

pub const LAKE_FILE: &str = "lake.json";
pub const TMP_PREFIX: &str = ".tmp-";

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

/// One file a commit makes visible.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CommitFile {
    /// Path relative to the lake root.
    pub path: String,
    /// Messages (MCAP) or rows (Parquet).
    pub records: u64,
    pub bytes: u64,
    pub blake3: String,
}

/// The record that makes a batch visible.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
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

/// Writes `bytes` to `path` through a synced temporary file and a rename.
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
    Ok(())
}

pub fn file_digest(path: &Path) -> Result<(u64, String)> {
    let bytes = fs::read(path).at(path)?;
    Ok((bytes.len() as u64, blake3::hash(&bytes).to_hex().to_string()))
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

impl Lake {
    /// Opens the lake at `root`, creating it if it does not exist.
    pub fn create_or_open(root: &Path) -> Result<Lake> {
        let manifest = root.join(LAKE_FILE);
        if !manifest.exists() {
            if root.exists() && fs::read_dir(root).at(root)?.next().is_some() {
                return Err(Error::Usage(format!(
                    "{} exists, is not empty and is not a lake (no {LAKE_FILE})",
                    root.display()
                )));
            }
            fs::create_dir_all(root).at(root)?;
            let text = serde_json::to_vec_pretty(&LakeManifest::current()).expect("manifest");
            write_atomic(&manifest, &text)?;
        }
        Lake::open(root)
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

    pub fn run_dir(&self, run: &str) -> PathBuf {
        self.root.join("runs").join(run)
    }

    pub fn log_dir(&self, run: &str) -> PathBuf {
        self.run_dir(run).join("log")
    }

    pub fn commits_dir(&self, run: &str) -> PathBuf {
        self.run_dir(run).join("commits")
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

    /// Runs in the lake, sorted.
    pub fn runs(&self) -> Result<Vec<String>> {
        let dir = self.root.join("runs");
        if !dir.exists() {
            return Ok(Vec::new());
        }
        let mut out = Vec::new();
        for e in fs::read_dir(&dir).at(&dir)? {
            let e = e.at(&dir)?;
            if e.path().join("run.json").exists() {
                out.push(e.file_name().to_string_lossy().into_owned());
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
                Ok(c)
            })
            .collect()
    }

    pub fn commit(&self, run: &str, commit: &Commit) -> Result<()> {
        let path = self.commits_dir(run).join(format!("{}.json", commit.batch));
        write_atomic(&path, &serde_json::to_vec_pretty(commit).expect("commit"))
    }

    /// Removes everything of `run` that no commit names: temporary files and
    /// files renamed into place by a batch killed before its commit record.
    /// Returns the removed paths.
    pub fn sweep(&self, run: &str) -> Result<Vec<PathBuf>> {
        let committed: std::collections::BTreeSet<String> =
            self.commits(run)?.iter().flat_map(|c| c.files.iter().map(|f| f.path.clone())).collect();
        let mut dirs = vec![self.log_dir(run), self.commits_dir(run)];
        for k in magma_schemas::events::EventKind::ALL {
            dirs.push(self.table_dir(k.table(), run));
        }
        let mut removed = Vec::new();
        for d in dirs {
            if !d.exists() {
                continue;
            }
            for e in fs::read_dir(&d).at(&d)? {
                let p = e.at(&d)?.path();
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let is_commit_dir = d == self.commits_dir(run);
                let keep =
                    if is_commit_dir { !name.starts_with(TMP_PREFIX) } else { committed.contains(&self.rel(&p)) };
                if !keep {
                    fs::remove_file(&p).at(&p)?;
                    removed.push(p);
                }
            }
        }
        removed.sort();
        Ok(removed)
    }
}
