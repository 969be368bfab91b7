//! Unit tests of `world`.

use std::collections::BTreeMap;

use magma_schemas::ScenarioId;

use super::*;
use crate::testing::{generated, run_expert};

/// The episode as the state hash saw it before the binary encoding.
fn json_bytes(w: &World) -> Vec<u8> {
    with_episode!(w, s, e, _S => {
        let mut out = s.seed.to_le_bytes().to_vec();
        out.extend(serde_json::to_vec(&**e).unwrap());
        out
    })
}

#[test]
fn the_hash_is_a_function_of_exactly_the_json_state() {
    // Over every state of expert runs, and a replay of each, two states
    // have equal binary encodings exactly when their JSON encodings are
    // equal.
    let mut json_of: BTreeMap<Vec<u8>, Vec<u8>> = BTreeMap::new();
    let mut bin_of: BTreeMap<Vec<u8>, Vec<u8>> = BTreeMap::new();
    for id in ScenarioId::ALL {
        for seed in 0..3 {
            let spec = generated(id, seed, None, 20);
            let (_, actions, _) = run_expert(spec.clone());
            let mut w = World::new(spec.clone());
            let mut states = vec![w.clone()];
            for a in &actions {
                w.step(a);
                states.push(w.clone());
                // And a replay of the same state.
                states.push(replay(spec.clone(), &actions[..w.depth()]));
            }
            for s in states {
                let (j, b) = (json_bytes(&s), s.canonical_bytes());
                assert_eq!(s.hash(), crate::hash::hash_bytes(&b));
                assert_eq!(json_of.entry(b.clone()).or_insert_with(|| j.clone()), &j, "{id} seed {seed}");
                assert_eq!(bin_of.entry(j).or_insert(b.clone()), &b, "{id} seed {seed}");
            }
        }
    }
    assert!(json_of.len() > 100, "{} states", json_of.len());
}

#[test]
fn depth_counts_the_actions_folded() {
    for id in ScenarioId::ALL {
        let spec = generated(id, 0, None, 20);
        let (end, actions, _) = run_expert(spec.clone());
        assert_eq!(end.depth(), actions.len(), "{id}");
        for d in 0..actions.len() {
            assert_eq!(replay(spec.clone(), &actions[..d]).depth(), d, "{id}");
        }
    }
}
