//! A reading command's `--lake` (a folder or `s3://BUCKET/PREFIX`) opened
//! as the libraries take it, and `magma lake push`.

use std::path::PathBuf;

use anyhow::Result;
use magma_lake::Lake;
use magma_query::remote::{LakeLocation, Need, Remote, cache_dir};
use magma_query::{LakeSession, SessionOptions};

use crate::cli::LakePushArgs;

/// The lake's local folder: the folder itself, or a remote lake's local
/// copy (its records, and the committed files `need` asks for, fetched and
/// checked), with the connection to the remote.
pub fn local_lake(loc: &LakeLocation, need: Need<'_>) -> Result<(PathBuf, Option<Remote>)> {
    match loc {
        LakeLocation::Local(p) => Ok((p.clone(), None)),
        LakeLocation::S3(url) => {
            let remote = Remote::connect(url)?;
            let lake = remote.mirror(&cache_dir(url), need)?;
            Ok((lake.root().to_path_buf(), Some(remote)))
        }
    }
}

/// The lake opened for a reading command that needs no session.
pub fn open_lake(loc: &LakeLocation, need: Need<'_>) -> Result<Lake> {
    Ok(Lake::open(&local_lake(loc, need)?.0)?)
}

/// A SQL session over the lake: a remote lake's Parquet is read from its
/// store, not fetched; `need` says what else the command reads locally.
pub fn session(loc: &LakeLocation, need: Need<'_>, opts: &SessionOptions) -> Result<LakeSession> {
    let (root, remote) = local_lake(loc, need)?;
    Ok(match remote {
        Some(r) => LakeSession::open_remote(&Lake::open(&root)?, &r, opts)?,
        None => LakeSession::open(&root, opts)?,
    })
}

pub fn push(a: LakePushArgs) -> Result<()> {
    let lake = Lake::open(&a.lake)?;
    let remote = Remote::connect(&a.to)?;
    let p = remote.push(&lake, &|run, batch, sent| {
        if sent {
            errln!("pushed run {run} batch {batch}");
        }
    })?;
    outln!(
        "{} runs, {} batches pushed to {} ({} already there); {} files uploaded ({:.1} MB), {} already there",
        p.runs,
        p.batches - p.batches_present,
        a.to,
        p.batches_present,
        p.uploaded,
        p.bytes as f64 / 1e6,
        p.skipped
    );
    Ok(())
}
