//! The collectors as a closed set: one table of what each one takes (`--branching`,
//! a coach) and does (a rollout tree, re-execution of the coach's proposals), read
//! by validation, `run.json`, the dispatch and `--extend`. Adding a collector is
//! one variant, one row of [`Collector::properties`] and one arm of the dispatch
//! (`generate::collect_task`), which the compiler asks for.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A collector, by its `--collector` name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Collector {
    /// One rollout per task, no coach, no branching.
    Rollout,
    /// The paper's method: B samples at every expanded state, a coach's
    /// correction or recovery at each failed stage, re-executed.
    MagmaGen,
    /// Up to 10 retries of each failed subgoal, no coach.
    BestOfN,
    /// The privileged expert: B = 1 rollouts; B > 1 trees without a coach.
    Expert,
    /// Best-of-n with the small policy: the paper's No-Coaching ablation.
    NoCoach,
    /// Immediate replacement at the first visible error, then relaunch (10 attempts).
    Cleaner,
    /// One post-hoc, one-call repair of each failed rollout, never executed.
    Autotraj,
    /// Magma-gen with the coach's proposals kept as labels, not re-executed.
    NoReexec,
    /// `magma eval`'s recovery suite: one rollout from a perturbed state.
    Recovery,
}

/// Whether a collector takes a coach.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CoachRule {
    /// `--coach none` only.
    Forbidden,
    /// A coach (`oracle` by default); `none` is refused.
    Required,
    /// A coach by default (`oracle`), or `none`.
    Optional,
    /// Runs without one whatever `--coach` says (the ablation it is).
    Ignored,
}

/// What a collector takes and does.
#[derive(Clone, Copy, Debug)]
pub struct Properties {
    pub name: &'static str,
    pub coach: CoachRule,
    /// Takes `--branching` above 1.
    pub branching: bool,
    /// Runs the magma-gen expansion control (a rollout tree): always, or
    /// only at `--branching` above 1 (`tree_when_branching`).
    pub tree: bool,
    pub tree_when_branching: bool,
    /// The coach's proposals are executed (false: kept as labels, which
    /// `--extend` does not re-execute either).
    pub reexecutes: bool,
    /// Why `--branching` (or a coach) is refused, for the error line.
    pub note: &'static str,
}

const fn row(
    name: &'static str,
    coach: CoachRule,
    branching: bool,
    tree: bool,
    reexecutes: bool,
    note: &'static str,
) -> Properties {
    Properties { name, coach, branching, tree, tree_when_branching: false, reexecutes, note }
}

impl Collector {
    /// Every collector, in the order `--help` lists them.
    pub const ALL: [Collector; 9] = [
        Collector::Rollout,
        Collector::MagmaGen,
        Collector::BestOfN,
        Collector::Expert,
        Collector::NoCoach,
        Collector::Cleaner,
        Collector::Autotraj,
        Collector::NoReexec,
        Collector::Recovery,
    ];

    pub fn properties(self) -> Properties {
        use CoachRule::*;
        match self {
            Collector::Rollout => row("rollout", Forbidden, false, false, true, "it is 1"),
            Collector::MagmaGen => row("magma-gen", Optional, true, true, true, ""),
            Collector::BestOfN => row("best-of-n", Forbidden, false, false, true, "it retries instead"),
            Collector::Expert => Properties {
                tree_when_branching: true,
                ..row("expert", Forbidden, true, false, true, "it is the tree without one at --branching > 1")
            },
            Collector::NoCoach => {
                row("no-coach", Ignored, false, false, true, "best-of-n with the small policy: it retries instead")
            }
            Collector::Cleaner => row("cleaner", Required, false, false, true, "it is 1"),
            Collector::Autotraj => row("autotraj", Required, false, false, false, "it is 1"),
            Collector::NoReexec => row("no-reexec", Required, true, true, false, "it keeps coach proposals as labels"),
            Collector::Recovery => row("recovery", Forbidden, false, false, true, "magma eval's recovery suite"),
        }
    }

    pub fn name(self) -> &'static str {
        self.properties().name
    }

    /// The coach used when `--coach` is not given.
    pub fn default_coach(self) -> &'static str {
        match self.properties().coach {
            CoachRule::Required | CoachRule::Optional => "oracle",
            CoachRule::Forbidden | CoachRule::Ignored => "none",
        }
    }

    /// The coach the run uses given `--coach`: `none` for an ablation that
    /// ignores it.
    pub fn effective_coach(self, coach: &str) -> String {
        if self.properties().coach == CoachRule::Ignored { "none".into() } else { coach.into() }
    }

    /// Whether the collection runs the magma-gen expansion control.
    pub fn uses_tree(self, branching: u32) -> bool {
        let p = self.properties();
        p.tree || (p.tree_when_branching && branching > 1)
    }

    /// Checks `--branching` and `--coach` against the table; one line.
    pub fn check(self, branching: u32, coach: &str) -> Result<()> {
        let p = self.properties();
        let bad_branching = !p.branching && branching != 1;
        let bad_coach = match p.coach {
            CoachRule::Forbidden => coach != "none",
            CoachRule::Required => coach == "none",
            CoachRule::Optional | CoachRule::Ignored => false,
        };
        if !bad_branching && !bad_coach {
            return Ok(());
        }
        let (name, note) = (p.name, p.note);
        Err(Error::Usage(match p.coach {
            CoachRule::Forbidden if !p.branching => {
                format!("the {name} collector takes neither --branching ({note}) nor a coach (--coach none)")
            }
            CoachRule::Forbidden => format!("the {name} collector takes no coach (--coach none): {note}"),
            CoachRule::Required if !p.branching => {
                format!("the {name} collector takes no --branching (it is 1) and needs a coach (--coach oracle)")
            }
            CoachRule::Required => format!("the {name} collector needs a coach (--coach oracle): {note}"),
            CoachRule::Optional | CoachRule::Ignored => format!("the {name} collector takes no --branching ({note})"),
        }))
    }
}

impl fmt::Display for Collector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Collector {
    type Err = Error;

    fn from_str(s: &str) -> Result<Collector> {
        Collector::ALL.into_iter().find(|c| c.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Collector::ALL.iter().map(|c| c.name()).collect();
            Error::Usage(format!("unknown collector {s:?} (this build has: {})", names.join(", ")))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_serde_agrees_with_the_table() {
        for c in Collector::ALL {
            assert_eq!(c.name().parse::<Collector>().unwrap(), c);
            assert_eq!(serde_json::to_value(c).unwrap(), serde_json::json!(c.name()));
        }
        assert!("nope".parse::<Collector>().unwrap_err().to_string().contains("this build has: rollout, magma-gen"));
    }

    fn check(c: Collector, branching: u32, coach: &str, want: Option<&str>) {
        let got = c.check(branching, coach).err().map(|e| e.to_string());
        match (want, got) {
            (None, None) => {}
            (Some(w), Some(g)) => assert!(g.contains(w), "{c} B={branching} coach={coach}: {g}"),
            (w, g) => panic!("{c} B={branching} coach={coach}: wanted {w:?}, got {g:?}"),
        }
    }

    #[test]
    fn each_collector_takes_what_its_row_says() {
        use Collector::*;
        check(MagmaGen, 4, "oracle", None);
        check(MagmaGen, 4, "none", None);
        check(Rollout, 1, "none", None);
        check(Rollout, 2, "none", Some("takes neither --branching (it is 1)"));
        check(Rollout, 1, "oracle", Some("takes neither --branching"));
        check(BestOfN, 3, "none", Some("it retries instead"));
        check(Expert, 3, "none", None);
        check(Expert, 1, "oracle", Some("takes no coach"));
        check(Cleaner, 1, "none", Some("needs a coach"));
        check(Autotraj, 2, "oracle", Some("takes no --branching (it is 1)"));
        check(NoReexec, 2, "none", Some("keeps coach proposals as labels"));
        check(NoReexec, 2, "oracle", None);
        check(NoCoach, 1, "oracle", None);
        check(NoCoach, 2, "none", Some("takes no --branching"));
        check(Recovery, 1, "oracle", Some("recovery suite"));
        assert_eq!(NoCoach.effective_coach("oracle"), "none");
        assert_eq!(MagmaGen.effective_coach("none"), "none");
        assert!(Expert.uses_tree(2) && !Expert.uses_tree(1) && NoReexec.uses_tree(1) && !Cleaner.uses_tree(1));
        let defaults: Vec<&str> = Collector::ALL.iter().map(|c| c.default_coach()).collect();
        assert_eq!(defaults, ["none", "oracle", "none", "none", "none", "oracle", "oracle", "oracle", "none"]);
    }
}
