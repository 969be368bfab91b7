//! Removing what no commit names (`sweep`, under the writer lock) and whole
//! runs (`drop_run`, resumable when interrupted).

use super::*;

/// What `Lake::drop_run` removed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Dropped {
    pub batches: usize,
    pub files: usize,
    /// A drop interrupted earlier was finished first.
    pub finished_earlier: bool,
}

impl Lake {
    /// The table folders of `run`.
    pub(super) fn table_dirs(&self, run: &str) -> Vec<PathBuf> {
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
    pub(super) fn finish_drop(&self, run: &str, lock: Option<WriterLock>, out: &mut Dropped) -> Result<()> {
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
