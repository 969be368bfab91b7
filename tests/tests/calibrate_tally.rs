//! The calibration's in-memory tallies count what the SQL views count: for
//! every collector a calibration target may name, the tally of a collection
//! equals the views' numbers over the lake the same collection writes
//! (stages planned, reached and completed, transitions, positive examples,
//! model calls by role), so the fit and `magma metrics` share one meaning
//! of each statistic.

use magma_collect::calibrate::{LABEL_FREE, collection_config, tally};
use magma_collect::generate::{Models, run_collection};
use magma_collect::plan::Plan;
use magma_lake::Lake;
use magma_query::metrics::run_stats;
use magma_query::{LakeSession, SessionOptions};

#[test]
fn tallies_equal_the_views_for_every_label_free_collector() {
    let dir = std::env::temp_dir().join(format!("magma-tally-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let lake = Lake::create_or_open(&dir).unwrap();
    let plan = Plan::round_robin(21);
    let mut runs = Vec::new();
    for (i, &c) in LABEL_FREE.iter().enumerate() {
        let policy = if i % 2 == 0 { "noisy-oracle:small" } else { "noisy-oracle:large" };
        let mut cfg = collection_config(c, plan.clone(), 5, policy);
        cfg.run = c.to_string();
        cfg.batch_tasks = 7;
        run_collection(&lake, &cfg, 2, false, &|_, _| {}).unwrap();
        let models = Models::parse(&cfg.effective().unwrap()).unwrap();
        runs.push((cfg.run.clone(), tally(&cfg, &models, &plan.tasks()).unwrap()));
    }
    let session = LakeSession::open(&dir, &SessionOptions::default()).unwrap();
    let names: Vec<String> = runs.iter().map(|r| r.0.clone()).collect();
    for (s, (run, t)) in run_stats(&session, &names).unwrap().iter().zip(&runs) {
        assert_eq!(&s.run, run);
        assert_eq!(s.tasks as u64, t.tasks, "{run}");
        assert_eq!(s.stages_planned as u64, t.stages_planned, "{run}");
        assert_eq!(s.stages_reached as u64, t.stages_reached, "{run}");
        assert_eq!(s.stages_completed as u64, t.stages_completed, "{run}");
        assert_eq!(s.transitions as u64, t.transitions, "{run}");
        assert_eq!(s.positives as u64, t.positives, "{run}");
        let mut by_role = std::collections::BTreeMap::new();
        for ((role, _), n) in &s.calls {
            *by_role.entry(role.clone()).or_insert(0u64) += *n as u64;
        }
        assert_eq!(by_role, t.calls, "{run}");
        assert!(t.positives > 0 && t.stages_reached > 0, "{run}: an empty collection proves nothing");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
