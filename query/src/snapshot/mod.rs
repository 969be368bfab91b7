//! The lake's committed snapshot as the object store behind a session's
//! `file://` URLs. Inside the lake's folder, a listing yields exactly the
//! Parquet files that commit records named when the session opened (with
//! the size and time each had then), so a batch in progress, or one left by
//! a kill, is never read, and a batch committed later is not seen; every
//! byte read from a committed file is checked against the hashes its commit
//! recorded, a segment (a column chunk, or the footer with the page
//! indexes) at a time, each once per session; and nothing is written,
//! copied, renamed or deleted. Outside the lake it is the local file
//! system. For a lake on object storage (`remote/`) the listing is the
//! same, of the local copy's paths, and the bytes are read from the remote
//! store under the same checks.

use std::collections::BTreeMap;
use std::fmt;
use std::ops::Range;
use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use async_trait::async_trait;
use bytes::Bytes;
use datafusion::object_store::local::LocalFileSystem;
use datafusion::object_store::path::Path;
use datafusion::object_store::{
    Attributes, CopyOptions, GetOptions, GetResult, GetResultPayload, ListResult, MultipartUpload, ObjectMeta,
    ObjectStore, PutMultipartOptions, PutOptions, PutPayload, PutResult, RenameOptions,
};
use futures::stream::{self, BoxStream, StreamExt};
use magma_lake::lake::{CommitFile, resolve_path, segment_digest};

type StoreResult<T> = datafusion::object_store::Result<T>;

/// A committed file as the session sees it.
struct Entry {
    meta: ObjectMeta,
    /// The file on disk (or its remote URL), for messages.
    fs_path: PathBuf,
    /// Where its bytes are read in the data store (the local path, or the
    /// remote key).
    source: Path,
    /// (start, end, hash) covering the file; one segment checked against
    /// the whole file's hash when the record has none.
    segments: Vec<(u64, u64, String)>,
    whole: Option<String>,
    verified: Vec<AtomicBool>,
}

impl Entry {
    /// The segments overlapping `r`, as an index range.
    fn overlapping(&self, r: &Range<u64>) -> Range<usize> {
        let first = self.segments.partition_point(|s| s.1 <= r.start);
        let last = self.segments.partition_point(|s| s.0 < r.end);
        first..last.max(first)
    }

    fn check(&self, i: usize, bytes: &[u8]) -> Result<(), magma_lake::Error> {
        let (start, end, want) = &self.segments[i];
        let ok = match &self.whole {
            Some(h) => magma_lake::lake::digest(bytes) == *h,
            None => segment_digest(bytes) == *want,
        };
        if ok {
            self.verified[i].store(true, Ordering::Relaxed);
            Ok(())
        } else {
            Err(magma_lake::Error::corrupt(
                &self.fs_path,
                format!(
                    "bytes {start}..{end} differ from the hash its commit recorded (damaged since it was committed); \
                     `magma lake check --repair` rebuilds it from the run's log"
                ),
            ))
        }
    }
}

pub struct SnapshotStore {
    inner: Arc<LocalFileSystem>,
    /// Where committed files are read: the local file system, or a remote
    /// lake's store.
    data: Arc<dyn ObjectStore>,
    /// The lake's folder, resolved, as a file-system path and as the
    /// store's path.
    root: PathBuf,
    root_path: Path,
    files: BTreeMap<Path, Entry>,
    /// A remote lake's segments already read, kept for the session (there
    /// is no page cache between the session and a remote store, and `magma
    /// metrics` runs several queries over the same column chunks).
    kept: Option<Kept>,
}

/// Checked segments of remote files by (file, segment), up to a budget:
/// the first reads fill it, nothing is evicted.
struct Kept {
    segments: std::sync::Mutex<BTreeMap<(Path, usize), Bytes>>,
    held: std::sync::atomic::AtomicUsize,
    budget: usize,
}

/// The bytes of remote segments a session keeps.
pub const REMOTE_KEPT_BYTES: usize = 512 << 20;
/// A remote file this small is read whole at once (a request costs more
/// than its unneeded columns).
pub const REMOTE_WHOLE_BYTES: u64 = 1 << 20;

impl fmt::Display for SnapshotStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "magma lake snapshot of {}", self.root.display())
    }
}

impl fmt::Debug for SnapshotStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "SnapshotStore({}, {} files)", self.root.display(), self.files.len())
    }
}

/// A store error carrying the lake layer's own error, so that its kind
/// (a refused write is the request's, a damaged file the data's) reaches
/// the command through DataFusion (`error::lake_error_in`).
fn store_error(e: magma_lake::Error) -> datafusion::object_store::Error {
    datafusion::object_store::Error::Generic { store: "magma-lake", source: Box::new(e) }
}

/// A write or delete the snapshot refuses: the request's problem.
fn generic(message: String) -> datafusion::object_store::Error {
    store_error(magma_lake::Error::Usage(message))
}

/// A committed file that is not what its commit recorded.
fn damaged(path: &FsPath, message: String) -> datafusion::object_store::Error {
    store_error(magma_lake::Error::corrupt(path, message))
}

/// That the store gave all of `span` of `e`'s file: a shorter read is a
/// file cut short since its commit.
fn whole_span(e: &Entry, bytes: &Bytes, span: &Range<u64>) -> StoreResult<()> {
    if bytes.len() as u64 == span.end - span.start {
        return Ok(());
    }
    let read = bytes.len();
    Err(damaged(
        &e.fs_path,
        format!("shorter than its commit recorded ({read} bytes read of {}..{})", span.start, span.end),
    ))
}

/// The store's path of a file-system path (absolute, resolved).
pub fn store_path(p: &FsPath) -> Result<Path, String> {
    Path::from_absolute_path(p).map_err(|e| format!("{}: {e}", p.display()))
}

impl SnapshotStore {
    /// A store over `root` (resolved) holding `files`: each committed
    /// Parquet file with its path on disk and the metadata read from disk
    /// when the session opened (already checked against the record's size).
    pub fn new(root: PathBuf, files: Vec<(PathBuf, &CommitFile, std::fs::Metadata)>) -> Result<SnapshotStore, String> {
        let entries = files
            .into_iter()
            .map(|(fs_path, f, md)| {
                let source = store_path(&fs_path)?;
                let time = md.modified().map(chrono_time).unwrap_or_default();
                Ok((fs_path, source, f, time))
            })
            .collect::<Result<Vec<_>, String>>()?;
        let local = Arc::new(LocalFileSystem::new());
        SnapshotStore::with_entries(root, entries, local)
    }

    /// A store over `root`, the local copy of a remote lake's records
    /// (`remote/`), whose committed files are read from `data` at
    /// `url`'s keys: each (path under `root`, its commit record's entry).
    pub fn remote(
        root: PathBuf,
        files: Vec<(PathBuf, &CommitFile)>,
        data: Arc<dyn ObjectStore>,
        url: &crate::remote::S3Url,
    ) -> Result<SnapshotStore, String> {
        let entries = files
            .into_iter()
            .map(|(_, f)| (crate::remote::remote_path(url, &f.path), url.key(&f.path), f, Default::default()))
            .collect();
        let mut store = SnapshotStore::with_entries(root, entries, data)?;
        store.kept = Some(Kept { segments: Default::default(), held: Default::default(), budget: REMOTE_KEPT_BYTES });
        Ok(store)
    }

    /// The store of `entries`: (path for messages, key in `data`, record
    /// entry, time). The listed location of each is its path under `root`.
    fn with_entries(
        root: PathBuf,
        entries: Vec<(PathBuf, Path, &CommitFile, chrono::DateTime<chrono::Utc>)>,
        data: Arc<dyn ObjectStore>,
    ) -> Result<SnapshotStore, String> {
        let root_path = store_path(&root)?;
        let mut map = BTreeMap::new();
        for (fs_path, source, f, last_modified) in entries {
            let location = store_path(&root.join(&f.path))?;
            let mut segments: Vec<(u64, u64, String)> = f.ranges().map(|(a, b, h)| (a, b, h.to_string())).collect();
            let whole = if segments.is_empty() {
                segments.push((0, f.bytes, String::new()));
                Some(f.blake3.clone())
            } else {
                None
            };
            let meta =
                ObjectMeta { location: location.clone(), last_modified, size: f.bytes, e_tag: None, version: None };
            let verified = segments.iter().map(|_| AtomicBool::new(false)).collect();
            map.insert(location, Entry { meta, fs_path, source, segments, whole, verified });
        }
        Ok(SnapshotStore { inner: Arc::new(LocalFileSystem::new()), data, root, root_path, files: map, kept: None })
    }

    /// Whether a store path lies in the lake's folder (lexically: what a
    /// listing or a read names).
    fn in_lake(&self, p: &Path) -> bool {
        p.prefix_matches(&self.root_path)
    }

    /// Refuses a write to `p` if it resolves (symlinks, `..`) into the lake.
    fn writable(&self, p: &Path) -> StoreResult<()> {
        let fs = resolve_path(&FsPath::new("/").join(p.as_ref()));
        if self.in_lake(p) || fs.starts_with(&self.root) {
            return Err(generic(format!(
                "{} is inside the lake {}: queries never write into the lake; write outside it",
                fs.display(),
                self.root.display()
            )));
        }
        Ok(())
    }

    /// The bytes of each of `ranges` of a committed file, every segment
    /// they touch checked: a range over segments not yet checked is read as
    /// those segments whole (once per session), the rest as asked; all in
    /// one read of the file.
    async fn read_checked(&self, e: &Entry, ranges: &[Range<u64>]) -> StoreResult<Vec<Bytes>> {
        for r in ranges {
            if r.end > e.meta.size || r.start > r.end {
                return Err(damaged(
                    &e.fs_path,
                    format!("bytes {}..{} asked of a {}-byte file", r.start, r.end, e.meta.size),
                ));
            }
        }
        if let Some(kept) = &self.kept {
            return self.read_kept(e, ranges, kept).await;
        }
        let mut fetch = Vec::with_capacity(ranges.len());
        for r in ranges {
            let segs = e.overlapping(r);
            if segs.clone().all(|i| e.verified[i].load(Ordering::Relaxed)) {
                fetch.push((r.clone(), None));
            } else {
                fetch.push((e.segments[segs.start].0..e.segments[segs.end - 1].1, Some(segs)));
            }
        }
        let spans: Vec<Range<u64>> = fetch.iter().map(|f| f.0.clone()).collect();
        let got = self.data.get_ranges(&e.source, &spans).await?;
        let mut out = Vec::with_capacity(ranges.len());
        for ((r, (span, segs)), bytes) in ranges.iter().zip(fetch).zip(got) {
            let Some(segs) = segs else {
                out.push(bytes);
                continue;
            };
            whole_span(e, &bytes, &span)?;
            for i in segs {
                if !e.verified[i].load(Ordering::Relaxed) {
                    let (a, b, _) = &e.segments[i];
                    e.check(i, &bytes[(a - span.start) as usize..(b - span.start) as usize]).map_err(store_error)?;
                }
            }
            out.push(bytes.slice((r.start - span.start) as usize..(r.end - span.start) as usize));
        }
        Ok(out)
    }

    /// `read_checked` of a remote file: whole segments, each read once per
    /// session while the budget lasts; the segments not kept yet are read
    /// in one request per contiguous run of them (which the store may
    /// coalesce further), checked, kept, and the ranges cut from them.
    async fn read_kept(&self, e: &Entry, ranges: &[Range<u64>], kept: &Kept) -> StoreResult<Vec<Bytes>> {
        // A small file is read whole at its first touch: one request where
        // its footer and column chunks would each cost one.
        let touched: std::collections::BTreeSet<usize> = if e.meta.size <= REMOTE_WHOLE_BYTES {
            (0..e.segments.len()).collect()
        } else {
            ranges.iter().flat_map(|r| e.overlapping(r)).collect()
        };
        let mut have: BTreeMap<usize, Bytes> = BTreeMap::new();
        {
            let map = kept.segments.lock().map_err(|_| generic("the segment cache is poisoned".into()))?;
            for &i in &touched {
                if let Some(b) = map.get(&(e.meta.location.clone(), i)) {
                    have.insert(i, b.clone());
                }
            }
        }
        // Runs of consecutive segments to read.
        let mut runs: Vec<Range<usize>> = Vec::new();
        for &i in touched.iter().filter(|i| !have.contains_key(i)) {
            match runs.last_mut() {
                Some(r) if r.end == i => r.end = i + 1,
                _ => runs.push(i..i + 1),
            }
        }
        let spans: Vec<Range<u64>> = runs.iter().map(|r| e.segments[r.start].0..e.segments[r.end - 1].1).collect();
        let got = if spans.is_empty() { Vec::new() } else { self.data.get_ranges(&e.source, &spans).await? };
        for ((run, span), bytes) in runs.into_iter().zip(&spans).zip(got) {
            whole_span(e, &bytes, span)?;
            for i in run {
                let (a, b, _) = &e.segments[i];
                let seg = bytes.slice((a - span.start) as usize..(b - span.start) as usize);
                e.check(i, &seg).map_err(store_error)?;
                if kept.held.fetch_add(seg.len(), Ordering::Relaxed) + seg.len() <= kept.budget {
                    let mut map = kept.segments.lock().map_err(|_| generic("the segment cache is poisoned".into()))?;
                    map.insert((e.meta.location.clone(), i), seg.clone());
                } else {
                    kept.held.fetch_sub(seg.len(), Ordering::Relaxed);
                }
                have.insert(i, seg);
            }
        }
        let mut out = Vec::with_capacity(ranges.len());
        for r in ranges {
            let segs = e.overlapping(r);
            if segs.is_empty() {
                out.push(Bytes::new());
                continue;
            }
            let piece = |i: usize| -> Bytes {
                let (a, b, _) = &e.segments[i];
                let (from, to) = (r.start.max(*a), r.end.min(*b));
                have[&i].slice((from - a) as usize..(to.max(from) - a) as usize)
            };
            if segs.len() == 1 {
                out.push(piece(segs.start));
            } else {
                let mut joined = Vec::with_capacity((r.end - r.start) as usize);
                for i in segs {
                    joined.extend_from_slice(&piece(i));
                }
                out.push(Bytes::from(joined));
            }
        }
        Ok(out)
    }

    /// The committed files under `prefix` (`None`: all).
    fn listed(&self, prefix: Option<&Path>) -> Vec<ObjectMeta> {
        self.files
            .values()
            .filter(|e| prefix.is_none_or(|p| e.meta.location.prefix_matches(p)))
            .map(|e| e.meta.clone())
            .collect()
    }
}

fn chrono_time(t: std::time::SystemTime) -> chrono::DateTime<chrono::Utc> {
    chrono::DateTime::<chrono::Utc>::from(t)
}

#[async_trait]
impl ObjectStore for SnapshotStore {
    async fn put_opts(&self, location: &Path, payload: PutPayload, opts: PutOptions) -> StoreResult<PutResult> {
        self.writable(location)?;
        self.inner.put_opts(location, payload, opts).await
    }

    async fn put_multipart_opts(
        &self,
        location: &Path,
        opts: PutMultipartOptions,
    ) -> StoreResult<Box<dyn MultipartUpload>> {
        self.writable(location)?;
        self.inner.put_multipart_opts(location, opts).await
    }

    async fn get_opts(&self, location: &Path, options: GetOptions) -> StoreResult<GetResult> {
        let Some(e) = self.files.get(location) else { return self.inner.get_opts(location, options).await };
        if options.head {
            return Ok(GetResult {
                payload: GetResultPayload::Stream(stream::empty().boxed()),
                meta: e.meta.clone(),
                range: 0..e.meta.size,
                attributes: Attributes::default(),
                extensions: Default::default(),
            });
        }
        let r = match &options.range {
            Some(r) => r.as_range(e.meta.size).map_err(|err| damaged(&e.fs_path, err.to_string()))?,
            None => 0..e.meta.size,
        };
        let bytes = self.read_checked(e, std::slice::from_ref(&r)).await?.remove(0);
        Ok(GetResult {
            payload: GetResultPayload::Stream(stream::once(async move { Ok(bytes) }).boxed()),
            meta: e.meta.clone(),
            range: r,
            attributes: Attributes::default(),
            extensions: Default::default(),
        })
    }

    async fn get_ranges(&self, location: &Path, ranges: &[Range<u64>]) -> StoreResult<Vec<Bytes>> {
        let Some(e) = self.files.get(location) else { return self.inner.get_ranges(location, ranges).await };
        self.read_checked(e, ranges).await
    }

    fn delete_stream(&self, locations: BoxStream<'static, StoreResult<Path>>) -> BoxStream<'static, StoreResult<Path>> {
        let root = self.root.clone();
        let root_path = self.root_path.clone();
        let inner = self.inner.clone();
        let checked = locations
            .map(move |l| {
                let l = l?;
                let fs = resolve_path(&FsPath::new("/").join(l.as_ref()));
                if l.prefix_matches(&root_path) || fs.starts_with(&root) {
                    return Err(generic(format!("{} is inside the lake: queries never delete from it", fs.display())));
                }
                Ok(l)
            })
            .boxed();
        inner.delete_stream(checked)
    }

    fn list(&self, prefix: Option<&Path>) -> BoxStream<'static, StoreResult<ObjectMeta>> {
        if prefix.is_some_and(|p| self.in_lake(p)) {
            return stream::iter(self.listed(prefix).into_iter().map(Ok)).boxed();
        }
        // Above or beside the lake: the file system, with the lake's folder
        // as the snapshot.
        let root = self.root_path.clone();
        let committed: Vec<Path> = self.files.keys().cloned().collect();
        self.inner
            .list(prefix)
            .filter(move |m| {
                let keep = match m {
                    Ok(m) => !m.location.prefix_matches(&root) || committed.binary_search(&m.location).is_ok(),
                    Err(_) => true,
                };
                futures::future::ready(keep)
            })
            .boxed()
    }

    async fn list_with_delimiter(&self, prefix: Option<&Path>) -> StoreResult<ListResult> {
        let Some(p) = prefix.filter(|p| self.in_lake(p)) else {
            let mut r = self.inner.list_with_delimiter(prefix).await?;
            r.objects.retain(|m| !self.in_lake(&m.location) || self.files.contains_key(&m.location));
            return Ok(r);
        };
        let depth = p.parts().count();
        let mut objects = Vec::new();
        let mut common = std::collections::BTreeSet::new();
        for m in self.listed(Some(p)) {
            let parts: Vec<_> = m.location.parts().collect();
            if parts.len() == depth + 1 {
                objects.push(m);
            } else if parts.len() > depth + 1 {
                common.insert(Path::from_iter(parts[..=depth].iter().cloned()));
            }
        }
        Ok(ListResult { common_prefixes: common.into_iter().collect(), objects, extensions: Default::default() })
    }

    async fn copy_opts(&self, from: &Path, to: &Path, options: CopyOptions) -> StoreResult<()> {
        self.writable(to)?;
        self.inner.copy_opts(from, to, options).await
    }

    async fn rename_opts(&self, from: &Path, to: &Path, options: RenameOptions) -> StoreResult<()> {
        self.writable(from)?;
        self.writable(to)?;
        self.inner.rename_opts(from, to, options).await
    }
}

/// Refuses a plan that would write into the lake's folder or define a
/// table over it: a `COPY ... TO` or a `CREATE EXTERNAL TABLE ... LOCATION`
/// whose target resolves (symlinks, `..`, relative to the working
/// directory, `file://` URLs) into `lake_root`. The store refuses the
/// writes themselves too; this says so before anything runs.
pub fn refuse_lake_targets(plan: &datafusion::logical_expr::LogicalPlan, lake_root: &FsPath) -> Result<(), String> {
    use datafusion::common::tree_node::{TreeNode, TreeNodeRecursion};
    use datafusion::logical_expr::{DdlStatement, LogicalPlan};
    let mut refused = None;
    let _ = plan.apply(|p| {
        let targets: Vec<(&str, &String)> = match p {
            LogicalPlan::Copy(c) => vec![("COPY", &c.output_url)],
            LogicalPlan::Ddl(DdlStatement::CreateExternalTable(t)) => {
                t.locations.iter().map(|l| ("CREATE EXTERNAL TABLE", l)).collect()
            }
            _ => vec![],
        };
        for (what, url) in targets {
            let Some(local) = local_path(url) else { continue };
            let resolved = resolve_path(&local);
            if resolved.starts_with(lake_root) {
                refused = Some(format!(
                    "{what} to {url} is refused: it is inside the lake {} (resolved: {}), which only `magma gen` writes; write outside it",
                    lake_root.display(),
                    resolved.display()
                ));
                return Ok(TreeNodeRecursion::Stop);
            }
        }
        Ok(TreeNodeRecursion::Continue)
    });
    refused.map_or(Ok(()), Err)
}

/// The local path a URL or path names; `None` for another scheme.
fn local_path(url: &str) -> Option<PathBuf> {
    if let Some(rest) = url.strip_prefix("file://") {
        return Some(PathBuf::from(rest));
    }
    let scheme = url.split_once("://").map(|(s, _)| s);
    match scheme {
        Some(s) if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c)) => None,
        _ => Some(PathBuf::from(url)),
    }
}

#[cfg(test)]
mod tests;
