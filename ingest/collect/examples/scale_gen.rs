//! `magma gen --collector magma-gen --plan PLAN --jobs 1` without the CLI
//! (so without DataFusion in the build): the same `run_collection` call on
//! a fresh lake, for the scale row of `bench/run.sh`, timed by
//! `/usr/bin/time`. Prints the transitions written.
//!
//! Usage: scale_gen LAKE PLAN

use magma_collect::generate::{GenConfig, run_collection};
use magma_collect::plan::Plan;
use magma_lake::lake::Lake;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, lake, plan] = args.as_slice() else { panic!("usage: scale_gen LAKE PLAN") };
    let text = std::fs::read_to_string(plan).expect("plan");
    let cfg = GenConfig {
        run: "scale".into(),
        collector: magma_collect::collector::Collector::MagmaGen,
        plan: Plan::parse(plan, &text).expect("plan"),
        seed: 0,
        policy: "noisy-oracle:small".into(),
        injection: true,
        branching: 1,
        coach: "oracle".into(),
        simuser: "template".into(),
        concurrency: 1,
        batch_tasks: magma_collect::generate::BATCH_TASKS,
    };
    cfg.validate().expect("config");
    let lake = Lake::create_or_open(std::path::Path::new(lake)).expect("lake");
    let r = run_collection(&lake, &cfg, 1, false, &|_, _| {}).expect("collection");
    println!("{} tasks, {} transitions", r.tasks, r.transitions);
}
