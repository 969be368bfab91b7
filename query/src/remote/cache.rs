//! The local copy a remote lake's log readers read: commit records and run
//! records fetched (again only when their ETag changed), the files a command
//! needs fetched and checked against their hashes, what the store no longer
//! holds pruned.

use super::*;

pub(super) fn io(path: &FsPath, e: std::io::Error) -> Error {
    Error::Io { path: path.to_path_buf(), message: e.to_string() }
}

pub(super) fn read(path: &FsPath) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| io(path, e))
}

/// Writes `bytes` to `path` (atomically) unless it holds them already.
pub(super) fn write_if_changed(path: &FsPath, bytes: &[u8]) -> Result<()> {
    if std::fs::read(path).is_ok_and(|b| b == bytes) {
        return Ok(());
    }
    Ok(write_atomic(path, bytes)?)
}

/// Whether the cached copy of a committed file is there and matches its
/// record.
pub(super) fn cached_ok(lake: &Lake, f: &CommitFile) -> bool {
    let p = lake.abs(&f.path);
    std::fs::metadata(&p).is_ok_and(|m| m.len() == f.bytes) && std::fs::read(&p).is_ok_and(|b| f.verify(&b).is_ok())
}

/// Removes the cache's records that the remote does not hold (`records`,
/// lake-relative): a run or batch gone from the remote leaves the copy.
pub(super) fn prune_records(cache: &FsPath, records: &[&str]) -> Result<()> {
    let runs = cache.join("runs");
    let Ok(entries) = std::fs::read_dir(&runs) else { return Ok(()) };
    let keep: std::collections::BTreeSet<&str> = records.iter().copied().collect();
    for run in entries {
        let run = run.map_err(|e| io(&runs, e))?.path();
        let name = run.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let mut candidates: Vec<PathBuf> = RUN_RECORDS.iter().map(|r| run.join(r)).collect();
        if let Ok(commits) = std::fs::read_dir(run.join("commits")) {
            candidates.extend(commits.filter_map(|e| e.ok()).map(|e| e.path()));
        }
        for p in candidates {
            let Some(file) = p.file_name().map(|n| n.to_string_lossy().into_owned()) else { continue };
            let rel = match p.parent().and_then(|d| d.file_name()).map(|d| d.to_string_lossy().into_owned()) {
                Some(d) if d == "commits" => format!("runs/{name}/commits/{file}"),
                _ => format!("runs/{name}/{file}"),
            };
            if p.is_file() && !keep.contains(rel.as_str()) {
                std::fs::remove_file(&p).map_err(|e| io(&p, e))?;
            }
        }
    }
    Ok(())
}

/// Removes the copy's data files that no commit record names (a fetch
/// killed midway, a batch gone from the remote), so the copy holds what a
/// lake would and `lake check` finds nothing stray.
pub(super) fn prune_data(lake: &Lake, committed: &std::collections::BTreeSet<&str>) -> Result<()> {
    fn walk(dir: &FsPath, out: &mut Vec<PathBuf>) -> Result<()> {
        let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
        for e in entries {
            let p = e.map_err(|e| io(dir, e))?.path();
            if p.is_dir() {
                walk(&p, out)?;
            } else {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(&lake.tables_root(), &mut files)?;
    if let Ok(runs) = std::fs::read_dir(lake.root().join("runs")) {
        for run in runs.filter_map(|e| e.ok()) {
            walk(&run.path().join("log"), &mut files)?;
        }
    }
    for p in files {
        if !committed.contains(lake.rel(&p).as_str()) {
            std::fs::remove_file(&p).map_err(|e| io(&p, e))?;
        }
    }
    Ok(())
}

/// The cache folder of a remote lake: `$MAGMA_LAKE_CACHE`, else
/// `$XDG_CACHE_HOME/magma-lake/lakes`, else `~/.cache/magma-lake/lakes`;
/// then the endpoint (`aws` for AWS itself), the bucket and the prefix, so
/// the folder's name is the prefix's last part (the report names the lake
/// after it).
pub fn cache_dir(url: &S3Url) -> PathBuf {
    let root = match std::env::var_os("MAGMA_LAKE_CACHE") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => {
            let base = match std::env::var_os("XDG_CACHE_HOME") {
                Some(d) if !d.is_empty() => PathBuf::from(d),
                _ => PathBuf::from(std::env::var_os("HOME").unwrap_or_else(|| "/tmp".into())).join(".cache"),
            };
            base.join("magma-lake").join("lakes")
        }
    };
    let endpoint = std::env::var("AWS_ENDPOINT_URL")
        .or_else(|_| std::env::var("AWS_ENDPOINT"))
        .map(|e| e.split("://").last().unwrap_or(&e).trim_end_matches('/').replace(['/', ':'], "_"))
        .unwrap_or_else(|_| "aws".to_string());
    let mut dir = root.join(endpoint).join(&url.bucket);
    for part in url.prefix.split('/').filter(|p| !p.is_empty()) {
        dir.push(part);
    }
    dir
}

impl Remote {
    /// Copies the remote's records into `cache` (created) and fetches the
    /// committed files `need` asks for, each checked against its commit
    /// record; returns the local lake. Nothing is written before the
    /// remote answered with its manifest. The cache is this program's: its
    /// records are made equal to the remote's (records the remote no longer
    /// has are removed), a data file is fetched again when it no longer
    /// matches its record, and a file lock keeps two commands from updating
    /// one cache at once.
    pub fn mirror(&self, cache: &FsPath, need: Need<'_>) -> Result<Lake> {
        self.runtime.block_on(self.mirror_async(cache, need))
    }

    pub(super) async fn mirror_async(&self, cache: &FsPath, need: Need<'_>) -> Result<Lake> {
        let manifest = self.manifest().await?;
        let listed = self.list("runs").await?;
        std::fs::create_dir_all(cache).map_err(|e| io(cache, e))?;
        // Beside the copy, not in it: `lake check` calls anything else in a
        // lake's folder stray.
        let name = cache.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let lock_path = cache.with_file_name(format!(".{name}.magma-copy.lock"));
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| io(&lock_path, e))?;
        lock.lock().map_err(|e| io(&lock_path, e))?;
        write_if_changed(&cache.join(LAKE_FILE), &manifest)?;
        // The records: each run's, and its commit records.
        let mut records: Vec<&str> = Vec::new();
        for rel in listed.keys() {
            let parts: Vec<&str> = rel.split('/').collect();
            let record = match parts.as_slice() {
                ["runs", _, name] => RUN_RECORDS.contains(name),
                ["runs", _, "commits", name] => name.ends_with(".json") && !name.starts_with('.'),
                _ => false,
            };
            if record {
                records.push(rel);
            }
        }
        // A record whose object has the ETag it had when it was copied, and
        // whose copy has its size, is not fetched again: one listing, not a
        // request per batch, for a lake that did not change.
        let tags_path = cache.with_file_name(format!(".{name}.magma-copy-etags.json"));
        let known: BTreeMap<String, String> =
            std::fs::read(&tags_path).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        let unchanged = |rel: &str| {
            let m = &listed[rel];
            m.e_tag.as_ref().is_some_and(|t| known.get(rel) == Some(t))
                && std::fs::metadata(cache.join(rel)).is_ok_and(|md| md.len() == m.size)
        };
        let stale_records: Vec<&str> = records.iter().copied().filter(|rel| !unchanged(rel)).collect();
        let fetched: Vec<(&str, Option<Bytes>)> = futures::stream::iter(stale_records)
            .map(|rel| async move { self.get(rel).await.map(|b| (rel, b)) })
            .buffered(PARALLEL)
            .try_collect()
            .await?;
        for (rel, bytes) in &fetched {
            // Listed, then gone: not part of the remote any more.
            let Some(bytes) = bytes else { continue };
            write_if_changed(&cache.join(rel), bytes)?;
        }
        prune_records(cache, &records)?;
        let tags: BTreeMap<&str, &str> =
            records.iter().filter_map(|rel| Some((*rel, listed[*rel].e_tag.as_deref()?))).collect();
        let tags_json = serde_json::to_vec(&tags).map_err(|e| Error::Internal(format!("ETags: {e}")))?;
        write_if_changed(&tags_path, &tags_json)?;
        let lake = Lake::open(cache)?;
        let snapshot = lake.snapshot()?;
        let committed: std::collections::BTreeSet<&str> = snapshot.files().map(|(_, _, f)| f.path.as_str()).collect();
        prune_data(&lake, &committed)?;
        let wanted: Vec<&CommitFile> =
            snapshot.files().filter(|(run, _, f)| need.wants(run, f)).map(|(_, _, f)| f).collect();
        let stale: Vec<&CommitFile> = wanted.into_iter().filter(|f| !cached_ok(&lake, f)).collect();
        let copy = &lake;
        futures::stream::iter(stale)
            .map(|f| async move {
                let bytes = self
                    .get(&f.path)
                    .await?
                    .ok_or_else(|| Error::corrupt(remote_path(&self.url, &f.path), "a committed file is missing"))?;
                f.verify(&bytes).map_err(|m| Error::corrupt(remote_path(&self.url, &f.path), m))?;
                write_atomic(&copy.abs(&f.path), &bytes)?;
                Ok::<(), Error>(())
            })
            .buffer_unordered(PARALLEL)
            .try_collect::<Vec<()>>()
            .await?;
        drop(lock);
        Ok(lake)
    }
}
