//! The paper's Table 2 (`data/paper/table2.toml`, embedded) and our runs'
//! numbers beside it, for runs of the paper's plan (`paper-180`).

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::{Value, json};

use crate::error::{Error, Result};

/// The embedded copy of `data/paper/table2.toml`.
pub const TABLE2_TOML: &str = include_str!("../../../data/paper/table2.toml");

/// The plan the paper's numbers were collected on.
pub const PAPER_PLAN: &str = "paper-180";

/// One collector's column of the paper's Table 2.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct PaperColumn {
    pub large_calls: i64,
    pub small_calls: i64,
    pub transitions: i64,
    pub coverage: f64,
    /// `None` for a column the paper derives without a yield (Expert:
    /// the failed rollouts AutoTraj repairs).
    pub positives: Option<i64>,
    /// The line of the paper's text the table is at.
    pub line: u32,
}

#[derive(Deserialize)]
struct PaperFile {
    collection: BTreeMap<String, PaperColumn>,
}

/// The paper's columns by collector name.
pub fn paper_table2() -> Result<BTreeMap<String, PaperColumn>> {
    toml::from_str::<PaperFile>(TABLE2_TOML)
        .map(|f| f.collection)
        .map_err(|e| Error::Usage(format!("data/paper/table2.toml: {}", e.to_string().replace('\n', " "))))
}

/// Which of the paper's two models a logged model stands in for: the 20B
/// (the coach, and the expert policy of the baselines) or the 4B rollout
/// policy. The stand-ins say it in their names; a served model's size is
/// not known from its name, so its calls are counted apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tier {
    Large,
    Small,
}

pub fn tier(model: &str) -> Option<Tier> {
    if model == "oracle-coach" || model.ends_with(":large") {
        Some(Tier::Large)
    } else if model.ends_with(":small") {
        Some(Tier::Small)
    } else {
        None
    }
}

/// What one run measured, in the paper's rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Ours {
    pub large_calls: i64,
    pub small_calls: i64,
    pub other_calls: i64,
    pub transitions: i64,
    pub coverage: Option<f64>,
    pub positives: i64,
}

/// The comparison of one run with the paper's column for its collector:
/// rows of (label, ours, the paper's), as display text.
pub fn comparison(run: &str, collector: &str, ours: &Ours, paper: &PaperColumn) -> Value {
    let pct = |c: Option<f64>| c.map_or("-".to_string(), |c| format!("{:.2}%", 100.0 * c));
    let mut rows = vec![
        json!(["20B calls", ours.large_calls.to_string(), paper.large_calls.to_string()]),
        json!(["4B rollout calls", ours.small_calls.to_string(), paper.small_calls.to_string()]),
    ];
    if ours.other_calls > 0 {
        rows.push(json!(["calls of served models (size unknown)", ours.other_calls.to_string(), "-"]));
    }
    rows.extend([
        json!(["simulator transitions", ours.transitions.to_string(), paper.transitions.to_string()]),
        json!(["stage coverage", pct(ours.coverage), pct(Some(paper.coverage))]),
        json!([
            "positive examples",
            ours.positives.to_string(),
            paper.positives.map_or_else(|| "-".to_string(), |p| p.to_string())
        ]),
    ]);
    json!({ "run": run, "collector": collector, "line": paper.line, "rows": rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_table_has_the_four_collectors_of_the_paper() {
        let t = paper_table2().unwrap();
        let names: Vec<&str> = t.keys().map(String::as_str).collect();
        assert_eq!(names, ["autotraj", "best-of-n", "cleaner", "expert", "magma-gen"]);
        let g = &t["magma-gen"];
        assert_eq!((g.large_calls, g.small_calls, g.transitions, g.positives), (3585, 5012, 7581, Some(3769)));
        assert_eq!(t["expert"].positives, None);
        assert_eq!(g.coverage, 0.7756);
        assert_eq!(t["autotraj"].transitions, 6133);
    }

    #[test]
    fn models_are_sorted_into_the_papers_two_sizes_by_their_stand_in_names() {
        let check = |model: &str, expected: Option<Tier>| assert_eq!(tier(model), expected, "{model}");
        check("noisy-oracle:small", Some(Tier::Small));
        check("noisy-oracle:large", Some(Tier::Large));
        check("oracle-coach", Some(Tier::Large));
        check("Qwen/Qwen3-4B", None);
    }
}
