//! `magma lake push`: a lake's committed batches uploaded idempotently (a
//! file already there with the same blake3 is skipped), each batch's files
//! before its commit record, so a reader never sees a half-pushed batch.

use super::*;

/// What a push did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Pushed {
    pub runs: usize,
    /// Committed batches of the local lake, and how many of them the
    /// remote already had whole.
    pub batches: usize,
    pub batches_present: usize,
    /// Files uploaded (data files, records) and their bytes; files found
    /// already there.
    pub uploaded: usize,
    pub bytes: u64,
    pub skipped: usize,
}

impl Remote {
    /// The blake3 `push` stored with the object at `rel`, if any.
    pub(super) async fn stored_hash(&self, rel: &str) -> Result<Option<String>> {
        let opts = GetOptions { head: true, ..GetOptions::default() };
        match self.store.get_opts(&self.url.key(rel), opts).await {
            Ok(r) => Ok(r.attributes.get(&Attribute::Metadata(HASH_KEY.into())).map(|v| v.to_string())),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(self.failed(&format!("reading {rel}"), e)),
        }
    }

    pub(super) async fn put(&self, rel: &str, bytes: Vec<u8>, hash: &str) -> Result<()> {
        let attributes: Attributes = [(Attribute::Metadata(HASH_KEY.into()), hash.to_string())].into_iter().collect();
        let opts = PutOptions { attributes, ..PutOptions::default() };
        self.store
            .put_opts(&self.url.key(rel), PutPayload::from(bytes), opts)
            .await
            .map(|_| ())
            .map_err(|e| self.failed(&format!("writing {rel}"), e))
    }

    /// Uploads `bytes` to `rel` unless the object there has their size and
    /// blake3: whether it was sent.
    pub(super) async fn put_unless_equal(
        &self,
        rel: &str,
        bytes: Vec<u8>,
        present: Option<&ObjectMeta>,
    ) -> Result<bool> {
        let hash = magma_lake::lake::digest(&bytes);
        if present.is_some_and(|m| m.size == bytes.len() as u64)
            && self.stored_hash(rel).await?.as_deref() == Some(hash.as_str())
        {
            return Ok(false);
        }
        self.put(rel, bytes, &hash).await?;
        Ok(true)
    }

    /// Uploads every committed batch of `lake` (see the module's docs).
    /// `progress` is told each batch as it is done.
    pub fn push(&self, lake: &Lake, progress: &dyn Fn(&str, &str, bool)) -> Result<Pushed> {
        self.runtime.block_on(self.push_async(lake, progress))
    }

    pub(super) async fn push_async(&self, lake: &Lake, progress: &dyn Fn(&str, &str, bool)) -> Result<Pushed> {
        // Everything read and checked locally before anything is sent.
        let snapshot = lake.snapshot()?;
        let local_manifest = read(&lake.root().join(LAKE_FILE))?;
        let mut out = Pushed::default();
        match self.get(LAKE_FILE).await? {
            Some(remote) if remote == local_manifest => {}
            Some(_) => {
                self.manifest().await?;
                return Err(Error::Usage(format!(
                    "{} holds a lake of another manifest than {}; push to another prefix",
                    self.url,
                    lake.root().join(LAKE_FILE).display()
                )));
            }
            None => {
                let there = self.list("").await?;
                if let Some(k) = there.keys().next() {
                    return Err(Error::Usage(format!(
                        "{} holds objects but no {LAKE_FILE} ({k}, ...): it is not a lake; push to an empty prefix",
                        self.url
                    )));
                }
                let hash = magma_lake::lake::digest(&local_manifest);
                self.put(LAKE_FILE, local_manifest, &hash).await?;
                out.uploaded += 1;
            }
        }
        let listed = self.list("runs").await?;
        for (run, commits) in &snapshot.runs {
            out.runs += 1;
            for name in RUN_RECORDS {
                let p = lake.run_dir(run).join(name);
                if !p.exists() {
                    continue;
                }
                let rel = lake.rel(&p);
                if self.put_unless_equal(&rel, read(&p)?, listed.get(&rel)).await? {
                    out.uploaded += 1;
                } else {
                    out.skipped += 1;
                }
            }
            for commit in commits {
                out.batches += 1;
                let record_rel = lake.rel(&lake.commits_dir(run).join(format!("{}.json", commit.batch)));
                let record = read(&lake.abs(&record_rel))?;
                if listed.get(&record_rel).is_some_and(|m| m.size == record.len() as u64)
                    && self.get(&record_rel).await?.is_some_and(|b| b == record)
                {
                    // Its record is the last thing a push sends of a batch:
                    // the batch is there whole.
                    out.batches_present += 1;
                    progress(run, &commit.batch, false);
                    continue;
                }
                let sent = self.push_files(lake, commit, &listed).await?;
                for (uploaded, bytes) in sent {
                    if uploaded {
                        out.uploaded += 1;
                        out.bytes += bytes;
                    } else {
                        out.skipped += 1;
                    }
                }
                // Last: the record that makes the batch exist.
                let hash = magma_lake::lake::digest(&record);
                out.bytes += record.len() as u64;
                self.put(&record_rel, record, &hash).await?;
                out.uploaded += 1;
                progress(run, &commit.batch, true);
            }
        }
        Ok(out)
    }

    /// A batch's data files, each read and checked against its record
    /// before it is sent: (sent, bytes) per file.
    pub(super) async fn push_files(
        &self,
        lake: &Lake,
        commit: &Commit,
        listed: &BTreeMap<String, ObjectMeta>,
    ) -> Result<Vec<(bool, u64)>> {
        futures::stream::iter(&commit.files)
            .map(|f| async move {
                let bytes = lake.read_verified(f)?;
                let sent = self.put_unless_equal(&f.path, bytes, listed.get(&f.path)).await?;
                Ok::<(bool, u64), Error>((sent, f.bytes))
            })
            .buffer_unordered(PARALLEL)
            .try_collect()
            .await
    }
}
