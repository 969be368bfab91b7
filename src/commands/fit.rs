//! `magma calibrate` (the stand-ins' profiles fitted to the paper's baseline
//! rows, or to a logged run) and `magma reproduce` (a paper table run with
//! them, beside the paper's numbers).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use magma_lake::Lake;

use crate::cli::{CalibrateArgs, ReproduceTable2Args};
use crate::output::usage;

pub fn calibrate(a: CalibrateArgs) -> Result<()> {
    let CalibrateArgs { targets, profiles, out, lake, run, name } = a;
    match (lake, run) {
        (Some(lake), Some(run)) => calibrate_run(&lake, &run, name, out),
        _ => calibrate_paper(targets.as_deref(), &profiles, out.as_deref()),
    }
}

pub fn reproduce_table2(a: ReproduceTable2Args) -> Result<()> {
    let ReproduceTable2Args { seeds, seed, lake, plan, jobs, json } = a;
    let seeds: Vec<u64> = if seed.is_empty() { (1..=seeds).collect() } else { seed };
    // One line per run collected (a run already in the lake counts at once).
    let r = crate::campaign::reproduce::reproduce(&lake, plan.as_deref(), &seeds, jobs, &|run, d, t| {
        if d == t {
            errln!("table2: {run}: {t} tasks");
        }
    })?;
    if json {
        outln!("{}", serde_json::to_string_pretty(&r.json())?);
    } else {
        out!("{}", r.markdown());
    }
    Ok(())
}

/// `magma calibrate` against a targets file: fits each profile, prints the
/// targets beside what the fit achieves, writes the profile files.
fn calibrate_paper(targets: Option<&Path>, only: &[String], out: Option<&Path>) -> Result<()> {
    use magma_collect::calibrate::{PAPER_TARGETS, Targets, fit, fitted_header};
    use magma_models::policy::Profile;
    let (file, t) = match targets {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading targets {}", p.display()))?;
            let file = p.display().to_string();
            let t = Targets::parse(&file, &text)?;
            (file, t)
        }
        None => (PAPER_TARGETS.0.to_string(), Targets::paper()),
    };
    for name in only {
        if !t.profiles.contains_key(name) {
            return Err(usage(format!(
                "{file} has no profile {name:?} (it has: {})",
                t.profiles.keys().cloned().collect::<Vec<_>>().join(", ")
            )));
        }
    }
    // The large profile first: the small one's targets do not depend on it,
    // but a reader expects the table's order.
    let mut names: Vec<&String> = t.profiles.keys().filter(|n| only.is_empty() || only.contains(n)).collect();
    names.sort_by_key(|n| (n.as_str() != "large", n.to_string()));
    for name in names {
        let p = &t.profiles[name];
        let start = Targets::start_profile(p, &Profile::load(&p.profile).or_else(|_| Profile::load(name))?);
        let t0 = Instant::now();
        errln!("calibrate: {name}: fitting {} to {} targets", p.fit.join(", "), p.targets.len());
        let f = fit(&t, p, &start, &|n, l| {
            if n % 10 == 0 {
                errln!("calibrate: {name}: {n} evaluations, loss {l:.3}");
            }
        })?;
        let path = match out {
            Some(dir) => dir.join(format!("{name}.toml")),
            None => PathBuf::from(&p.profile),
        };
        let header = fitted_header(name, &file, p, &f);
        std::fs::write(&path, f.profile.to_toml(&header)).with_context(|| format!("writing {}", path.display()))?;
        outln!("{name} -> {} ({:.1} s)", path.display(), t0.elapsed().as_secs_f64());
        for line in header.lines().skip(4) {
            outln!("  {line}");
        }
        for param in &p.fit {
            outln!("  {param:<24} {:.4} (was {:.4})", f.profile.get(param), start.get(param));
        }
    }
    Ok(())
}

/// `magma calibrate --lake`: a profile fitted to what a run logged.
fn calibrate_run(lake: &Path, run: &str, name: Option<String>, out: Option<PathBuf>) -> Result<()> {
    let lake = Lake::open(lake)?;
    let name = name.unwrap_or_else(|| run.to_string());
    let est = magma_collect::calibrate::estimate(&lake, run, &name)?;
    let path = out.unwrap_or_else(|| PathBuf::from(format!("{name}.toml")));
    std::fs::write(&path, est.profile.to_toml(&est.header())).with_context(|| format!("writing {}", path.display()))?;
    out!("{}", est.summary());
    outln!("profile -> {}", path.display());
    Ok(())
}
