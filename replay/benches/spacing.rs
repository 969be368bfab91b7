//! How far apart checkpoints should be: replay to every node of a path
//! (depths 1 to 18 of expert runs of generated tasks, the tasks of the
//! `checkpoint` bench) from `checkpoints` taken every k actions into a stage,
//! for several k and for stage starts only, each replay ending with the
//! state hash. The time per node falls with k (fewer transitions folded
//! since the checkpoint) while the memory held grows (about one world per k
//! actions); the memory is printed at start, as the number of worlds held
//! and the size of their canonical encoding (a proxy for their heap size).
//!
//! `cargo bench -p magma-replay --bench spacing -- --test` runs each once;
//! under callgrind, collect inside `variant_spacing` and filter one id, e.g.
//! `--toggle-collect='*variant_spacing*' EXE --test replay_spacing/physics/k4`.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{Criterion, criterion_group, criterion_main};
use magma_replay::testing::{generated, run_expert};
use magma_replay::{Checkpoint, TaskSpec, checkpoints, replay_from, scenario_info};
use magma_schemas::{Action, ScenarioId};

const DEPTH: usize = 18;
const TASKS: usize = 5;
/// The spacings compared; `u32::MAX` is stage starts only.
const SPACINGS: [u32; 6] = [1, 2, 3, 4, 8, u32::MAX];

fn paths(physics: bool) -> Vec<(Arc<TaskSpec>, Vec<Action>)> {
    let mut out = Vec::new();
    for id in ScenarioId::ALL.into_iter().filter(|&id| scenario_info(id).physics == physics) {
        let mut found = 0;
        for seed in 0..200 {
            if found == TASKS {
                break;
            }
            let spec = generated(id, seed, None, 24);
            let (_, actions, _) = run_expert(spec.clone());
            if actions.len() >= DEPTH {
                out.push((spec, actions[..DEPTH].to_vec()));
                found += 1;
            }
        }
    }
    out
}

#[inline(never)]
fn variant_spacing(cases: &[(Vec<Checkpoint>, Vec<Action>)]) {
    for (cps, path) in cases {
        for d in 1..=path.len() {
            black_box(replay_from(cps, &path[..d]).hash());
        }
    }
}

fn name(k: u32) -> String {
    if k == u32::MAX { "stage".into() } else { format!("k{k}") }
}

fn bench(c: &mut Criterion) {
    for physics in [false, true] {
        let kind = if physics { "physics" } else { "symbolic" };
        let ps = paths(physics);
        let mut g = c.benchmark_group(format!("replay_spacing/{kind}"));
        for k in SPACINGS {
            let cases: Vec<(Vec<Checkpoint>, Vec<Action>)> =
                ps.iter().map(|(spec, path)| (checkpoints(spec.clone(), path, k), path.clone())).collect();
            let held: usize = cases.iter().map(|(cps, _)| cps.len()).sum();
            let bytes: usize =
                cases.iter().flat_map(|(cps, _)| cps.iter().map(|c| c.restore().canonical_bytes().len())).sum();
            let folded: usize = cases
                .iter()
                .map(|(cps, path)| {
                    (1..=path.len())
                        .map(|d| d - cps.iter().map(Checkpoint::depth).filter(|&x| x <= d).max().unwrap())
                        .sum::<usize>()
                })
                .sum();
            eprintln!(
                "replay_spacing/{kind}/{}: {} tasks x {DEPTH} nodes: {held} checkpoints held ({:.1} per task, {} KiB \
                 encoded), {folded} transitions folded",
                name(k),
                cases.len(),
                held as f64 / cases.len() as f64,
                bytes / 1024
            );
            g.bench_function(name(k), |b| b.iter(|| variant_spacing(&cases)));
        }
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
