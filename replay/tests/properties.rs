//! Determinism properties over many seeds of every scenario: live and replay
//! agree hash for hash, a snapshot restored and continued equals the straight
//! run, replay from checkpoints (stage starts, and every k actions into a
//! stage) equals replay from the root at every depth, the state hash is
//! stable and tells states apart, two runs are byte-equal, and interface
//! randomization never changes the latent task. Action scripts mix the expert with seeded mistakes so the
//! error paths are exercised too. A failure prints its scenario and seed.

use std::sync::Arc;

use magma_replay::testing::generated;
use magma_replay::{CHECKPOINT_EVERY, Rng, TaskSpec, World, checkpoints, replay, replay_from, stage_checkpoints};
use magma_schemas::{Action, ParamType, ScenarioId, ToolCall};
use serde_json::{Map, Value, json};

const STEPS_MAX: usize = 400;

fn seeds(id: ScenarioId) -> std::ops::Range<u64> {
    match id {
        ScenarioId::ColorSorting | ScenarioId::Laundry | ScenarioId::Sorting => 0..12,
        _ => 0..40,
    }
}

/// A seeded mistake of the kinds a weak policy makes.
fn mistake(spec: &TaskSpec, rng: &mut Rng) -> Action {
    let names: Vec<String> = spec.interface().names.values().cloned().collect();
    let tools = spec.surface_tools();
    match rng.below(4) {
        0 => Action::Malformed { raw: "<tool_call>{\"name\": ".into() },
        1 => Action::text("Done."),
        _ => {
            let t = rng.pick(&tools).clone();
            let mut args = Map::new();
            for p in &t.params {
                let v = match p.ty {
                    ParamType::Str if !names.is_empty() => json!(rng.pick(&names)),
                    ParamType::Str => json!("thing"),
                    ParamType::Int => json!(rng.range(1, 4)),
                    ParamType::ListStr => json!([rng.pick(&names).clone()]),
                    ParamType::DictStr => json!({rng.pick(&names).clone(): rng.pick(&names).clone()}),
                };
                args.insert(p.name.clone(), v);
            }
            if rng.chance(0.1) {
                args.insert("bogus".into(), Value::Bool(true));
            }
            Action::Turn { text: String::new(), call: Some(ToolCall { name: t.name, arguments: args }) }
        }
    }
}

/// Plays a noisy expert; returns the actions and the hash after each.
fn noisy_run(spec: Arc<TaskSpec>, seed: u64) -> (World, Vec<Action>, Vec<magma_schemas::StateHash>) {
    let mut rng = Rng::derived(seed, "noisy", 0);
    let mut w = World::new(spec.clone());
    let (mut actions, mut hashes) = (Vec::new(), Vec::new());
    while !w.done() && actions.len() < STEPS_MAX {
        let a = if rng.chance(0.2) { mistake(&spec, &mut rng) } else { w.expert_action() };
        w.step(&a);
        actions.push(a);
        hashes.push(w.hash());
    }
    (w, actions, hashes)
}

#[test]
fn live_and_replay_hashes_agree() {
    for id in ScenarioId::ALL {
        for seed in seeds(id) {
            let spec = generated(id, seed, None, 20);
            let (_, actions, hashes) = noisy_run(spec.clone(), seed);
            let mut rng = Rng::new(seed);
            for _ in 0..4 {
                let i = rng.below(actions.len());
                let r = replay(spec.clone(), &actions[..=i]);
                assert_eq!(r.hash(), hashes[i], "{id} seed {seed}: replay of {} actions differs", i + 1);
            }
            // And the full fold, step by step.
            let mut r = World::new(spec.clone());
            for (i, a) in actions.iter().enumerate() {
                r.step(a);
                assert_eq!(r.hash(), hashes[i], "{id} seed {seed} step {i}");
            }
        }
    }
}

#[test]
fn snapshot_restore_equals_straight_run() {
    for id in ScenarioId::ALL {
        for seed in seeds(id) {
            let spec = generated(id, seed, None, 20);
            let (straight, actions, _) = noisy_run(spec.clone(), seed);
            let k = Rng::new(seed ^ 0x5eed).below(actions.len());
            let mut w = World::new(spec.clone());
            for a in &actions[..k] {
                w.step(a);
            }
            let mut restored = w.clone();
            drop(w);
            for a in &actions[k..] {
                restored.step(a);
            }
            assert_eq!(restored.hash(), straight.hash(), "{id} seed {seed} snapshot at {k}");
            assert_eq!(restored.canonical_bytes(), straight.canonical_bytes(), "{id} seed {seed}");
        }
    }
}

#[test]
fn replay_from_a_stage_checkpoint_equals_replay_from_the_root() {
    for id in ScenarioId::ALL {
        for seed in seeds(id) {
            let spec = generated(id, seed, None, 20);
            let (_, actions, hashes) = noisy_run(spec.clone(), seed);
            let cps = stage_checkpoints(spec.clone(), &actions);
            assert_eq!(cps[0].depth(), 0, "{id} seed {seed}: the root is a checkpoint");
            let stages: Vec<u32> = cps.iter().map(|c| c.stage()).collect();
            assert!(stages.windows(2).all(|w| w[0] < w[1]), "{id} seed {seed}: one checkpoint per stage {stages:?}");
            assert!(cps.iter().all(|c| c.stage_steps() == 0), "{id} seed {seed}");
            for i in 0..actions.len() {
                let w = replay_from(&cps, &actions[..=i]);
                assert_eq!(w.hash(), hashes[i], "{id} seed {seed}: replay from a checkpoint to depth {}", i + 1);
            }
            assert_eq!(replay_from(&cps, &[]).hash(), World::new(spec.clone()).hash(), "{id} seed {seed}");
        }
    }
}

#[test]
fn replay_from_dense_checkpoints_equals_replay_from_the_root_at_every_depth() {
    for id in ScenarioId::ALL {
        for seed in seeds(id) {
            let spec = generated(id, seed, None, 20);
            let (_, actions, hashes) = noisy_run(spec.clone(), seed);
            for every in [1, 3, CHECKPOINT_EVERY] {
                let cps = checkpoints(spec.clone(), &actions, every);
                let depths: Vec<usize> = cps.iter().map(|c| c.depth()).collect();
                assert!(depths.windows(2).all(|w| w[0] < w[1]), "{id} seed {seed}: depths {depths:?}");
                // Each is a world the fold reached: its depth, stage and steps are those of the straight run.
                for c in &cps {
                    let straight = replay(spec.clone(), &actions[..c.depth()]);
                    assert_eq!(c.restore().hash(), straight.hash(), "{id} seed {seed}: checkpoint at {}", c.depth());
                    assert_eq!(c.restore().depth(), c.depth());
                    assert!(c.stage_steps().is_multiple_of(every), "{id} seed {seed}: every {every}");
                }
                // Every stage start is among them.
                let starts = stage_checkpoints(spec.clone(), &actions);
                assert!(starts.iter().all(|s| depths.contains(&s.depth())), "{id} seed {seed}: every {every}");
                for (i, h) in hashes.iter().enumerate() {
                    let d = i + 1;
                    let w = replay_from(&cps, &actions[..d]);
                    assert_eq!(w.hash(), *h, "{id} seed {seed}: every {every}, depth {d}");
                    assert_eq!(w.depth(), d, "{id} seed {seed}");
                    let from = depths.iter().rev().find(|&&x| x <= d).unwrap();
                    assert!(d - from < every as usize || w.done(), "{id} seed {seed}: {d} folded from {from}");
                }
            }
        }
    }
}

#[test]
fn the_state_hash_is_stable_and_tells_states_apart() {
    use std::collections::BTreeMap;
    // Every state of many runs: equal hashes exactly when the canonical
    // encodings are equal, and the hash is blake3 of that encoding.
    let mut by_hash: BTreeMap<magma_schemas::StateHash, Vec<u8>> = BTreeMap::new();
    let mut states = 0;
    for id in ScenarioId::ALL {
        for seed in seeds(id).take(6) {
            let spec = generated(id, seed, None, 20);
            let (_, actions, hashes) = noisy_run(spec.clone(), seed);
            let mut w = World::new(spec.clone());
            for (a, h) in actions.iter().zip(&hashes) {
                w.step(a);
                let bytes = w.canonical_bytes();
                assert_eq!(w.hash(), *h, "{id} seed {seed}: the same world, the same hash");
                assert_eq!(w.clone().hash(), *h, "{id} seed {seed}: a clone has the hash");
                let h3 = blake3::hash(&bytes);
                assert_eq!(&h.0[..], &h3.as_bytes()[..16], "{id} seed {seed}");
                states += 1;
                if let Some(prev) = by_hash.insert(*h, bytes.clone()) {
                    assert_eq!(prev, bytes, "{id} seed {seed}: two states, one hash");
                }
            }
        }
    }
    // Along one path every step changes the state (a trace record or a
    // verdict is added), and runs differ by task: all states are distinct.
    assert_eq!(by_hash.len(), states);
    // The same task under another seed, or with another interface, is another state.
    let a = World::new(generated(ScenarioId::WarehouseSorting, 1, None, 20));
    let b = World::new(generated(ScenarioId::WarehouseSorting, 2, None, 20));
    assert_ne!(a.hash(), b.hash());
}

#[test]
fn actions_read_back_from_json_replay_to_the_logged_hashes() {
    // The lake logs actions as JSON and replays what it reads back: the
    // hash must not see how an action reached the world.
    for id in ScenarioId::ALL {
        for seed in seeds(id).take(6) {
            let spec = generated(id, seed, None, 20);
            let (_, actions, hashes) = noisy_run(spec.clone(), seed);
            let text = serde_json::to_string(&actions).unwrap();
            let back: Vec<Action> = serde_json::from_str(&text).unwrap();
            assert_eq!(back, actions);
            let mut w = World::new(spec.clone());
            for (i, a) in back.iter().enumerate() {
                w.step(a);
                assert_eq!(w.hash(), hashes[i], "{id} seed {seed} step {i}");
            }
        }
    }
}

#[test]
fn two_runs_are_byte_equal() {
    for id in ScenarioId::ALL {
        for seed in seeds(id).take(6) {
            let a = generated(id, seed, None, 20);
            let b = generated(id, seed, None, 20);
            assert_eq!(
                serde_json::to_vec(&a.to_json()).unwrap(),
                serde_json::to_vec(&b.to_json()).unwrap(),
                "{id} seed {seed}: spec"
            );
            let (wa, _, ha) = noisy_run(a, seed);
            let (wb, _, hb) = noisy_run(b, seed);
            assert_eq!(ha, hb, "{id} seed {seed}");
            assert_eq!(wa.canonical_bytes(), wb.canonical_bytes(), "{id} seed {seed}");
        }
    }
}

#[test]
fn spec_round_trips_through_json() {
    for id in ScenarioId::ALL {
        for seed in 0..8 {
            let spec = generated(id, seed, None, 20);
            // Through text, as the lake stores it: floats must come back exactly.
            let text = serde_json::to_string(&spec.to_json()).unwrap();
            let back: TaskSpec = serde_json::from_str(&text).unwrap();
            assert_eq!(*spec, back, "{id}");
            let (a, _, _) = magma_replay::testing::run_expert(spec.clone());
            let (b, _, _) = magma_replay::testing::run_expert(Arc::new(back));
            assert_eq!(a.hash(), b.hash(), "{id}");
        }
    }
}

#[test]
fn interface_randomization_keeps_the_latent_task() {
    for id in ScenarioId::ALL {
        for seed in seeds(id).take(8) {
            let spec = generated(id, seed, None, 20);
            let plain = Arc::new(spec.with_identity_interface());
            let (wa, _, _) = magma_replay::testing::run_expert(spec.clone());
            let (wb, _, _) = magma_replay::testing::run_expert(plain.clone());
            assert_eq!(wa.verdicts(), wb.verdicts(), "{id} seed {seed}");
            assert_eq!(wa.latent(), wb.latent(), "{id} seed {seed}");
        }
    }
}

#[test]
fn different_seeds_give_different_interfaces() {
    for id in ScenarioId::ALL {
        let distinct: std::collections::BTreeSet<String> =
            (0..10).map(|s| serde_json::to_string(generated(id, s, None, 20).interface()).unwrap()).collect();
        assert!(distinct.len() > 1, "{id}: interface randomization drew one interface for ten seeds");
    }
}

#[test]
fn missing_feedback_executes_but_reports_nothing() {
    use magma_replay::PerturbFamily;
    use magma_schemas::FeedbackStatus;
    let mut silent = 0;
    for seed in 0..40 {
        let mut w = World::new(generated(ScenarioId::Laundry, seed, None, 20));
        while !w.done() {
            let missing = w.perturbations().iter().any(|p| p.family == PerturbFamily::MissingFeedback);
            let before = w.hash();
            let out = w.step(&w.expert_action());
            if let Some(fb) = out.feedback.filter(|f| f.status == FeedbackStatus::Silent) {
                assert!(missing, "seed {seed}: silent feedback without the perturbation");
                assert!(fb.text.is_empty());
                assert_ne!(w.hash(), before, "seed {seed}: the call must still execute");
                silent += 1;
            }
        }
        assert!(w.verdicts().iter().all(|v| v.success), "seed {seed}: {:?}", w.verdicts());
    }
    assert!(silent > 0, "no missing feedback in 40 laundry tasks");
}
