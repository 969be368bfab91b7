//! The fit: a deterministic pattern search over the scaled squared errors
//! between a profile's achieved statistics and its targets.

use super::*;

/// What one profile achieves on its targets, in target order.
pub fn achieved(targets: &Targets, p: &ProfileTargets, profile: &Profile) -> Result<Vec<f64>> {
    let plan = targets.load_plan()?;
    let tasks = plan.tasks();
    let mut by_collector: BTreeMap<Collector, Vec<Tally>> = BTreeMap::new();
    let mut by_suite: BTreeMap<String, Tally> = BTreeMap::new();
    let policy = format!("noisy-oracle:{}", profile.name);
    for t in &p.targets {
        if let Some(c) = t.collector
            && !by_collector.contains_key(&c)
        {
            let mut per_seed = Vec::new();
            for &seed in &targets.seeds {
                let cfg = collection_config(c, plan.clone(), seed, &policy);
                per_seed.push(tally(&cfg, &models_with(&cfg, profile)?, &tasks)?);
            }
            by_collector.insert(c, per_seed);
        }
        if let Some(s) = &t.suite
            && !by_suite.contains_key(s)
        {
            let suite = Suite::load(s)?;
            let mut cfg = collection_config(suite.collector(), suite.plan(None), suite.seed, &policy);
            cfg.coach = "none".into();
            let tasks = cfg.plan.tasks();
            by_suite.insert(s.clone(), tally(&cfg, &models_with(&cfg, profile)?, &tasks)?);
        }
    }
    let mut out = Vec::new();
    for t in &p.targets {
        out.push(match (&t.collector, &t.suite) {
            (Some(c), _) => {
                let runs = &by_collector[c];
                runs.iter().map(|r| r.stat(&t.stat)).sum::<f64>() / runs.len() as f64
            }
            (None, Some(s)) => suite_stat(&by_suite[s], Suite::load(s)?.kind, &t.stat),
            (None, None) => unreachable!("validated: a target names a collector or a suite"),
        });
    }
    Ok(out)
}

/// The objective: weighted squared errors in units of each target's scale.
pub fn loss(p: &ProfileTargets, got: &[f64]) -> f64 {
    p.targets.iter().zip(got).map(|(t, g)| t.weight * ((g - t.value) / t.scale).powi(2)).sum()
}

/// The outcome of fitting one profile.
#[derive(Clone, Debug, PartialEq)]
pub struct Fit {
    pub profile: Profile,
    pub achieved: Vec<f64>,
    pub loss: f64,
    pub start_loss: f64,
    pub evaluations: usize,
}

/// Fits `p.fit` of `start` to `p`'s targets; `progress(evaluations, loss)`
/// after each evaluation.
pub fn fit(targets: &Targets, p: &ProfileTargets, start: &Profile, progress: &dyn Fn(usize, f64)) -> Result<Fit> {
    let mut x = start.clone();
    let mut got = achieved(targets, p, &x)?;
    let mut best = loss(p, &got);
    let start_loss = best;
    let mut evaluations = 1;
    progress(evaluations, best);
    let mut steps: Vec<f64> = p.fit.iter().map(|_| 0.1).collect();
    while steps.iter().any(|&s| s >= STEP_MIN) && evaluations < EVALUATIONS_MAX {
        let mut improved = false;
        for (i, name) in p.fit.iter().enumerate() {
            if steps[i] < STEP_MIN {
                continue;
            }
            for dir in [1.0, -1.0] {
                let v = (x.get(name) + dir * steps[i]).clamp(0.0, 1.0);
                if v == x.get(name) {
                    continue;
                }
                let mut y = x.clone();
                y.set(name, round(v));
                let g = achieved(targets, p, &y)?;
                let l = loss(p, &g);
                evaluations += 1;
                progress(evaluations, best.min(l));
                if l < best {
                    (x, got, best, improved) = (y, g, l, true);
                    break;
                }
            }
        }
        if !improved {
            for s in &mut steps {
                *s /= 2.0;
            }
        }
    }
    Ok(Fit { profile: x, achieved: got, loss: best, start_loss, evaluations })
}

/// Parameters are kept to 4 decimals, so a profile file reads cleanly and
/// the search moves on a fixed grid.
pub(super) fn round(v: f64) -> f64 {
    (v * 10_000.0).round() / 10_000.0
}

/// The header a fitted profile file carries: what it was fitted to and how
/// close it came.
pub fn fitted_header(name: &str, file: &str, p: &ProfileTargets, fit: &Fit) -> String {
    let mut h = format!(
        "noisy-oracle:{name}, fitted by `magma calibrate` to the targets of [{name}] in {file}\n\
         (baseline statistics only; see that file for each number's line in the paper).\n\
         Fitted: {}. Every other parameter is as set by hand before the fit.\n\
         Loss {:.3} (from {:.3}) after {} evaluations.\n\n",
        p.fit.join(", "),
        fit.loss,
        fit.start_loss,
        fit.evaluations
    );
    h.push_str("target                                   paper      ours\n");
    for (t, g) in p.targets.iter().zip(&fit.achieved) {
        let what = format!("{} {}", t.collector.map(|c| c.name()).or(t.suite.as_deref()).unwrap_or(""), t.stat);
        h.push_str(&format!("{what:<40} {:>8.4}  {g:>8.4}\n", t.value));
    }
    h
}
