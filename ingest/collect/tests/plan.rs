//! `data/plans/paper-180.toml` is the paper's protocol table: 180 tasks in
//! ten blocks with their target-step caps, and every task instance builds.

use magma_collect::plan::Plan;
use magma_replay::Data;

const PAPER_180: &str = include_str!("../../../data/plans/paper-180.toml");

#[test]
fn the_paper_plan_is_the_protocol_table_and_every_task_builds() {
    let plan = Plan::parse("data/plans/paper-180.toml", PAPER_180).unwrap();
    assert_eq!(plan.name, "paper-180");
    let expected: &[(&str, &str, Option<&str>, u32, u32)] = &[
        ("warehouse_simple", "warehouse_sorting", Some("simple"), 7, 12),
        ("warehouse_forbidden", "warehouse_sorting", Some("forbidden"), 8, 12),
        ("warehouse_category", "warehouse_sorting", Some("category"), 15, 12),
        ("coffee", "make_coffee", None, 15, 20),
        ("coffee_team", "make_coffee", Some("team"), 15, 20),
        ("delivery", "delivery", None, 30, 12),
        ("color_sorting", "color_sorting", None, 25, 20),
        ("color_sorting_clean_table", "color_sorting", Some("clean_table"), 5, 15),
        ("laundry", "laundry", None, 30, 20),
        ("press_buttons", "press_button", None, 30, 20),
    ];
    let got: Vec<(&str, &str, Option<&str>, u32, u32)> = plan
        .blocks
        .iter()
        .map(|b| (b.name.as_str(), b.scenario.name(), b.variant.as_deref(), b.tasks, b.steps_cap))
        .collect();
    assert_eq!(got, expected);
    assert!(plan.blocks.iter().all(|b| b.preset.is_none()));
    let tasks = plan.tasks();
    assert_eq!(tasks.len(), 180);
    let data = Data::embedded();
    for t in &tasks {
        let spec = t.spec(0, true, data).unwrap_or_else(|e| panic!("task {} ({}): {e}", t.index, t.block));
        assert_eq!(spec.scenario(), t.scenario, "task {}", t.index);
        assert!(spec.stages_len() > 0, "task {}", t.index);
    }
}

/// `check(plan, expected)`: task `i` of the plan is the `i`-th of the blocks
/// expanded in order, as (block, scenario).
fn check(plan: &Plan, expected: &[(&str, &str)]) {
    assert_eq!(plan.len() as usize, expected.len());
    let got: Vec<(String, String)> =
        (0..plan.len()).map(|i| plan.task(i)).map(|t| (t.block, t.scenario.name().to_string())).collect();
    let want: Vec<(String, String)> = expected.iter().map(|(b, s)| (b.to_string(), s.to_string())).collect();
    assert_eq!(got, want);
    assert!(plan.tasks().iter().enumerate().all(|(i, t)| t.index == i as u32));
}

#[test]
fn tasks_are_computed_one_at_a_time_from_the_blocks() {
    let text = "name = \"m\"\n[[block]]\nname = \"a\"\nscenario = \"laundry\"\ntasks = 2\nsteps_cap = 9\n\
                [[block]]\nname = \"r\"\nscenario = \"all\"\ntasks = 8\nsteps_cap = 20\n\
                [[block]]\nname = \"c\"\nscenario = \"make_coffee\"\nvariant = \"team\"\ntasks = 1\nsteps_cap = 20\n";
    let rr = [
        "warehouse_sorting",
        "make_coffee",
        "color_sorting",
        "laundry",
        "delivery",
        "press_button",
        "sorting",
        "warehouse_sorting",
    ];
    let mut expected = vec![("a", "laundry"), ("a", "laundry")];
    expected.extend(rr.iter().map(|s| ("r", *s)));
    expected.push(("c", "make_coffee"));
    check(&Plan::parse("m.toml", text).unwrap(), &expected);
    check(&Plan::round_robin(8), &rr.iter().map(|s| ("round-robin", *s)).collect::<Vec<_>>());
    // Ten million tasks in one block: any task on demand.
    let long = Plan::round_robin(10_000_000);
    assert_eq!(long.blocks.len(), 1);
    assert_eq!(long.task(9_999_999).scenario.name(), rr[9_999_999 % 7]);
    assert!(serde_json::to_string(&long).unwrap().len() < 200);
}
