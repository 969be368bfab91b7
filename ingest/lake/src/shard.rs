//! Shards: `magma gen --shard K/N` collects one part of a plan, so that N
//! processes (a Slurm job array, a Kubernetes indexed job) fill one run
//! without talking to each other.
//!
//! The partition is of batches, not of processes' time: batch `b` (tasks
//! `b * batch_tasks ..`) belongs to shard `b mod N`, and the run batch (the
//! `run_started` event) to shard 0. A batch's content depends on its tasks
//! alone, so each shard writes exactly the files the one-process run writes
//! for those batches, and the union of the N shards is that run, file for
//! file. Round robin over batches spreads the plan's blocks (grouped by
//! scenario) over the shards.
//!
//! `--shard auto` takes the index and the count from the scheduler:
//! Slurm's `SLURM_ARRAY_TASK_ID` placed in its array by
//! `SLURM_ARRAY_TASK_MIN`, `SLURM_ARRAY_TASK_STEP` and
//! `SLURM_ARRAY_TASK_COUNT` (so `--array=1-4` and `--array=0-3` both give
//! shards 0..3), or Kubernetes' `JOB_COMPLETION_INDEX` with `MAGMA_SHARD_COUNT`
//! (Kubernetes exposes no variable holding the job's completion count).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Bound on N: a shard's lock and its batches are found by its index.
pub const SHARDS_MAX: u32 = 100_000;
/// The variable that carries a Kubernetes indexed job's `completions`.
pub const COUNT_ENV: &str = "MAGMA_SHARD_COUNT";
/// The partition rule, as `shards.json` records it.
pub const RULE: &str = "batch b to shard b mod count; the run batch to shard 0";

/// Shard `index` (0-based) of `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// `K/N` with `0 <= K < N`, or `auto` (from `env`, see the module
    /// comment). One-line usage errors.
    pub fn parse(text: &str, env: &dyn Fn(&str) -> Option<String>) -> Result<Shard> {
        if text == "auto" {
            return Shard::from_env(env);
        }
        let bad = |why: String| Error::Usage(format!("--shard {text:?}: {why}"));
        let (k, n) = text.split_once('/').ok_or_else(|| bad("expected K/N (shard K of N, K from 0) or auto".into()))?;
        let number = |s: &str, what: &str| {
            s.trim()
                .parse::<u32>()
                .map_err(|_| bad(format!("{what} {s:?} is not a whole number (expected K/N or auto)")))
        };
        Shard::new(number(k, "K")?, number(n, "N")?).map_err(bad)
    }

    /// Shard `index` of `count`, or why that is no shard.
    pub fn new(index: u32, count: u32) -> std::result::Result<Shard, String> {
        if count == 0 || count > SHARDS_MAX {
            return Err(format!("N must be 1..={SHARDS_MAX}, got {count}"));
        }
        if index >= count {
            return Err(format!("K counts from 0: shards of {count} are 0..={}, got {index}", count - 1));
        }
        Ok(Shard { index, count })
    }

    /// The shard the scheduler's variables name (Slurm array, Kubernetes
    /// indexed job), or a one-line refusal when they name none.
    pub fn from_env(env: &dyn Fn(&str) -> Option<String>) -> Result<Shard> {
        let slurm = env("SLURM_ARRAY_TASK_ID");
        let k8s = env("JOB_COMPLETION_INDEX");
        let bad = |why: String| Error::Usage(format!("--shard auto: {why}"));
        let num = |name: &str| -> Result<Option<u64>> {
            match env(name) {
                None => Ok(None),
                Some(v) => {
                    v.trim().parse::<u64>().map(Some).map_err(|_| bad(format!("{name}={v:?} is not a whole number")))
                }
            }
        };
        let need = |name: &str| num(name)?.ok_or_else(|| bad(format!("{name} is not set")));
        let shard = match (slurm.is_some(), k8s.is_some()) {
            (true, true) => {
                return Err(bad(
                    "both SLURM_ARRAY_TASK_ID and JOB_COMPLETION_INDEX are set; give --shard K/N".to_string()
                ));
            }
            (true, false) => {
                let id = need("SLURM_ARRAY_TASK_ID")?;
                let min = need("SLURM_ARRAY_TASK_MIN")?;
                let max = need("SLURM_ARRAY_TASK_MAX")?;
                let count = need("SLURM_ARRAY_TASK_COUNT")?;
                let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1);
                // The array must be an even range for an index to be a
                // position in it (`--array=1,2,7` is not).
                let even = step > 0
                    && count > 0
                    && min.checked_add((count - 1).saturating_mul(step)) == Some(max)
                    && id >= min
                    && id <= max
                    && (id - min) % step == 0;
                if !even {
                    return Err(bad(format!(
                        "the Slurm array (ids {min}..={max}, step {step}, {count} tasks) is not an even range holding \
                         task {id}; submit --array=0-{} or give --shard K/N",
                        count.saturating_sub(1)
                    )));
                }
                ((id - min) / step, count)
            }
            (false, true) => {
                let index = need("JOB_COMPLETION_INDEX")?;
                let count = num(COUNT_ENV)?.ok_or_else(|| {
                    bad(format!(
                        "JOB_COMPLETION_INDEX is set but {COUNT_ENV} is not: set it to the job's spec.completions \
                         (Kubernetes exposes no variable with it)"
                    ))
                })?;
                (index, count)
            }
            (false, false) => {
                return Err(bad(format!(
                    "no job array variables are set (SLURM_ARRAY_TASK_ID, or JOB_COMPLETION_INDEX with {COUNT_ENV}); \
                     give --shard K/N"
                )));
            }
        };
        let (index, count) = (u32::try_from(shard.0).unwrap_or(u32::MAX), u32::try_from(shard.1).unwrap_or(u32::MAX));
        Shard::new(index, count).map_err(bad)
    }

    /// Whether batch number `b` is this shard's.
    pub fn owns(&self, b: usize) -> bool {
        b % self.count as usize == self.index as usize
    }

    /// Whether the batch named `batch` is this shard's: the run batch is
    /// shard 0's, `batch-NNNNNN` by its number, and any other (an
    /// extension, written by `gen --extend`, which holds the whole run)
    /// no shard's.
    pub fn owns_batch(&self, batch: &str) -> bool {
        if batch == "run" {
            return self.index == 0;
        }
        batch_number(batch).is_some_and(|b| self.owns(b))
    }
}

/// The number of a plan batch's name (`batch-000012` is 12).
pub fn batch_number(batch: &str) -> Option<usize> {
    let digits = batch.strip_prefix("batch-")?;
    (!digits.is_empty() && digits.bytes().all(|c| c.is_ascii_digit())).then(|| digits.parse().ok()).flatten()
}

/// What `runs/RUN/shards.json` holds: the partition every shard of the run
/// agreed to, written once by the first.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Partition {
    pub count: u32,
    pub rule: String,
}

impl Partition {
    pub fn of(shard: Shard) -> Partition {
        Partition { count: shard.count, rule: RULE.to_string() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env_of<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |name| vars.iter().find(|(k, _)| *k == name).map(|(_, v)| v.to_string())
    }

    /// `--shard text` under `vars`: the shard, or the error's text.
    fn check(text: &str, vars: &[(&str, &str)], want: std::result::Result<(u32, u32), &str>) {
        let got = Shard::parse(text, &env_of(vars)).map(|s| (s.index, s.count)).map_err(|e| e.to_string());
        match (&got, want) {
            (Ok(g), Ok(w)) => assert_eq!(*g, w, "{text} {vars:?}"),
            (Err(g), Err(w)) => {
                assert!(g.contains(w), "{text} {vars:?}: {g:?} lacks {w:?}");
                assert!(!g.contains('\n'), "{g:?}");
            }
            _ => panic!("{text} {vars:?}: got {got:?}, want {want:?}"),
        }
    }

    #[test]
    fn shards_parse_from_the_flag_and_refuse_what_names_no_shard() {
        check("0/4", &[], Ok((0, 4)));
        check("3/4", &[], Ok((3, 4)));
        check("0/1", &[], Ok((0, 1)));
        check("5/4", &[], Err("shards of 4 are 0..=3, got 5"));
        check("4/4", &[], Err("shards of 4 are 0..=3, got 4"));
        check("0/0", &[], Err("N must be 1..=100000, got 0"));
        check("1/0", &[], Err("N must be 1..=100000, got 0"));
        check("abc", &[], Err("expected K/N"));
        check("a/4", &[], Err("K \"a\" is not a whole number"));
        check("-1/4", &[], Err("K \"-1\" is not a whole number"));
        check("1/4/2", &[], Err("N \"4/2\" is not a whole number"));
        check("0/100001", &[], Err("N must be 1..=100000"));
    }

    #[test]
    fn auto_reads_the_slurm_array_or_the_kubernetes_index() {
        let slurm = |id: &'static str, min: &'static str, max: &'static str, count: &'static str| {
            vec![
                ("SLURM_ARRAY_TASK_ID", id),
                ("SLURM_ARRAY_TASK_MIN", min),
                ("SLURM_ARRAY_TASK_MAX", max),
                ("SLURM_ARRAY_TASK_COUNT", count),
            ]
        };
        check("auto", &slurm("0", "0", "3", "4"), Ok((0, 4)));
        check("auto", &slurm("3", "0", "3", "4"), Ok((3, 4)));
        // --array=1-4: the ids count from 1, the shards from 0.
        check("auto", &slurm("1", "1", "4", "4"), Ok((0, 4)));
        check("auto", &slurm("4", "1", "4", "4"), Ok((3, 4)));
        // --array=1-7:2
        let mut stepped = slurm("5", "1", "7", "4");
        stepped.push(("SLURM_ARRAY_TASK_STEP", "2"));
        check("auto", &stepped, Ok((2, 4)));
        // --array=1,2,7 (no even range), and a missing or garbled variable.
        check("auto", &slurm("2", "1", "7", "3"), Err("is not an even range holding task 2"));
        check("auto", &slurm("2", "0", "3", "x"), Err("SLURM_ARRAY_TASK_COUNT=\"x\" is not a whole number"));
        check("auto", &[("SLURM_ARRAY_TASK_ID", "2")], Err("SLURM_ARRAY_TASK_MIN is not set"));
        check("auto", &[("JOB_COMPLETION_INDEX", "2"), (COUNT_ENV, "5")], Ok((2, 5)));
        check("auto", &[("JOB_COMPLETION_INDEX", "5"), (COUNT_ENV, "5")], Err("shards of 5 are 0..=4, got 5"));
        check("auto", &[("JOB_COMPLETION_INDEX", "2")], Err("MAGMA_SHARD_COUNT is not"));
        check("auto", &[], Err("no job array variables are set"));
        let mut both = slurm("0", "0", "3", "4");
        both.push(("JOB_COMPLETION_INDEX", "1"));
        check("auto", &both, Err("both SLURM_ARRAY_TASK_ID and JOB_COMPLETION_INDEX are set"));
        // A count alone is no shard.
        check("auto", &[(COUNT_ENV, "4")], Err("no job array variables are set"));
    }

    #[test]
    fn every_batch_has_exactly_one_shard() {
        let check = |count: u32, batches: &[&str], want: &[Option<u32>]| {
            for (b, w) in batches.iter().zip(want) {
                let owners: Vec<u32> = (0..count).filter(|&k| Shard::new(k, count).unwrap().owns_batch(b)).collect();
                assert_eq!(owners, w.iter().copied().collect::<Vec<_>>(), "{b} of {count}");
            }
        };
        let names = ["run", "batch-000000", "batch-000001", "batch-000005", "batch-000006", "extend-ab12", "batch-x"];
        check(1, &names, &[Some(0), Some(0), Some(0), Some(0), Some(0), None, None]);
        check(3, &names, &[Some(0), Some(0), Some(1), Some(2), Some(0), None, None]);
        check(4, &names, &[Some(0), Some(0), Some(1), Some(1), Some(2), None, None]);
    }
}
