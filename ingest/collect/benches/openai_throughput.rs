//! Campaign throughput against a served model: a loopback stub that answers
//! every chat-completions request after a fixed delay, a campaign at several
//! `--concurrency` values, and the campaign's wall time against the ideal
//! `calls * delay / concurrency`. A ratio near 1 means the collector keeps
//! `concurrency` requests in flight; above 1 is overhead (simulation,
//! logging, commits, and the campaign's tail, where fewer tasks remain than
//! requests could be in flight). `in_flight`: the mean requests in flight
//! (sampled every 5 ms). `target`: whether the ratio is at most
//! 1.10, at the levels where calls >= 20 x concurrency (`-` elsewhere).
//!
//! `cargo bench -p magma-collect --bench openai_throughput` (or, without a
//! release build, `cargo test -p magma-collect --bench openai_throughput`).
//! Environment: `MAGMA_BENCH_DELAYS_MS` (default `50`; a comma list),
//! `MAGMA_BENCH_LEVELS` (default `1,2,4,8,16`), `MAGMA_BENCH_TASKS` (a
//! round-robin plan of this many tasks, default 32) or `MAGMA_BENCH_PLAN`
//! (a plan file, e.g. `data/plans/paper-180.toml`), `MAGMA_BENCH_COLLECTOR`
//! (default `rollout`; `magma-gen` uses the oracle coach, which sends
//! nothing), `MAGMA_BENCH_BRANCHING` (default 1), `MAGMA_BENCH_SERVERS`
//! (stubs in the pool, default 1) and `MAGMA_BENCH_BATCHING` (K: a reply
//! takes delay * (1 + held / K), a continuous-batching server's shape;
//! default 0, a fixed delay), `MAGMA_BENCH_SERIAL=1` (each stub serves one
//! request at a time, in arrival order, as llama.cpp's Python server does:
//! `ideal` is then `calls * delay / servers`, whatever the concurrency).
//! `ideal` assumes the fixed delay. `limits`: each endpoint's adaptive
//! in-flight limit at the campaign's end; `vs_c1`: wall time over the wall
//! time at concurrency 1 of the same delay (when that level ran first).

use std::time::{Duration, Instant};

use magma_collect::collector::Collector;
use magma_collect::generate::{GenConfig, run_collection};
use magma_collect::plan::Plan;
use magma_lake::Lake;
use magma_models::openai_stub::{Reply, Stub};
use serde_json::json;

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).ok().filter(|v| !v.trim().is_empty()).unwrap_or_else(|| default.to_string())
}

fn list(name: &str, default: &str) -> Vec<u64> {
    env_or(name, default).split(',').map(|v| v.trim().parse().expect("a number")).collect()
}

fn main() {
    let delays = list("MAGMA_BENCH_DELAYS_MS", "50");
    let levels = list("MAGMA_BENCH_LEVELS", "1,2,4,8,16");
    let collector: Collector = env_or("MAGMA_BENCH_COLLECTOR", "rollout").parse().expect("MAGMA_BENCH_COLLECTOR");
    let branching: u32 = env_or("MAGMA_BENCH_BRANCHING", "1").parse().expect("a number");
    let plan = match std::env::var("MAGMA_BENCH_PLAN") {
        Ok(p) => {
            // cargo runs benches from the package's directory.
            let path = std::path::Path::new(&p);
            let path = if path.exists() { path.to_path_buf() } else { std::path::Path::new("..").join(path) };
            let text = std::fs::read_to_string(&path).expect("the plan file");
            Plan::parse(&p, &text).expect("a plan")
        }
        Err(_) => Plan::round_robin(env_or("MAGMA_BENCH_TASKS", "32").parse().expect("a number")),
    };
    let servers: usize = env_or("MAGMA_BENCH_SERVERS", "1").parse().expect("a number");
    let batching: u64 = env_or("MAGMA_BENCH_BATCHING", "0").parse().expect("a number");
    let serial = env_or("MAGMA_BENCH_SERIAL", "0") == "1";
    let delay_ms = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    // The first tool with no arguments: a deterministic, quickly failing
    // turn, so every concurrency level makes the same calls. With
    // `batching` K, a reply takes delay * (1 + held / K), `held` the other
    // requests the server holds: continuous batching's shape.
    let stubs: Vec<Stub> = (0..servers)
        .map(|_| {
            let d = delay_ms.clone();
            let held = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
            let responder = move |_: usize, body: &serde_json::Value| {
                use std::sync::atomic::Ordering::SeqCst;
                let others = held.fetch_add(1, SeqCst);
                let base = d.load(SeqCst) as f64;
                let ms = if batching > 0 { base * (1.0 + others as f64 / batching as f64) } else { base };
                std::thread::sleep(Duration::from_secs_f64(ms / 1000.0));
                held.fetch_sub(1, SeqCst);
                let name = body["tools"][0]["function"]["name"].as_str().unwrap_or("x").to_string();
                Reply::ToolCall { content: String::new(), name, arguments: json!({}) }
            };
            if serial { Stub::start_serial(responder) } else { Stub::start(responder) }
        })
        .collect();
    let urls: Vec<String> = stubs.iter().map(Stub::base_url).collect();
    let spec = format!("openai:{}#bench", urls.join(","));
    let received = || stubs.iter().map(|s| s.received().len()).sum::<usize>();
    let root = std::env::temp_dir().join(format!("magma-bench-openai-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let lake = Lake::create_or_open(&root).expect("lake");
    println!(
        "{} ({} tasks), {collector}, B = {branching}, {servers} server(s){}{}",
        plan.name,
        plan.len(),
        if batching > 0 { format!(", batching: latency x (1 + held / {batching})") } else { String::new() },
        if serial { ", each serving one request at a time" } else { "" }
    );
    println!(
        "{:>8} {:>11} {:>6} {:>9} {:>9} {:>6} {:>7} {:>9} {:>8} {:>6}  limits",
        "delay_ms", "concurrency", "calls", "wall_s", "ideal_s", "ratio", "target", "in_flight", "calls/s", "vs_c1"
    );
    let mut seen = 0;
    for &delay in &delays {
        delay_ms.store(delay, std::sync::atomic::Ordering::SeqCst);
        let mut wall_c1 = None;
        for &concurrency in &levels {
            let cfg = GenConfig {
                run: format!("d{delay}-c{concurrency}"),
                collector,
                plan: plan.clone(),
                seed: 1,
                policy: spec.clone(),
                injection: true,
                branching,
                coach: collector.default_coach().into(),
                simuser: "template".into(),
                concurrency: concurrency as usize,
                batch_tasks: magma_collect::generate::BATCH_TASKS,
            };
            let t0 = Instant::now();
            // The requests in flight, sampled every 5 ms: how full the budget was.
            let running = std::sync::atomic::AtomicBool::new(true);
            let (wall, busy) = std::thread::scope(|s| {
                let sampler = s.spawn(|| {
                    let (mut sum, mut n) = (0usize, 0usize);
                    while running.load(std::sync::atomic::Ordering::SeqCst) {
                        sum += magma_models::pool::scheduler().snapshot().in_flight;
                        n += 1;
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    sum as f64 / n.max(1) as f64
                });
                run_collection(&lake, &cfg, 1, false, &|_, _| {}).expect("campaign");
                let wall = t0.elapsed().as_secs_f64();
                running.store(false, std::sync::atomic::Ordering::SeqCst);
                (wall, sampler.join().expect("sampler"))
            });
            let calls = received() - seen;
            seen += calls;
            let capacity = if serial { servers.min(concurrency as usize) } else { concurrency as usize };
            let ideal = calls as f64 * delay as f64 / 1000.0 / capacity as f64;
            let limits: Vec<String> = magma_models::pool::scheduler()
                .endpoint_limits()
                .into_iter()
                .filter(|(u, _)| urls.contains(u))
                .map(|(_, l)| l.to_string())
                .collect();
            let target = match (calls as u64 >= 20 * concurrency, wall / ideal <= 1.10) {
                (false, _) => "-",
                (true, true) => "met",
                (true, false) => "missed",
            };
            println!(
                "{delay:>8} {concurrency:>11} {calls:>6} {wall:>9.3} {ideal:>9.3} {:>6.2} {target:>7} {busy:>9.1} {:>8.1} {:>6} \
                 {}",
                wall / ideal,
                calls as f64 / wall,
                wall_c1.map_or("-".to_string(), |w: f64| format!("{:.2}", wall / w)),
                limits.join(",")
            );
            if concurrency == 1 {
                wall_c1 = Some(wall);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}
