//! Transitions per second of the one transition function, per scenario,
//! symbolic and physics scenarios in separate groups. Each iteration replays
//! a fixed expert action script from the task start (the same work replay
//! does), so the number is per transition including stage bookkeeping.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use magma_replay::testing::{generated, run_expert};
use magma_replay::{TaskSpec, World, scenario_info};
use magma_schemas::{Action, ScenarioId};

fn scripts(id: ScenarioId) -> Vec<(Arc<TaskSpec>, Vec<Action>)> {
    (0..4)
        .map(|seed| {
            let spec = generated(id, seed, None, 20);
            let (_, actions, _) = run_expert(spec.clone());
            (spec, actions)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    for physics in [false, true] {
        let mut g = c.benchmark_group(if physics { "transitions/physics" } else { "transitions/symbolic" });
        for id in ScenarioId::ALL.into_iter().filter(|&id| scenario_info(id).physics == physics) {
            let s = scripts(id);
            let n: usize = s.iter().map(|(_, a)| a.len()).sum();
            g.throughput(Throughput::Elements(n as u64));
            g.bench_function(id.name(), |b| {
                b.iter(|| {
                    for (spec, actions) in &s {
                        let mut w = World::new(spec.clone());
                        for a in actions {
                            black_box(w.step(a));
                        }
                        black_box(w.hash());
                    }
                })
            });
        }
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
