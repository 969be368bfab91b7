//! Campaign throughput against a served model: a loopback stub that answers
//! every chat-completions request after a fixed delay, a rollout campaign
//! at several `--concurrency` values, and the campaign's wall time against
//! the ideal `calls * delay / concurrency`. A ratio near 1 means the
//! collector keeps `concurrency` requests in flight; above 1 is overhead
//! (simulation, logging, commits, and batches whose last tasks run alone).
//!
//! `cargo bench -p magma-ingest --bench openai_throughput` (or, without a
//! release build, `cargo test -p magma-ingest --bench openai_throughput`).
//! `MAGMA_BENCH_DELAY_MS` and `MAGMA_BENCH_TASKS` change the defaults.

use std::time::{Duration, Instant};

use magma_ingest::Lake;
use magma_ingest::generate::{GenConfig, run_collection};
use magma_ingest::openai_stub::{Reply, Stub};
use magma_ingest::plan::Plan;
use serde_json::json;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() {
    let delay_ms = env_or("MAGMA_BENCH_DELAY_MS", 50);
    let tasks = env_or("MAGMA_BENCH_TASKS", 32) as u32;
    let delay = Duration::from_millis(delay_ms);
    // The first tool with no arguments: a deterministic, quickly failing
    // turn, so every concurrency level makes the same calls.
    let stub = Stub::start(move |_, body| {
        let name = body["tools"][0]["function"]["name"].as_str().unwrap_or("x").to_string();
        Reply::Delay(delay, Box::new(Reply::ToolCall { content: String::new(), name, arguments: json!({}) }))
    });
    let spec = format!("openai:{}#bench", stub.base_url());
    let root = std::env::temp_dir().join(format!("magma-bench-openai-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let lake = Lake::create_or_open(&root).expect("lake");
    println!("{tasks} tasks, reply delay {delay_ms} ms");
    println!("{:>11} {:>6} {:>9} {:>9} {:>6}", "concurrency", "calls", "wall_s", "ideal_s", "ratio");
    let mut seen = 0;
    for concurrency in [1usize, 2, 4, 8, 16] {
        let cfg = GenConfig {
            run: format!("c{concurrency}"),
            collector: "rollout".into(),
            plan: Plan::round_robin(tasks),
            seed: 1,
            policy: spec.clone(),
            injection: true,
            branching: 1,
            coach: "none".into(),
            simuser: "template".into(),
            concurrency,
            batch_tasks: magma_ingest::generate::BATCH_TASKS,
        };
        let t0 = Instant::now();
        run_collection(&lake, &cfg, 1, false, &|_, _| {}).expect("campaign");
        let wall = t0.elapsed().as_secs_f64();
        let calls = stub.received().len() - seen;
        seen += calls;
        let ideal = calls as f64 * delay.as_secs_f64() / concurrency as f64;
        println!("{concurrency:>11} {calls:>6} {wall:>9.3} {ideal:>9.3} {:>6.2}", wall / ideal);
    }
    let _ = std::fs::remove_dir_all(&root);
}
