//! Unit tests of `magma_gen`.

use super::*;

fn leaf(id: u64, ancestry: &[&str]) -> Leaf {
    let spec = magma_replay::testing::preset(magma_schemas::ScenarioId::PressButton, "even_first", 0, false);
    let node =
        NodeRef { id, world: magma_replay::World::new(spec), depth: 0, messages: Vec::new(), message_ids: Vec::new() };
    Leaf { node, ancestry: ancestry.iter().map(|s| s.to_string()).collect() }
}

fn ids(v: &[Leaf]) -> Vec<u64> {
    v.iter().map(|l| l.node.id).collect()
}

#[test]
fn release_prefers_distant_ancestries_and_down_samples_near_identical_leaves() {
    let (p2, p4, p6) = ("press_button(id=\"b2\")", "press_button(id=\"b4\")", "press_button(id=\"b6\")");
    // 1 and 2 share everything; 3 branched off after the first press, 4
    // at the very start.
    let mut pool = vec![leaf(1, &[p2, p4, p6]), leaf(2, &[p2, p4, p6]), leaf(3, &[p2, p6, p4]), leaf(4, &[p4, p2, p6])];
    let mut released = Vec::new();
    assert_eq!(ids(&release(&mut pool, &mut released, RELEASE_MAX, false)), vec![1, 4]);
    assert_eq!(ids(&release(&mut pool, &mut released, RELEASE_MAX, false)), vec![3]);
    // Only a near-identical leaf is left: released only when relaxed.
    assert!(release(&mut pool, &mut released, RELEASE_MAX, false).is_empty());
    assert_eq!(ids(&release(&mut pool, &mut released, RELEASE_MAX, true)), vec![2]);
    assert!(pool.is_empty());
}

#[test]
fn the_signature_keeps_accepted_calls_only() {
    use magma_schemas::{Feedback, chat::render_raw};
    let spec = magma_replay::testing::preset(magma_schemas::ScenarioId::PressButton, "even_first", 0, false);
    let w = magma_replay::World::new(spec);
    let node = NodeRef { id: 0, world: w, depth: 0, messages: Vec::new(), message_ids: Vec::new() };
    let step = |a: Action, fb: Option<Feedback>| {
        let outcome = StepOutcome { valid: true, error: None, feedback: fb, closed: None };
        Rc::new(Step { parent: node.clone(), action: a, outcome, child: node.clone() })
    };
    let press = Action::call("", "press_button", json!({"id": "b2"}));
    let path = vec![
        step(Action::text("Understood."), None),
        step(press.clone(), Some(Feedback::ok("pressed"))),
        step(Action::call("", "press_button", json!({"button": "b2"})), Some(Feedback::error("bad_args", "no"))),
        step(Action::Malformed { raw: render_raw(&press)[..5].to_string() }, Some(Feedback::error("format", "no"))),
    ];
    assert_eq!(signature(&path), vec!["press_button(id=\"b2\")".to_string()]);
}
