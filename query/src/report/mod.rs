//! `magma report`: a static HTML report of a lake that opens from disk with
//! no network. One page (`index.html`) with the overview (runs, Table 2 with
//! the paper's column beside runs of its plan, charts drawn by the vendored
//! Vega-Lite), a filterable, paged task list, and a task's rollout tree with
//! a panel per node (the chat, the action, the feedback, the replayed
//! state). Data is JavaScript that registers itself (`MAGMA.overview(...)`,
//! `MAGMA.task(...)`) because browsers refuse `fetch()` of `file://` URLs;
//! a task's file is loaded only when its tree is opened.
//!
//! ```text
//! OUT/index.html
//! OUT/assets/        report.js, report.css, vega*.min.js and their licenses
//! OUT/data/overview.js, data/tasks.js
//! OUT/data/rI/tN.js  run I (its index in overview.runs), task N
//! ```

mod columns;
mod overview;
pub mod paper;
mod tasks;

use std::io::Write;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::Value;

use crate::LakeSession;
use crate::error::{Error, Result};
use crate::session::sql_literal;

/// The file that marks a directory as a report `magma report` may replace.
pub const MARKER: &str = ".magma-report";

/// The static files every report has: (path under OUT, contents).
pub const ASSETS: &[(&str, &str)] = &[
    ("index.html", include_str!("../../assets/index.html")),
    ("assets/report.js", include_str!("../../assets/report.js")),
    ("assets/report.css", include_str!("../../assets/report.css")),
    ("assets/vega.min.js", include_str!("../../assets/vendor/vega.min.js")),
    ("assets/vega-lite.min.js", include_str!("../../assets/vendor/vega-lite.min.js")),
    ("assets/vega-embed.min.js", include_str!("../../assets/vendor/vega-embed.min.js")),
    ("assets/LICENSE-vega", include_str!("../../assets/vendor/LICENSE-vega")),
    ("assets/LICENSE-vega-lite", include_str!("../../assets/vendor/LICENSE-vega-lite")),
    ("assets/LICENSE-vega-embed", include_str!("../../assets/vendor/LICENSE-vega-embed")),
];

/// What a report holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Summary {
    pub index: PathBuf,
    pub runs: usize,
    pub tasks: u64,
    pub nodes: u64,
    /// Files written and their bytes.
    pub files: u64,
    pub bytes: u64,
}

/// `WHERE <column> IN (<runs>)`.
pub(crate) fn run_filter(column: &str, runs: &[String]) -> String {
    let list: Vec<String> = runs.iter().map(|r| sql_literal(r)).collect();
    format!("WHERE {column} IN ({})", list.join(", "))
}

fn io(path: &Path, e: std::io::Error) -> Error {
    Error::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// Makes `out` an empty report directory: a new one, an empty one, or an
/// earlier report (its marker present); anything else is refused, so that a
/// mistyped `--out` never deletes a user's files.
fn prepare(out: &Path) -> Result<()> {
    if out.exists() {
        if !out.is_dir() {
            return Err(Error::Usage(format!("{}: exists and is not a directory", out.display())));
        }
        let mut entries = std::fs::read_dir(out).map_err(|e| io(out, e))?;
        let empty = entries.next().is_none();
        if !empty {
            if !out.join(MARKER).is_file() {
                return Err(Error::Usage(format!(
                    "{}: not empty and not a report written by `magma report`; choose another --out",
                    out.display()
                )));
            }
            for name in ["data", "assets"] {
                let p = out.join(name);
                if p.exists() {
                    std::fs::remove_dir_all(&p).map_err(|e| io(&p, e))?;
                }
            }
            let index = out.join("index.html");
            if index.exists() {
                std::fs::remove_file(&index).map_err(|e| io(&index, e))?;
            }
        }
    }
    std::fs::create_dir_all(out.join("data")).map_err(|e| io(out, e))?;
    std::fs::write(out.join(MARKER), "written by `magma report`; the directory is replaced when it runs again\n")
        .map_err(|e| io(out, e))
}

/// Writes `MAGMA.<register>(<value>);` to `path`; returns the bytes.
fn write_script(path: &Path, register: &str, value: &Value) -> Result<u64> {
    let mut body = Vec::with_capacity(4096);
    write!(body, "MAGMA.{register}(").expect("to memory");
    serde_json::to_writer(&mut body, value).map_err(|e| Error::Internal(format!("{}: {e}", path.display())))?;
    body.extend_from_slice(b");\n");
    std::fs::write(path, &body).map_err(|e| io(path, e))?;
    Ok(body.len() as u64)
}

/// Writes the report of `runs` (every run of the lake when empty) to `out`.
/// An unknown run is an error; a lake without runs, or a run without tasks,
/// gives a report that says so.
pub fn write_report(session: &LakeSession, runs: &[String], out: &Path) -> Result<Summary> {
    for r in runs {
        session.lake().require_run(r)?;
    }
    let chosen: Vec<String> = if runs.is_empty() { session.lake().runs()? } else { runs.to_vec() };
    let mut seen = std::collections::BTreeSet::new();
    if let Some(dup) = chosen.iter().find(|r| !seen.insert(r.as_str())) {
        return Err(Error::Usage(format!("run {dup:?} is named twice")));
    }
    prepare(out)?;

    let filter = run_filter("run", &chosen);
    let infos = if chosen.is_empty() { Vec::new() } else { overview::run_infos(session, &chosen, &filter)? };
    let mut overview = overview::overview(session, &infos, &filter)?;
    let lake_name = session.lake().root().file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    overview["lake"] = Value::String(lake_name);

    let (index, look) = if chosen.is_empty() {
        (serde_json::json!({ "runs": [], "columns": {} }), tasks::Lookups::default())
    } else {
        (tasks::task_index(session, &chosen)?, tasks::lookups(session, &chosen)?)
    };

    let mut files = 0u64;
    let mut bytes = 0u64;
    // The page last: a report cut short has no index.html to open.
    for (path, text) in ASSETS.iter().filter(|(p, _)| *p != "index.html") {
        let p = out.join(path);
        if let Some(dir) = p.parent() {
            std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        }
        std::fs::write(&p, text).map_err(|e| io(&p, e))?;
        files += 1;
        bytes += text.len() as u64;
    }

    // Per task: one batch file read for all its tasks, every node replayed
    // once, batches in parallel.
    let mut store = Vec::with_capacity(chosen.len());
    let mut units = Vec::new();
    for (i, run) in chosen.iter().enumerate() {
        let dir = out.join("data").join(format!("r{i}"));
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let batches = magma_lake::lake_replay::run_tasks(session.lake(), run)?;
        units.extend((0..batches.batches.len()).map(|b| (i, b)));
        store.push(batches);
    }
    let written: Vec<Result<(u64, u64, u64)>> = units
        .par_iter()
        .map(|&(i, b)| {
            let batches = &store[i];
            let path = batches.batches[b].0.clone();
            let (mut n_tasks, mut n_nodes, mut n_bytes) = (0u64, 0u64, 0u64);
            for (task, events) in batches.read_batch(b)? {
                let (value, nodes) = tasks::task_json(i, &path, task, events, &look)?;
                let file = out.join("data").join(format!("r{i}")).join(format!("t{task}.js"));
                n_bytes += write_script(&file, "task", &value)?;
                n_tasks += 1;
                n_nodes += nodes;
            }
            Ok((n_tasks, n_nodes, n_bytes))
        })
        .collect();
    let (mut n_tasks, mut n_nodes) = (0u64, 0u64);
    for w in written {
        let (t, n, b) = w?;
        n_tasks += t;
        n_nodes += n;
        files += t;
        bytes += b;
    }
    overview["totals"] = serde_json::json!({ "tasks": n_tasks, "nodes": n_nodes });
    bytes += write_script(&out.join("data/tasks.js"), "tasks", &index)?;
    bytes += write_script(&out.join("data/overview.js"), "overview", &overview)?;
    let (page, html) = ASSETS[0];
    std::fs::write(out.join(page), html).map_err(|e| io(&out.join(page), e))?;
    files += 3;
    bytes += html.len() as u64;
    Ok(Summary { index: out.join("index.html"), runs: chosen.len(), tasks: n_tasks, nodes: n_nodes, files, bytes })
}
