//! Opening a run to collect into, before any task runs: a new run's
//! `run.json`, a resumed run's settings compared key by key
//! (`settings_diff`), a shard's partition agreed with `shards.json`, the
//! batches already committed.

use super::*;

/// Joins (or, with `resume`, finishes) shard `shard` of `cfg`'s run under
/// the shard's lock; see `run_shard`.
pub(super) fn open_shard(
    lake: &Lake,
    cfg: &GenConfig,
    config: &Value,
    shard: Shard,
    resume: bool,
    report: &mut GenReport,
) -> Result<WriterLock> {
    let run = &cfg.run;
    let agree = |stored: &Value| {
        if stored == config {
            return Ok(());
        }
        Err(Error::Usage(format!(
            "run {run:?} was started with other settings: {}; every shard of a run takes the same ones (shard {shard})",
            settings_diff(stored, config)
        )))
    };
    // Checked before anything is written, so a refused shard leaves no
    // trace; run.json and shards.json never change once written.
    if lake.has_run(run) {
        agree(&lake.read_run_config(run)?)?;
    }
    lake.agree_partition(run, shard, false)?;
    let lock_file = lake.shard_lock_path(run, shard.index);
    if lock_file.exists() && !resume {
        return Err(Error::Usage(match Holder::parse_file(&lock_file).filter(Holder::alive) {
            Some(h) => format!(
                "shard {shard} of run {run:?} is being written by {}; one writer per shard: wait for it to finish or \
                 stop it",
                h.describe()
            ),
            None => format!(
                "shard {shard} of run {run:?} was started before ({} exists) and no process here is writing it; \
                 `--resume` with the same flags finishes it",
                lake.rel(&lock_file)
            ),
        }));
    }
    let what = format!("gen --shard {shard}{}", if resume { " --resume" } else { "" });
    let lock = lake.lock_shard(run, shard, &what)?;
    // Another shard may have written them since the checks above.
    if !lake.create_run_config(run, config)? {
        agree(&lake.read_run_config(run)?)?;
    }
    lake.agree_partition(run, shard, true)?;
    report.files_swept = lake.sweep(run, &lock)?.len();
    Ok(lock)
}

/// Starts (or, with `resume`, finishes) `cfg`'s run under the run's lock.
pub(super) fn open_run(
    lake: &Lake,
    cfg: &GenConfig,
    config: &Value,
    resume: bool,
    report: &mut GenReport,
) -> Result<WriterLock> {
    let lock = lake.lock_writer(&cfg.run, if resume { "gen --resume" } else { "gen" })?;
    if lake.has_run(&cfg.run) {
        if !resume {
            return Err(Error::Usage(format!(
                "run {:?} already exists in {} and no process is writing it; `--resume` with the same flags finishes it, `magma lake drop-run` removes it",
                cfg.run,
                lake.root().display()
            )));
        }
        let stored = lake.read_run_config(&cfg.run)?;
        if stored != *config {
            return Err(Error::Usage(format!(
                "run {:?} was started with other settings: {}; resume it with the same ones",
                cfg.run,
                settings_diff(&stored, config)
            )));
        }
        report.files_swept = lake.sweep(&cfg.run, &lock)?.len();
    } else {
        lake.write_run_config(&cfg.run, config)?;
        lake.sweep(&cfg.run, &lock)?;
    }
    Ok(lock)
}

/// Builds the first task of every block: a plan whose tasks cannot be
/// built fails before its run exists.
pub(super) fn check_blocks(plan: &Plan, seed: u64, injection: bool, data: &Data) -> Result<()> {
    let mut first = 0u32;
    for b in &plan.blocks {
        if b.tasks > 0 {
            plan.task(first)
                .spec(seed, injection, data)
                .map_err(|e| Error::Usage(format!("plan {:?}: block {:?}: {e}", plan.name, b.name)))?;
        }
        first += b.tasks;
    }
    Ok(())
}

/// Differences listed by `settings_diff` before "and N more".
pub(super) const DIFF_SHOWN_MAX: usize = 4;

/// Characters of a value shown in a difference.
pub(super) const DIFF_VALUE_CHARS: usize = 60;

/// The keys of `run.json` whose values differ, `key: old -> new` with the
/// flag that sets each, in one line.
pub fn settings_diff(stored: &Value, now: &Value) -> String {
    fn walk(path: &str, old: Option<&Value>, new: Option<&Value>, out: &mut Vec<String>) {
        match (old, new) {
            (Some(Value::Object(a)), Some(Value::Object(b))) => {
                let keys = a.keys().chain(b.keys().filter(|k| !a.contains_key(*k)));
                for k in keys {
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    walk(&p, a.get(k), b.get(k), out);
                }
            }
            (Some(Value::Array(a)), Some(Value::Array(b))) if a.len() == b.len() => {
                for (i, (x, y)) in a.iter().zip(b).enumerate() {
                    walk(&format!("{path}[{i}]"), Some(x), Some(y), out);
                }
            }
            (a, b) if a == b => {}
            (a, b) => out.push(format!("{path}: {} -> {}{}", shown(a), shown(b), flag(path))),
        }
    }
    fn shown(v: Option<&Value>) -> String {
        let Some(v) = v else { return "(none)".into() };
        let t = match v {
            Value::Array(a) => format!("[{} entries]", a.len()),
            v => v.to_string(),
        };
        match t.char_indices().nth(DIFF_VALUE_CHARS) {
            Some((i, _)) => format!("{}...", &t[..i]),
            None => t,
        }
    }
    fn flag(path: &str) -> &'static str {
        match path.split(['.', '[']).next().unwrap_or("") {
            "collector" => " (--collector)",
            "seed" => " (--seed)",
            "policy" => " (--policy)",
            "policy_profile" => " (--policy, or its profile file changed)",
            "coach" | "coach_params" => " (--coach)",
            "branching" => " (--branching)",
            "injection" => " (--no-injection)",
            "batch_tasks" => " (--batch-tasks)",
            "plan" => " (--plan or --tasks)",
            "simuser" => " (--simuser)",
            "openai" => " (MAGMA_OPENAI_*)",
            "run" => "",
            _ => " (this build)",
        }
    }
    let mut out = Vec::new();
    walk("", Some(stored), Some(now), &mut out);
    // A stand-in's profile follows from --policy: named once, by the flag.
    if out.iter().any(|d| d.starts_with("policy:")) {
        out.retain(|d| !d.starts_with("policy_profile."));
    }
    let n = out.len();
    let mut shown_diffs: Vec<String> = out.into_iter().take(DIFF_SHOWN_MAX).collect();
    if n > DIFF_SHOWN_MAX {
        shown_diffs.push(format!("and {} more", n - DIFF_SHOWN_MAX));
    }
    if shown_diffs.is_empty() { "(no difference found)".into() } else { shown_diffs.join("; ") }
}

/// Tasks of a run that committed batches cover, for reports.
pub fn committed_tasks(lake: &Lake, run: &str) -> Result<BTreeMap<u32, String>> {
    let mut out = BTreeMap::new();
    for c in lake.commits(run)? {
        for t in c.tasks {
            out.insert(t, c.batch.clone());
        }
    }
    Ok(out)
}
