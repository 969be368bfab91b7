//! Replay to a node at depth 18 three ways, side by side: (a) restore the
//! deepest checkpoint at or above it (`replay_from` over `checkpoints` of the
//! task's whole expert path, every stage start and every
//! `CHECKPOINT_EVERY`-th state into a stage) and fold the actions since,
//! (b) re-execute the node's actions live from the stage-start world held in
//! memory (clone and step, as a collector branches), (c) fold the whole path
//! from the task's root (`replay`). Each ends with the state hash, which
//! replay is checked against. The paths are expert runs of generated tasks
//! with at least 18 actions, symbolic and physics scenarios in separate
//! groups.
//!
//! `cargo bench -p magma-replay --bench checkpoint -- --test` runs each
//! variant once; `bench/run.sh` does that under callgrind, collecting only
//! inside the three `variant_*` functions, to count their instructions.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{Criterion, criterion_group, criterion_main};
use magma_replay::testing::{generated, run_expert};
use magma_replay::{
    CHECKPOINT_EVERY, Checkpoint, TaskSpec, World, checkpoints, replay, replay_from, scenario_info, stage_checkpoints,
};
use magma_schemas::{Action, ScenarioId};

/// The depth of the node replayed.
const DEPTH: usize = 18;
/// Tasks per scenario.
const TASKS: usize = 5;

struct Case {
    spec: Arc<TaskSpec>,
    /// The path from the root to the node.
    path: Vec<Action>,
    /// The checkpoints of the task's whole path (the node's and beyond).
    checkpoints: Vec<Checkpoint>,
    /// The stage-start world a live collector holds, and the actions since.
    live: World,
    since: Vec<Action>,
}

fn cases(physics: bool) -> Vec<Case> {
    let mut out = Vec::new();
    for id in ScenarioId::ALL.into_iter().filter(|&id| scenario_info(id).physics == physics) {
        let mut found = 0;
        for seed in 0..200 {
            if found == TASKS {
                break;
            }
            let spec = generated(id, seed, None, 24);
            let (_, actions, _) = run_expert(spec.clone());
            if actions.len() < DEPTH {
                continue;
            }
            let path = actions[..DEPTH].to_vec();
            let checkpoints = checkpoints(spec.clone(), &actions, CHECKPOINT_EVERY);
            let stage_start = stage_checkpoints(spec.clone(), &path).last().expect("the root is a checkpoint").depth();
            let live = replay(spec.clone(), &path[..stage_start]);
            let since = path[stage_start..].to_vec();
            assert_eq!(replay_from(&checkpoints, &path).hash(), replay(spec.clone(), &path).hash());
            out.push(Case { spec, path, checkpoints, live, since });
            found += 1;
        }
    }
    out
}

/// The depth of the deepest checkpoint at or above `depth`.
fn deepest(cps: &[Checkpoint], depth: usize) -> usize {
    cps.iter().map(Checkpoint::depth).filter(|&d| d <= depth).max().expect("the root is a checkpoint")
}

#[inline(never)]
fn variant_checkpoint(cases: &[Case]) {
    for c in cases {
        black_box(replay_from(&c.checkpoints, &c.path).hash());
    }
}

#[inline(never)]
fn variant_live(cases: &[Case]) {
    for c in cases {
        let mut w = c.live.clone();
        for a in &c.since {
            black_box(w.step(a));
        }
        black_box(w.hash());
    }
}

#[inline(never)]
fn variant_root(cases: &[Case]) {
    for c in cases {
        black_box(replay(c.spec.clone(), &c.path).hash());
    }
}

fn bench(c: &mut Criterion) {
    for physics in [false, true] {
        let cs = cases(physics);
        let since: usize = cs.iter().map(|c| c.since.len()).sum();
        let folded: usize = cs.iter().map(|c| DEPTH - deepest(&c.checkpoints, DEPTH)).sum();
        eprintln!(
            "replay_depth{DEPTH}/{}: {} tasks, {since} of {} actions since the stage start, {folded} since the deepest \
             checkpoint (every {CHECKPOINT_EVERY})",
            if physics { "physics" } else { "symbolic" },
            cs.len(),
            cs.len() * DEPTH
        );
        let mut g = c.benchmark_group(if physics { "replay_depth18/physics" } else { "replay_depth18/symbolic" });
        g.bench_function("checkpoint", |b| b.iter(|| variant_checkpoint(&cs)));
        g.bench_function("live", |b| b.iter(|| variant_live(&cs)));
        g.bench_function("root", |b| b.iter(|| variant_root(&cs)));
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
