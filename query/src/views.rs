//! The views every session has, as SQL files in `query/sql/`, registered in
//! this order (later views read earlier ones). Each file's header says what
//! it computes; `tests/views.rs` pins each on a hand-built tree.

/// (name, body) of each view.
pub const VIEWS: &[(&str, &str)] = &[
    ("subtree_success", include_str!("../sql/subtree_success.sql")),
    ("selected", include_str!("../sql/selected.sql")),
    ("stage_progress", include_str!("../sql/stage_progress.sql")),
    ("stage_coverage", include_str!("../sql/stage_coverage.sql")),
    ("proposals", include_str!("../sql/proposals.sql")),
    ("budget", include_str!("../sql/budget.sql")),
];

/// The view names.
pub fn view_names() -> Vec<&'static str> {
    VIEWS.iter().map(|(n, _)| *n).collect()
}
