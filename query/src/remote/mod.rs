//! The lake on S3-compatible object storage: `s3://BUCKET/PREFIX` as a
//! reading command's `--lake`, and `magma lake push`.
//!
//! The remote holds the local layout under its prefix (`lake.json`,
//! `runs/RUN/run.json`, `runs/RUN/commits/BATCH.json`, the logs, the
//! tables). A batch exists when its commit record does, as locally: `push`
//! uploads `lake.json` first, then per run its records (`run.json`,
//! `shards.json`, `eval.json`) and per committed batch, in batch order, its
//! data files and last its commit record; a file already there with the
//! same size and the blake3 `push` stored beside it (object metadata
//! `blake3`) is not sent again. A push killed midway leaves batches without
//! a commit record, which no reader sees, and the next push completes them.
//!
//! Readers (`mirror`) keep a local read-only copy of the remote's records
//! (the manifest, each run's records, every commit record) in a cache
//! folder, which is then a lake `Lake::open` reads as any other; the data
//! files a command needs are fetched into it, each checked against its
//! commit record before use and reused while it still is. SQL does not
//! fetch Parquet: `LakeSession::open_remote` serves the commit records' files
//! from the store itself through the snapshot store (`snapshot/`), which
//! checks every byte read against the records' segment hashes.
//!
//! The store is object_store's `AmazonS3`, configured from the usual
//! environment (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
//! `AWS_SESSION_TOKEN`, `AWS_REGION`, `AWS_ENDPOINT_URL` for an
//! S3-compatible server, `AWS_ALLOW_HTTP` for one without TLS), with few
//! retries and short timeouts so that an unreachable endpoint is told in
//! seconds.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path as FsPath, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use futures::stream::{StreamExt, TryStreamExt};
use magma_lake::Lake;
use magma_lake::lake::{Commit, CommitFile, LAKE_FILE, LakeManifest, write_atomic};
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::path::Path;
use object_store::{
    Attribute, Attributes, ClientConfigKey, GetOptions, ObjectMeta, ObjectStore, ObjectStoreExt, PutOptions,
    PutPayload, RetryConfig,
};

use crate::error::{Error, Result};

mod cache;
mod push;

use cache::*;

pub use cache::cache_dir;
pub use push::Pushed;

/// The run-level records pushed and mirrored beside the commit records.
pub const RUN_RECORDS: [&str; 3] = ["run.json", "shards.json", "eval.json"];
/// The object metadata key holding a pushed file's blake3.
const HASH_KEY: &str = "blake3";
/// Requests in flight at once while pushing or fetching.
const PARALLEL: usize = 8;
/// Retries of one request (transport errors, 5xx), and their time bound:
/// an endpoint that does not answer is reported in seconds, not minutes.
const RETRIES: usize = 3;
const RETRY_TIMEOUT: Duration = Duration::from_secs(20);
const CONNECT_TIMEOUT: &str = "5s";
const REQUEST_TIMEOUT: &str = "120s";

/// An `s3://BUCKET/PREFIX` location.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct S3Url {
    pub bucket: String,
    /// The key prefix, without leading or trailing `/` (empty: the bucket).
    pub prefix: String,
}

impl S3Url {
    pub fn parse(s: &str) -> std::result::Result<S3Url, String> {
        let rest = s.strip_prefix("s3://").ok_or_else(|| format!("{s:?} is not an s3:// URL"))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        let ok_bucket = !bucket.is_empty()
            && bucket.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || "-.".contains(c));
        if !ok_bucket {
            return Err(format!("{s:?}: {bucket:?} is not a bucket name (lower-case letters, digits, '-', '.')"));
        }
        let prefix = prefix.trim_matches('/').to_string();
        if prefix.split('/').any(|p| p.is_empty() || p == "." || p == "..") && !prefix.is_empty() {
            return Err(format!("{s:?}: the prefix {prefix:?} has an empty, '.' or '..' part"));
        }
        Ok(S3Url { bucket: bucket.to_string(), prefix })
    }

    /// The store's key of `rel` (a path relative to the lake's root).
    pub fn key(&self, rel: &str) -> Path {
        if self.prefix.is_empty() { Path::from(rel) } else { Path::from(format!("{}/{rel}", self.prefix)) }
    }

    /// The lake-relative path of a key under the prefix.
    fn rel<'a>(&self, key: &'a str) -> Option<&'a str> {
        if self.prefix.is_empty() { Some(key) } else { key.strip_prefix(&self.prefix)?.strip_prefix('/') }
    }
}

impl fmt::Display for S3Url {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.prefix.is_empty() {
            write!(f, "s3://{}", self.bucket)
        } else {
            write!(f, "s3://{}/{}", self.bucket, self.prefix)
        }
    }
}

/// Where a lake is: a local folder, or a prefix of an S3 bucket. Parsed at
/// the command line's edge: `s3://...` is remote, any other `SCHEME://` is
/// refused, anything else is a path.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LakeLocation {
    Local(PathBuf),
    S3(S3Url),
}

impl FromStr for LakeLocation {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<LakeLocation, String> {
        if s.starts_with("s3://") {
            return S3Url::parse(s).map(LakeLocation::S3);
        }
        if let Some((scheme, _)) = s.split_once("://")
            && !scheme.is_empty()
            && scheme.chars().all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
        {
            return Err(format!("{s:?}: a lake is a local folder or s3://BUCKET/PREFIX, not {scheme}://"));
        }
        Ok(LakeLocation::Local(PathBuf::from(s)))
    }
}

impl fmt::Display for LakeLocation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LakeLocation::Local(p) => write!(f, "{}", p.display()),
            LakeLocation::S3(u) => write!(f, "{u}"),
        }
    }
}

/// What of a remote lake a command needs in its local copy beside the
/// records: nothing (SQL reads Parquet from the store), the MCAP logs of
/// some runs (replay, export, the report; none named: every run's), or
/// every committed file (`lake check`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Need<'a> {
    Records,
    Logs(&'a [String]),
    All,
}

impl Need<'_> {
    fn wants(self, run: &str, f: &CommitFile) -> bool {
        match self {
            Need::Records => false,
            Need::Logs(runs) => !f.is_parquet() && (runs.is_empty() || runs.iter().any(|r| r == run)),
            Need::All => true,
        }
    }
}

/// The ring provider as rustls's process default: reqwest (under
/// object_store) is built without one of its own, as ureq is.
fn install_crypto() {
    // Deprecated for its lack of post-quantum key exchange; aws-lc-rs has
    // it but needs cmake (see magma_models::openai::tls).
    #[allow(deprecated)]
    let ring = rustls::crypto::ring::default_provider();
    let _ = ring.install_default();
}

/// A connection to a remote lake.
pub struct Remote {
    url: S3Url,
    builder: AmazonS3Builder,
    store: Arc<dyn ObjectStore>,
    runtime: tokio::runtime::Runtime,
    /// The endpoint, for messages.
    endpoint: String,
}

impl fmt::Debug for Remote {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Remote({} at {})", self.url, self.endpoint)
    }
}

impl Remote {
    /// A client for `url`, configured from the environment. Nothing is
    /// sent yet.
    pub fn connect(url: &S3Url) -> Result<Remote> {
        install_crypto();
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(&url.bucket).with_retry(RetryConfig {
            max_retries: RETRIES,
            retry_timeout: RETRY_TIMEOUT,
            ..RetryConfig::default()
        });
        for (key, default) in
            [(ClientConfigKey::ConnectTimeout, CONNECT_TIMEOUT), (ClientConfigKey::Timeout, REQUEST_TIMEOUT)]
        {
            if builder.get_config_value(&AmazonS3ConfigKey::Client(key)).is_none() {
                builder = builder.with_config(AmazonS3ConfigKey::Client(key), default);
            }
        }
        let endpoint = builder.get_config_value(&AmazonS3ConfigKey::Endpoint).unwrap_or_else(|| "AWS S3".to_string());
        let allow_http = builder
            .get_config_value(&AmazonS3ConfigKey::Client(ClientConfigKey::AllowHttp))
            .is_some_and(|v| v.eq_ignore_ascii_case("true") || v == "1");
        if endpoint.starts_with("http://") && !allow_http {
            // The client would refuse it at the first request with only
            // "builder error".
            return Err(Error::Usage(format!(
                "{url}: the endpoint {endpoint} is plain http; set AWS_ALLOW_HTTP=true to use it without TLS"
            )));
        }
        let store = build(&builder, url)?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::Internal(format!("cannot start the object store's runtime: {e}")))?;
        Ok(Remote { url: url.clone(), builder, store, runtime, endpoint })
    }

    pub fn url(&self) -> &S3Url {
        &self.url
    }

    /// A new client of the same store, for another runtime (a session's:
    /// a client's pooled connections belong to the runtime they were
    /// opened on).
    pub fn new_store(&self) -> Result<Arc<dyn ObjectStore>> {
        build(&self.builder, &self.url)
    }

    /// One line for a failed request: unreachable, refused credentials,
    /// or another answer of the store's.
    fn failed(&self, what: &str, e: object_store::Error) -> Error {
        store_error(&self.url, &self.endpoint, what, e)
    }

    /// The object at `rel`, `None` if there is none.
    async fn get(&self, rel: &str) -> Result<Option<Bytes>> {
        match self.store.get(&self.url.key(rel)).await {
            Ok(r) => r.bytes().await.map(Some).map_err(|e| self.failed(&format!("reading {rel}"), e)),
            Err(e @ object_store::Error::NotFound { .. }) if !no_bucket(&e) => Ok(None),
            Err(e) => Err(self.failed(&format!("reading {rel}"), e)),
        }
    }

    /// Every object under `rel_prefix`, by lake-relative path.
    async fn list(&self, rel_prefix: &str) -> Result<BTreeMap<String, ObjectMeta>> {
        let prefix = self.url.key(rel_prefix);
        let metas: Vec<ObjectMeta> = self
            .store
            .list(Some(&prefix))
            .try_collect()
            .await
            .map_err(|e| self.failed(&format!("listing {rel_prefix}"), e))?;
        Ok(metas.into_iter().filter_map(|m| Some((self.url.rel(m.location.as_ref())?.to_string(), m))).collect())
    }

    /// The remote's manifest: a usage error if there is no lake here, a
    /// data error if it is of another format.
    async fn manifest(&self) -> Result<Bytes> {
        let Some(bytes) = self.get(LAKE_FILE).await? else {
            return Err(Error::Usage(format!("{} is not a lake (no {LAKE_FILE})", self.url)));
        };
        let m: LakeManifest = serde_json::from_slice(&bytes)
            .map_err(|e| Error::corrupt(remote_path(&self.url, LAKE_FILE), e.to_string()))?;
        let current = LakeManifest::current();
        if (m.format, m.events_version) != (current.format, current.events_version) {
            return Err(Error::corrupt(
                remote_path(&self.url, LAKE_FILE),
                format!(
                    "unknown format version {}/{} (this build reads {}/{})",
                    m.format, m.events_version, current.format, current.events_version
                ),
            ));
        }
        Ok(bytes)
    }
}

fn build(builder: &AmazonS3Builder, url: &S3Url) -> Result<Arc<dyn ObjectStore>> {
    builder
        .clone()
        .build()
        .map(|s| Arc::new(s) as Arc<dyn ObjectStore>)
        .map_err(|e| Error::Usage(format!("{url}: {}", one_line(&e.to_string()))))
}

/// A remote file as a path, for messages (`s3://bucket/prefix/rel`).
pub fn remote_path(url: &S3Url, rel: &str) -> PathBuf {
    PathBuf::from(format!("{url}/{rel}"))
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The error of a failed request to the store, as one line of the right
/// kind: refused credentials are the request's (usage), an endpoint that
/// cannot be reached or answers with a server error is unavailable.
pub fn store_error(url: &S3Url, endpoint: &str, what: &str, e: object_store::Error) -> Error {
    let text = one_line(&e.to_string());
    match &e {
        object_store::Error::PermissionDenied { .. } | object_store::Error::Unauthenticated { .. } => {
            Error::Usage(format!(
                "{url}: {what}: the store at {endpoint} refused the credentials (AWS_ACCESS_KEY_ID, \
                 AWS_SECRET_ACCESS_KEY): {}",
                short(&text)
            ))
        }
        _ if no_bucket(&e) => Error::Usage(format!("{url}: no such bucket at {endpoint}")),
        object_store::Error::NotFound { .. } => Error::Usage(format!("{url}: {what}: {}", short(&text))),
        _ => Error::Unavailable(format!(
            "{url}: {what}: the store at {endpoint} is unreachable or failed: {}",
            short(&text)
        )),
    }
}

/// Whether the store said the bucket does not exist (S3's `NoSuchBucket`,
/// which object_store reports as any missing object).
fn no_bucket(e: &object_store::Error) -> bool {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cur {
        if c.to_string().contains("NoSuchBucket") {
            return true;
        }
        cur = c.source();
    }
    false
}

/// A store's error text cut to a readable length.
fn short(s: &str) -> String {
    const MAX: usize = 300;
    if s.chars().count() <= MAX { s.to_string() } else { format!("{}...", s.chars().take(MAX).collect::<String>()) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse_at_the_edge() {
        let s3 = |b: &str, p: &str| LakeLocation::S3(S3Url { bucket: b.into(), prefix: p.into() });
        assert_eq!("s3://lake/a/b".parse(), Ok(s3("lake", "a/b")));
        assert_eq!("s3://lake/a/b/".parse(), Ok(s3("lake", "a/b")));
        assert_eq!("s3://lake".parse(), Ok(s3("lake", "")));
        assert_eq!("dir/lake".parse(), Ok(LakeLocation::Local(PathBuf::from("dir/lake"))));
        assert!("s3://".parse::<LakeLocation>().is_err());
        assert!("s3://Lake/x".parse::<LakeLocation>().is_err());
        assert!("s3://lake/a//b".parse::<LakeLocation>().is_err());
        assert!("s3://lake/../b".parse::<LakeLocation>().is_err());
        assert!("gs://lake/x".parse::<LakeLocation>().unwrap_err().contains("gs://"));
    }

    #[test]
    fn keys_are_under_the_prefix() {
        let u = S3Url { bucket: "b".into(), prefix: "p/q".into() };
        assert_eq!(u.key("lake.json").as_ref(), "p/q/lake.json");
        assert_eq!(u.rel("p/q/runs/r/run.json"), Some("runs/r/run.json"));
        assert_eq!(u.rel("p/qx/runs"), None);
        let root = S3Url { bucket: "b".into(), prefix: String::new() };
        assert_eq!(root.key("lake.json").as_ref(), "lake.json");
        assert_eq!(root.to_string(), "s3://b");
        assert_eq!(u.to_string(), "s3://b/p/q");
    }
}
