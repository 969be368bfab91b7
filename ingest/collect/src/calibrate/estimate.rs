//! A profile estimated from a logged run (`magma calibrate --lake --run`):
//! every state replayed, every policy decision compared with the expert's
//! move there; a decision's first visit gives the error rates, its next visit
//! whether an error persists.

use super::*;

/// A profile estimated from a run of a lake, with the evidence behind each
/// parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    pub run: String,
    pub profile: Profile,
    /// Per parameter: how many observations it rests on, and how.
    pub evidence: Vec<(String, u64, String)>,
    /// Policy transitions read, and the attempt lengths seen.
    pub decisions: u64,
    pub failed_attempt_steps_mean: f64,
    pub attempt_steps_mean: f64,
}

impl Estimate {
    /// The header of the profile file it writes.
    pub fn header(&self) -> String {
        let mut h = format!(
            "noisy-oracle:{}, estimated by `magma calibrate --lake ... --run {}` from {} logged policy\n\
             decisions (every state replayed from the log, each decision compared with the privileged\n\
             expert's move at that state).\n\n",
            self.profile.name, self.run, self.decisions
        );
        for (p, n, how) in &self.evidence {
            h.push_str(&format!("{p}: {how} ({n} observations)\n"));
        }
        h
    }

    /// What `magma calibrate --lake` prints.
    pub fn summary(&self) -> String {
        let mut s = format!("run {}: {} policy decisions\n", self.run, self.decisions);
        for name in Profile::PROBABILITIES {
            let n = self.evidence.iter().find(|e| e.0 == name).map_or(0, |e| e.1);
            s.push_str(&format!("  {name:<20} {:.4}  ({n} observations)\n", self.profile.get(name)));
        }
        s.push_str(&format!(
            "  attempt length: {:.2} steps on average, {:.2} for failed attempts\n",
            self.attempt_steps_mean, self.failed_attempt_steps_mean
        ));
        s
    }
}

/// One policy decision replayed: what the privileged state said of it.
pub(super) struct Decision {
    /// (stage, canonical JSON of the expert's move): the decision's identity.
    key: (u32, String),
    stage: u32,
    after_failure: bool,
    derailed: bool,
    /// At a state where rule slips bear on the move: how many of the
    /// scenario's slips do, and how many it has.
    slip_kinds: Option<(usize, usize)>,
    outcome: Taken,
    /// Canonical JSON of the action taken.
    action: String,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Taken {
    Correct,
    Ignored,
    Slipped,
    /// A generic error, by `ErrorKind::ALL` index.
    Error(usize),
}

pub(super) fn canon(a: &magma_schemas::Action) -> String {
    let a = magma_schemas::chat::parse_raw(&magma_schemas::chat::render_raw(a)).unwrap_or_else(|_| a.clone());
    magma_schemas::canonical_json(&serde_json::to_value(&a).expect("an action serializes"))
}

/// The generic error kind a logged step shows (`ErrorKind::ALL` index).
pub(super) fn error_kind(t: &magma_schemas::events::Transition) -> usize {
    use magma_schemas::FailureClass as F;
    let code = t.feedback.as_ref().map_or("", |f| f.code.as_str());
    match (&t.action, t.failure_class) {
        (magma_schemas::Action::Malformed { .. }, _) => 0,
        (_, Some(F::InvalidToolCall)) if code == "unknown_tool" => 1,
        (_, Some(F::InvalidToolCall)) if code == "unknown_argument" || code == "missing_argument" => 2,
        (_, Some(F::InvalidToolCall)) if code == "unknown_object" => 3,
        (a, Some(F::TextualConsistency)) if a.tool_call().is_none() => 6,
        (a, _) if a.tool_call().is_none() => 4,
        _ => 5,
    }
}

/// A lasting share `b` and a one-off rate `q` from two observed rates: the
/// first chance errs with `i = b + (1 - b) q`, and the next one too with
/// `i r = b + (1 - b) q^2` (a one-off may happen again).
pub(super) fn two_rates(i: f64, r: f64) -> (f64, f64) {
    let denom = 1.0 - 2.0 * i + i * r;
    let b = if denom > 1e-9 { (i * (r - i) / denom).clamp(0.0, 1.0) } else { 0.0 };
    let q = if b < 1.0 { ((i - b) / (1.0 - b)).clamp(0.0, 1.0) } else { 0.0 };
    (b, q)
}

/// Estimates a profile from the policy decisions of `run`: every state
/// replayed from the log, each decision compared with the privileged
/// expert's move there. A decision's first visit is an unbiased draw; its
/// later visits (retries from the stage start, siblings) show whether an
/// error persists:
/// - `p_persist`: first-visit error rate times the share of first-visit
///   errors repeated identically at the next visit (`p_persist_per_stage`:
///   the least-squares slope of that product over the stage index);
/// - `p_error`: the rest of the first-visit error rate, in stages that have
///   not gone wrong; `p_error_derailed`: the same in stages that have;
/// - `p_blind` and `p_ignore_failure`: the same split for ignoring a failed
///   execution, per stage;
/// - `p_rule_slip`: the rate of slipped moves at the decisions a slip bears
///   on, times the number of slips the scenario has (a stage's slip is one
///   of them, drawn uniformly);
/// - the error kind weights: the kinds of the one-off errors seen, per mille.
pub fn estimate(lake: &magma_lake::Lake, run: &str, name: &str) -> Result<Estimate> {
    use magma_lake::lake_replay::task_log;
    use magma_schemas::events::Origin;
    let mut tasks = BTreeSet::new();
    for c in lake.commits(run)? {
        tasks.extend(c.tasks);
    }
    if tasks.is_empty() {
        return Err(Error::Usage(format!("run {run:?} has no committed task")));
    }
    let mut decisions: Vec<(u32, Decision)> = Vec::new();
    let (mut attempts, mut attempt_steps, mut failed, mut failed_steps) = (0u64, 0u64, 0u64, 0u64);
    for &task in &tasks {
        let log = task_log(lake, run, task)?;
        let mut worlds: BTreeMap<u64, magma_replay::World> = BTreeMap::new();
        let root = log.nodes.values().find(|n| n.parent.is_none()).map(|n| n.node);
        if let Some(r) = root {
            worlds.insert(r, magma_replay::World::new(log.spec.clone()));
        }
        // Transitions in child id order: a parent is always emitted first.
        for t in log.transitions.values() {
            let Some(parent) = worlds.get(&t.node) else { continue };
            let origin = log.nodes.get(&t.child).map(|n| n.origin);
            if matches!(origin, Some(Origin::PolicySample | Origin::Retry)) && !parent.done() {
                let correct = parent.expert_action();
                let ignoring = parent.expert_ignoring_failure();
                let slips: Vec<String> = parent
                    .rule_slips()
                    .iter()
                    .filter_map(|s| parent.expert_with_rule_error(*s))
                    .map(|a| canon(&a))
                    .collect();
                let action = canon(&t.action);
                let outcome = if action == canon(&correct) {
                    Taken::Correct
                } else if ignoring.as_ref().is_some_and(|a| canon(a) == action) {
                    Taken::Ignored
                } else if slips.contains(&action) {
                    Taken::Slipped
                } else {
                    Taken::Error(error_kind(t))
                };
                decisions.push((
                    task,
                    Decision {
                        key: (parent.stage(), canon(&correct)),
                        stage: parent.stage(),
                        after_failure: ignoring.is_some(),
                        derailed: parent.trace().iter().any(|r| r.error.is_some() || !r.valid),
                        slip_kinds: (!slips.is_empty()).then(|| (slips.len(), parent.rule_slips().len())),
                        outcome,
                        action,
                    },
                ));
            }
            let mut w = parent.clone();
            let out = w.step(&t.action);
            if let Some(v) = &out.closed {
                attempts += 1;
                attempt_steps += v.steps as u64;
                if !v.success {
                    failed += 1;
                    failed_steps += v.steps as u64;
                }
            }
            worlds.insert(t.child, w);
        }
    }
    if decisions.is_empty() {
        return Err(Error::Usage(format!("run {run:?} logged no policy decision to fit")));
    }
    let mut profile = Profile::small();
    profile.name = name.into();
    let mut evidence = Vec::new();
    let frac = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    // Visits of each decision, in log order.
    let mut visits: BTreeMap<(u32, (u32, String)), Vec<&Decision>> = BTreeMap::new();
    for (task, d) in &decisions {
        visits.entry((*task, d.key.clone())).or_default().push(d);
    }
    // Misconceptions and one-off errors, from plain contexts (no failed call
    // to ignore, no slip to take: those take precedence over a
    // misconception). A key is persistent when every plain visit of it
    // erred (at least two) and one wrong action makes half of them or more
    // (one-off errors drawn on top of a misconception vary it; a one-off
    // error rarely repeats itself).
    let plain = |d: &Decision| !d.after_failure && d.slip_kinds.is_none();
    let is_err = |d: &Decision| matches!(d.outcome, Taken::Error(_));
    let mut persistent_keys = BTreeSet::new();
    for (key, vs) in &visits {
        let ps: Vec<&&Decision> = vs.iter().filter(|d| plain(d)).collect();
        if ps.len() < 2 || !ps.iter().all(|d| is_err(d)) {
            continue;
        }
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for d in &ps {
            *counts.entry(d.action.as_str()).or_default() += 1;
        }
        if counts.values().max().is_some_and(|&m| 2 * m >= ps.len()) {
            persistent_keys.insert(key.clone());
        }
    }
    // The rates: each key's first plain visit in a stage that has not gone
    // wrong is an unbiased draw (misconception or one-off error), and the
    // keys whose draw erred and that were visited again tell the two apart.
    let mut by_stage: BTreeMap<u32, (u64, u64, u64, u64)> = BTreeMap::new(); // first visits, errs, revisited errs, persistent
    for (key, vs) in &visits {
        let Some(i) = vs.iter().position(|d| plain(d) && !d.derailed) else { continue };
        let first = vs[i];
        let e = by_stage.entry(first.stage).or_default();
        e.0 += 1;
        if is_err(first) {
            e.1 += 1;
            if vs[i + 1..].iter().any(|d| plain(d)) {
                e.2 += 1;
                e.3 += u64::from(persistent_keys.contains(key));
            }
        }
    }
    // Derailed decisions: a misconception holds there too, so the first two
    // plain derailed visits of each key are solved for the two rates as for
    // blindness below (a misconception errs at both, a one-off error at each
    // with p_error_derailed); keys first met off the expert's path (a move
    // back after a wrong call) are often met only there.
    let (mut d_first, mut d_err, mut d_rev, mut d_rep) = (0u64, 0u64, 0u64, 0u64);
    let mut kinds = [0u64; 7];
    for (key, vs) in &visits {
        let ds: Vec<&&Decision> = vs.iter().filter(|d| plain(d) && d.derailed).collect();
        if let Some(first) = ds.first() {
            d_first += 1;
            if is_err(first) {
                d_err += 1;
                if let Some(next) = ds.get(1) {
                    d_rev += 1;
                    d_rep += u64::from(is_err(next));
                }
            }
        }
        if persistent_keys.contains(key) {
            continue;
        }
        for d in vs.iter().filter(|d| plain(d)) {
            if let Taken::Error(k) = d.outcome
                && !d.derailed
            {
                kinds[k] += 1;
            }
        }
    }
    let (firsts, errs, revisited, repeated) =
        by_stage.values().fold((0, 0, 0, 0), |a, e| (a.0 + e.0, a.1 + e.1, a.2 + e.2, a.3 + e.3));
    let repeat_share = frac(repeated, revisited);
    let p_persist = frac(errs, firsts) * repeat_share;
    // The slope over stages: least squares on each stage's own estimate,
    // weighted by its first visits, kept at zero or above.
    let pts: Vec<(f64, f64, f64)> = by_stage
        .iter()
        .filter(|(_, e)| e.0 > 0)
        .map(|(j, e)| (*j as f64, frac(e.1, e.0) * repeat_share, e.0 as f64))
        .collect();
    let wsum: f64 = pts.iter().map(|p| p.2).sum::<f64>().max(1e-9);
    let mx = pts.iter().map(|p| p.0 * p.2).sum::<f64>() / wsum;
    let my = pts.iter().map(|p| p.1 * p.2).sum::<f64>() / wsum;
    let sxx: f64 = pts.iter().map(|p| p.2 * (p.0 - mx).powi(2)).sum();
    let slope =
        if sxx > 0.0 { (pts.iter().map(|p| p.2 * (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx).max(0.0) } else { 0.0 };
    profile.p_persist_per_stage = round(slope);
    profile.p_persist = round((my - slope * mx).clamp(0.0, 1.0));
    evidence.push((
        "p_persist".into(),
        firsts,
        format!("first-visit errors {errs}/{firsts}, repeated at the next visit {repeated}/{revisited}"),
    ));
    evidence.push(("p_persist_per_stage".into(), pts.len() as u64, format!("slope over {} stage indices", pts.len())));
    let one_off = frac(errs, firsts) * (1.0 - repeat_share);
    profile.p_error = round((one_off / (1.0 - p_persist).max(1e-9)).clamp(0.0, 1.0));
    evidence.push(("p_error".into(), firsts, "first-visit errors that did not repeat".into()));
    let (i, r) = (frac(d_err, d_first), frac(d_rep, d_rev));
    let (m, q) = two_rates(i, r);
    profile.p_error_derailed = round(q);
    evidence.push((
        "p_error_derailed".into(),
        d_first,
        format!(
            "first derailed visits that erred {d_err}/{d_first}, erred again {d_rep}/{d_rev} (misconception share {:.3})",
            m
        ),
    ));
    // Blindness and ignoring, per stage: the first decision after a failed
    // call, and whether the next one ignored too.
    let mut stage_failures: BTreeMap<(u32, u32), Vec<&Decision>> = BTreeMap::new();
    for (task, d) in decisions.iter().filter(|(_, d)| d.after_failure) {
        stage_failures.entry((*task, d.stage)).or_default().push(d);
    }
    let (mut f_first, mut f_ign, mut f_rev, mut f_rep) = (0u64, 0u64, 0u64, 0u64);
    for ds in stage_failures.values() {
        f_first += 1;
        if ds[0].outcome == Taken::Ignored {
            f_ign += 1;
            if let Some(next) = ds.get(1) {
                f_rev += 1;
                f_rep += u64::from(next.outcome == Taken::Ignored);
            }
        }
    }
    // b = p_blind, q = p_ignore_failure (see `two_rates`).
    let (b, q) = two_rates(frac(f_ign, f_first), frac(f_rep, f_rev));
    profile.p_blind = round(b);
    profile.p_ignore_failure = round(q);
    evidence.push((
        "p_blind".into(),
        f_first,
        format!("stages whose first failed call was ignored {f_ign}/{f_first}, ignored again {f_rep}/{f_rev}"),
    ));
    evidence.push(("p_ignore_failure".into(), f_first, "the same two rates, solved for one-off ignoring".into()));
    // Rule slips at the decisions they bear on, first visits only: a stage
    // slips with p_rule_slip on one of the scenario's K slips, drawn
    // uniformly, so a decision m of them bear on shows a slipped move with
    // p_rule_slip * m / K, unless ignoring a failed call or a one-off error
    // (at the derailed rate once the stage has gone wrong) replaces it.
    let (mut s_n, mut s_slipped, mut s_weight) = (0u64, 0u64, 0.0);
    for vs in visits.values() {
        if let Some((m, k)) = vs[0].slip_kinds {
            s_n += 1;
            let d = vs[0];
            let kept = if d.after_failure { 1.0 - profile.p_ignore_failure } else { 1.0 }
                * (1.0 - if d.derailed { profile.p_error_derailed } else { profile.p_error });
            s_weight += m as f64 / k as f64 * kept;
            s_slipped += u64::from(vs[0].outcome == Taken::Slipped);
        }
    }
    profile.p_rule_slip = round(if s_weight > 0.0 { (s_slipped as f64 / s_weight).clamp(0.0, 1.0) } else { 0.0 });
    evidence.push((
        "p_rule_slip".into(),
        s_n,
        format!("slipped moves {s_slipped} at {s_n} decisions a slip bears on, over their share of the slips"),
    ));
    let total: u64 = kinds.iter().sum();
    if total > 0 {
        let w: Vec<u32> = kinds.iter().map(|&k| ((k * 1000 + total / 2) / total) as u32).collect();
        profile.weights = magma_models::policy::Weights {
            unparseable: w[0],
            invalid_tool_name: w[1],
            invalid_argument: w[2],
            unknown_object: w[3],
            missing_call: w[4],
            wrong_call: w[5],
            contradicting_text: w[6],
        };
    }
    Ok(Estimate {
        run: run.into(),
        profile,
        evidence,
        decisions: decisions.len() as u64,
        failed_attempt_steps_mean: frac(failed_steps, failed),
        attempt_steps_mean: frac(attempt_steps, attempts),
    })
}
