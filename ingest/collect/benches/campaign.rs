//! The cost of logging: the same magma-gen campaign (noisy-oracle:small,
//! oracle coach, B = 1, run seed 1) with its events written to a lake (MCAP
//! streamed, Parquet rows buffered, each batch of `BATCH_TASKS` tasks
//! committed, as `magma gen` does on one worker) against the same campaign
//! with its events discarded (`NullSink`), side by side. Two plans: the
//! benchmark plan's four symbolic scenarios (no physics: logging's largest
//! share) and one task of each of the seven scenarios.
//!
//! `cargo bench -p magma-collect --bench campaign -- --test` runs each variant
//! once; `bench/run.sh` does that under callgrind, collecting only inside the
//! two `variant_*` functions, to count their instructions.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use magma_collect::collect::TaskRun;
use magma_collect::generate::BATCH_TASKS;
use magma_collect::magma_gen::collect_magma_gen;
use magma_collect::plan::{Plan, PlannedTask};
use magma_lake::batch::{BatchWriter, EventSink, NullSink};
use magma_lake::lake::Lake;
use magma_lake::record::Recorder;
use magma_models::coach::Coach;
use magma_models::models::parse_coach;
use magma_models::models::parse_policy;
use magma_models::policy::Policy;
use magma_replay::{Data, TaskSpec};

const RUN: &str = "bench";
const SEED: u64 = 1;

struct Campaign {
    tasks: Vec<(PlannedTask, Arc<TaskSpec>)>,
    policy: Box<dyn Policy>,
    coach: Box<dyn Coach>,
}

impl Campaign {
    fn new(plan: Plan) -> Campaign {
        let tasks = plan
            .tasks()
            .into_iter()
            .map(|t| (t.clone(), Arc::new(t.spec(SEED, true, Data::embedded()).unwrap())))
            .collect();
        let policy = parse_policy("noisy-oracle:small").unwrap();
        let coach = parse_coach("oracle").unwrap().unwrap();
        Campaign { tasks, policy, coach }
    }

    /// Runs the tasks of one batch into `sink`; returns the transitions.
    fn batch(&self, chunk: &[(PlannedTask, Arc<TaskSpec>)], sink: &mut dyn EventSink) -> u64 {
        let mut n = 0;
        for (t, spec) in chunk {
            let mut rec = Recorder::new(RUN, t.index, sink);
            let mut tr = TaskRun::new(&mut rec, spec.clone(), SEED, self.policy.as_ref());
            collect_magma_gen(&mut tr, t, 1, Some(self.coach.as_ref())).unwrap();
            n += tr.stats.transitions;
        }
        n
    }
}

/// The benchmark plan (`bench/plans/symbolic.toml`) with `per_block` tasks per block.
fn symbolic_plan(per_block: u32) -> Plan {
    let mut plan = Plan::parse("symbolic.toml", include_str!("../../../bench/plans/symbolic.toml")).unwrap();
    for b in &mut plan.blocks {
        b.tasks = per_block;
    }
    plan
}

#[inline(never)]
fn variant_lake(c: &Campaign, root: &Path) -> u64 {
    let lake = Lake::create_or_open(root).unwrap();
    let mut n = 0;
    for (b, chunk) in c.tasks.chunks(BATCH_TASKS).enumerate() {
        let ids = chunk.iter().map(|(t, _)| t.index).collect();
        let mut w = BatchWriter::begin(&lake, RUN, &format!("batch-{b:06}"), ids).unwrap();
        n += c.batch(chunk, &mut w);
        w.commit().unwrap();
    }
    n
}

#[inline(never)]
fn variant_discard(c: &Campaign) -> u64 {
    c.tasks.chunks(BATCH_TASKS).map(|chunk| c.batch(chunk, &mut NullSink)).sum()
}

/// A fresh, empty lake directory.
fn fresh(root: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(root);
    root.to_path_buf()
}

fn bench(c: &mut Criterion) {
    let root = std::env::temp_dir().join(format!("magma-bench-campaign-{}", std::process::id()));
    for (name, plan) in [("symbolic", symbolic_plan(4)), ("seven_scenarios", Plan::round_robin(7))] {
        let camp = Campaign::new(plan);
        let mut g = c.benchmark_group(format!("campaign/{name}"));
        g.bench_function("lake_writer", |b| {
            b.iter_batched(|| fresh(&root), |r| black_box(variant_lake(&camp, &r)), BatchSize::PerIteration)
        });
        g.bench_function("events_discarded", |b| b.iter(|| black_box(variant_discard(&camp))));
        g.finish();
    }
    let _ = std::fs::remove_dir_all(&root);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(5));
    targets = bench
}
criterion_main!(benches);
