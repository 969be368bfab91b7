//! One writer per run: the run's `writer.lock` and a shard's `shards/K.lock`
//! (OS locks the kernel drops with the process), the holder a lock file
//! names, and who is writing a run now.

use super::*;

/// The process that holds (or last held) a run's writer lock, from the
/// lock file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Holder {
    pub pid: u32,
    /// The command it runs (`gen`, `lake rebuild`, ...).
    pub what: String,
}

impl Holder {
    pub(super) fn parse(text: &str) -> Option<Holder> {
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

/// Takes the lock on `path` (creating the file) and records this process
/// in it, or `None` if another open file holds it.
pub(super) fn try_lock(path: &Path, what: &str) -> Result<Option<WriterLock>> {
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

impl Lake {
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

    pub(super) fn refuse_dropping(&self, run: &str) -> Result<()> {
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

    pub(super) fn active_run_writer(&self, run: &str) -> Option<Holder> {
        self.holder(run).filter(Holder::alive)
    }

    /// Who holds `run`'s lock, for a refusal: the holder, given a moment
    /// to write its pid after taking the lock, or the live shards.
    pub(super) fn writers_waiting(&self, run: &str) -> String {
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
}
