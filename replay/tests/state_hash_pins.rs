//! The state hash is part of every lake: `replay verify` compares replayed
//! hashes with logged ones. This pins, per scenario, one digest of the hash
//! of every state along the expert paths of generated tasks (seeds 0 to 3),
//! so a change of a world's representation that changes a hashed byte (a
//! field reordered, a shared part serialized differently) fails here, not
//! in a user's old lake.

use magma_replay::World;
use magma_replay::testing::{generated, run_expert};
use magma_schemas::ScenarioId;

fn digest_of_paths(scenario: ScenarioId) -> String {
    let mut all = blake3::Hasher::new();
    for seed in 0..4 {
        let spec = generated(scenario, seed, None, 20);
        let (_, actions, _) = run_expert(spec.clone());
        let mut w = World::new(spec);
        all.update(w.hash().hex().as_bytes());
        for a in &actions {
            w.step(a);
            all.update(w.hash().hex().as_bytes());
        }
    }
    all.finalize().to_hex()[..32].to_string()
}

#[test]
fn state_hashes_along_expert_paths_are_pinned() {
    let got: Vec<(ScenarioId, String)> = ScenarioId::ALL.iter().map(|&s| (s, digest_of_paths(s))).collect();
    // Taken on 2026-12-16 (lake format 2) before the worlds shared their
    // unchanging parts behind `Arc`; the sharing must not change them.
    // Retaken on 2026-12-17 (lake format 4) for the recovery allowance: a
    // perturbed stage's budget grew by one step, so the five scenarios with
    // perturbations changed and the two without (Warehouse Sorting, Press
    // Button) kept their digests.
    let want = [
        (ScenarioId::WarehouseSorting, "3ca927fc55e9155c2a0a8cd84fe8cc73"),
        (ScenarioId::MakeCoffee, "2a3936b3ec4113b743498cc5a8c78c5b"),
        (ScenarioId::ColorSorting, "90975fef04643630b53de316e762a428"),
        (ScenarioId::Laundry, "e920599ad23cc5a9bf7e6a1c5446dd8f"),
        (ScenarioId::Delivery, "df3b00905548bb7e9cebf9a98fd892e8"),
        (ScenarioId::PressButton, "fb38f475f74392ea6d13abd49e06c92e"),
        (ScenarioId::Sorting, "29ea255ee519909fee28dd995f93725a"),
    ];
    let want: Vec<(ScenarioId, String)> = want.iter().map(|&(s, d)| (s, d.to_string())).collect();
    assert_eq!(got, want);
}
