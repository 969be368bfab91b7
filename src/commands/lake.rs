//! `magma lake` (rebuild, check, files, views, drop-run) and `magma replay`
//! (one node's state, or every node of a run against its logged hashes).

use anyhow::Result;
use magma_lake::Lake;
use magma_lake::check::check;
use magma_lake::lake_replay::{node_state, verify};
use magma_lake::rebuild::rebuild;
use magma_query::remote::{LakeLocation, Need};

use crate::cli::{
    LakeCheckArgs, LakeDropRunArgs, LakeFilesArgs, LakeRebuildArgs, LakeViewsArgs, ReplayStateArgs, ReplayVerifyArgs,
};
use crate::commands::remote::open_lake;
use crate::output::{data, internal, usage};

pub fn rebuild_command(a: LakeRebuildArgs) -> Result<()> {
    let (lake, run) = (Lake::open(&a.lake)?, a.run);
    let r = rebuild(&lake, &run)?;
    outln!(
        "rebuilt {} Parquet files of run {run} from its MCAP log; {} differed from the originals",
        r.files,
        r.changed.len()
    );
    for c in &r.changed {
        outln!("  changed: {c}");
    }
    Ok(())
}

/// Where an outside engine reads a listed file (its path in the lake).
type Locate = Box<dyn Fn(&str) -> String>;

pub fn files(a: LakeFilesArgs) -> Result<()> {
    // A remote lake's files are listed from its records, as URLs.
    let (files, location): (_, Locate) = match &a.lake {
        LakeLocation::Local(dir) => {
            let lake = Lake::open(dir)?;
            let root = magma_lake::lake::resolve_path(lake.root());
            let files = lake.listing(&a.run, a.table.as_deref())?;
            (files, Box::new(move |p| root.join(p).display().to_string()))
        }
        LakeLocation::S3(url) => {
            let files = open_lake(&a.lake, Need::Records)?.listing_checked(&a.run, a.table.as_deref(), false)?;
            let url = url.clone();
            (files, Box::new(move |p| format!("{url}/{p}")))
        }
    };
    if a.json {
        let mut rows = Vec::with_capacity(files.len());
        for f in &files {
            let mut v = serde_json::to_value(f).map_err(internal)?;
            v["location"] = location(&f.path).into();
            rows.push(v);
        }
        outln!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        for f in &files {
            outln!("{}", location(&f.path));
        }
    }
    Ok(())
}

pub fn views(a: LakeViewsArgs) -> Result<()> {
    let d = a.dialect;
    let mut views: Vec<(String, String)> = Vec::new();
    if let Some(lake) = &a.lake {
        let files = Lake::open(lake)?.listing(&[], None)?;
        for kind in magma_schemas::events::EventKind::ALL {
            if !files.iter().any(|f| f.table == kind.table()) {
                views.push((kind.table().to_string(), magma_query::views::empty_table_statement(kind, d)));
            }
        }
    }
    views.extend(magma_query::views::create_statements(d).into_iter().map(|(n, s)| (n.to_string(), s)));
    if a.json {
        let rows: Vec<serde_json::Value> =
            views.iter().map(|(name, sql)| serde_json::json!({"name": name, "sql": sql})).collect();
        outln!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        for (name, sql) in &views {
            outln!("-- {name}\n{sql};\n");
        }
    }
    Ok(())
}

pub fn drop_run(a: LakeDropRunArgs) -> Result<()> {
    let (lake, run) = (Lake::open(&a.lake)?, a.run);
    let d = lake.drop_run(&run)?;
    if d.finished_earlier {
        outln!("run {run}: finished an interrupted drop ({} files removed)", d.files);
    } else {
        outln!("run {run}: dropped ({} batches, {} files removed)", d.batches, d.files);
    }
    Ok(())
}

pub fn replay_state(a: ReplayStateArgs) -> Result<()> {
    let (lake, run, node) = (open_lake(&a.lake, Need::Logs(std::slice::from_ref(&a.run)))?, a.run, a.node);
    let s = node_state(&lake, &run, node)?;
    if s.replayed_hash != s.node.state_hash {
        let why =
            format!("node {node}: replayed hash {} differs from the logged {}", s.replayed_hash, s.node.state_hash);
        return Err(data(&lake.log_dir(&run), why));
    }
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&s.to_json())?);
    } else {
        out!("{}", s.text());
    }
    Ok(())
}

pub fn replay_verify(a: ReplayVerifyArgs) -> Result<()> {
    let (lake, run) = (open_lake(&a.lake, Need::Logs(std::slice::from_ref(&a.run)))?, a.run);
    let v = verify(&lake, &run)?;
    if let Some((node, logged, got)) = v.mismatch {
        let why = format!(
            "node {node}: replayed state hash {got} differs from the logged {logged} (after {} nodes)",
            v.nodes
        );
        return Err(data(&lake.log_dir(&run), why));
    }
    if let Some((node, position)) = v.chat_mismatch {
        let why = format!("node {node}: the logged chat differs from the replayed one at position {position}");
        return Err(data(&lake.log_dir(&run), why));
    }
    outln!(
        "run {run}: {} nodes of {} tasks replayed; every state hash matches the log, and so do all {} chat messages",
        v.nodes,
        v.tasks,
        v.messages
    );
    Ok(())
}

/// `magma lake check [--repair]`: counts, stray and in-progress files, and
/// the problems, the first as the error line.
pub fn check_command(a: LakeCheckArgs) -> Result<()> {
    let repair = a.repair;
    if repair && matches!(a.lake, LakeLocation::S3(_)) {
        return Err(usage(format!(
            "--repair changes a lake and {} is remote: repair the local lake and push it again",
            a.lake
        )));
    }
    // A remote lake: every committed file fetched and checked into its
    // local copy, which is then checked as a lake.
    let lake = open_lake(&a.lake, Need::All)?;
    if repair {
        let r = magma_lake::check::repair(&lake)?;
        for p in &r.removed {
            outln!("  repair: removed stray {}", lake.rel(p));
        }
        for (p, identical) in &r.rebuilt {
            let how = if *identical { "byte-identical to the committed file" } else { "commit record updated" };
            outln!("  repair: rebuilt {p} from its MCAP log ({how})");
        }
        for run in &r.dropped {
            outln!("  repair: finished the drop of run {run}");
        }
        for run in &r.busy {
            outln!("  repair: skipped run {run}: a writer holds it");
        }
        for (p, why) in &r.unrepaired {
            outln!("  repair: cannot repair {p}: {why}");
        }
    }
    let r = check(&lake)?;
    outln!("{} runs, {} batches, {} files", r.runs, r.batches, r.files);
    for (t, n) in &r.rows {
        outln!("  {t:<14} {n:>10} rows");
    }
    for (run, h, n) in &r.in_progress {
        outln!(
            "  in progress: run {run} is being written by pid {} (`magma {}`), {n} uncommitted files",
            h.pid,
            h.what
        );
    }
    for (p, what) in &r.stray {
        outln!("  stray: {p} ({what})");
    }
    if !r.stray.is_empty() {
        outln!("  {} stray files; readers ignore them; {}", r.stray.len(), r.stray_hint(&lake));
    }
    for run in &r.half_dropped {
        outln!(
            "  half dropped: run {run}; `magma lake drop-run --lake {} --run {run}` finishes it",
            lake.root().display()
        );
    }
    if !r.problems.is_empty() {
        for p in &r.problems[1..] {
            outln!("  problem: {p}");
        }
        return Err(data(lake.root(), format!("{} problem(s); first: {}", r.problems.len(), r.problems[0])));
    }
    outln!("ok: every committed file matches its hashes; MCAP and Parquet agree on every count");
    Ok(())
}
