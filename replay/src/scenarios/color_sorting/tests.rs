//! Unit tests of Color Sorting.

use super::exec::*;
use super::generator::*;
use super::*;

fn setup() -> Setup {
    layout(&["green".to_string(), "yellow".to_string()], &mut Rng::new(PRESET_LAYOUT_SEED))
}

fn iface(s: &Setup) -> Interface {
    Interface::identity(&ColorSorting::tools(), ColorSorting::attribute_names(), &ColorSorting::entity_names(s))
}

fn counts(g: u32, y: u32) -> BTreeMap<String, u32> {
    BTreeMap::from([("green".to_string(), g), ("yellow".to_string(), y)])
}

fn get() -> CanonCall {
    CanonCall::new(GET, &[])
}
fn take(n: &str) -> CanonCall {
    CanonCall::new(TAKE, &[("name", json!(n))])
}
fn put(c: &str) -> CanonCall {
    CanonCall::new(PUT, &[("color", json!(c))])
}

/// A world with `rule` stored and a store request of `counts` issued.
fn world_with(rule: Request, c: BTreeMap<String, u32>) -> (World, Goal, Interface) {
    let s = setup();
    let mut w = ColorSorting::init(&s);
    ColorSorting::instruct(&mut w, &rule);
    let g = ColorSorting::instruct(&mut w, &Request::Store { counts: c });
    (w, g, iface(&s))
}

#[test]
fn layout_is_in_reach_and_separated() {
    for seed in 0..50 {
        let s = layout(&["red".to_string(), "blue".to_string()], &mut Rng::new(seed));
        assert_eq!(s.cubes.len(), 6);
        for (i, a) in s.cubes.iter().enumerate() {
            assert!((a.x_m * a.x_m + a.z_m * a.z_m).sqrt() < REACH_M);
            for b in &s.cubes[i + 1..] {
                assert!(((a.x_m - b.x_m).powi(2) + (a.z_m - b.z_m).powi(2)).sqrt() >= CUBE_SEPARATION_M - 1e-6);
            }
        }
    }
}

#[test]
fn priority_blocks_the_second_color_until_the_first_is_done() {
    let (mut w, g, i) = world_with(Request::SetPriority { first: "green".into(), then: "yellow".into() }, counts(1, 2));
    let mut p = PerturbState::default();
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    assert!(!ColorSorting::valid_call(&w, &g, &p, &take("yellow_cube_1")));
    assert!(ColorSorting::valid_call(&w, &g, &p, &take("green_cube_1")));
    ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_1"), &i);
    assert!(ColorSorting::valid_call(&w, &g, &p, &put("green")));
    ColorSorting::execute(&mut w, &g, &mut p, &put("green"), &i);
    assert_eq!(w.table.contents("green_box"), vec!["green_cube_1".to_string()]);
    assert!(ColorSorting::valid_call(&w, &g, &p, &take("yellow_cube_1")));
    ColorSorting::execute(&mut w, &g, &mut p, &take("yellow_cube_1"), &i);
    assert!(!ColorSorting::valid_call(&w, &g, &p, &put("green")), "a yellow cube into the green box");
    ColorSorting::execute(&mut w, &g, &mut p, &put("yellow"), &i);
    assert!(!ColorSorting::valid_call(&w, &g, &p, &take("green_cube_2")), "green count is met");
}

#[test]
fn alternation_rejects_two_of_a_color_in_a_row_while_both_remain() {
    let (mut w, g, i) = world_with(Request::SetAlternate, counts(1, 2));
    let mut p = PerturbState::default();
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    ColorSorting::execute(&mut w, &g, &mut p, &take("yellow_cube_1"), &i);
    ColorSorting::execute(&mut w, &g, &mut p, &put("yellow"), &i);
    assert!(!ColorSorting::valid_call(&w, &g, &p, &take("yellow_cube_2")), "yellow twice while green remains");
    assert!(ColorSorting::valid_call(&w, &g, &p, &take("green_cube_1")));
    ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_1"), &i);
    ColorSorting::execute(&mut w, &g, &mut p, &put("green"), &i);
    assert!(ColorSorting::valid_call(&w, &g, &p, &take("yellow_cube_2")));
    ColorSorting::execute(&mut w, &g, &mut p, &take("yellow_cube_2"), &i);
    ColorSorting::execute(&mut w, &g, &mut p, &put("yellow"), &i);
    assert!(ColorSorting::check(&w, &g, "Done.", &i).satisfied);
}

#[test]
fn put_after_a_failed_grasp_is_invalid_and_the_cube_resettles() {
    let (mut w, g, i) = world_with(Request::SetPriority { first: "green".into(), then: "yellow".into() }, counts(1, 0));
    let mut p = PerturbState::new(vec![Perturbation::new(PerturbFamily::GraspFailure, "green_cube_1", 1, 0, 1)]);
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    let before = w.table.bodies["green_cube_1"].pos;
    let fb = ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_1"), &i);
    assert_eq!(fb.code, "grasp_failed");
    assert!(w.held.is_none());
    let after = w.table.bodies["green_cube_1"].pos;
    assert!(Table::distance([after[0] - before[0], 0.0, after[2] - before[2]]) < 0.01, "{before:?} -> {after:?}");
    assert!(after[1] < CUBE_HALF_M + 0.005, "resettled on the table: {after:?}");
    assert!(!ColorSorting::valid_call(&w, &g, &p, &put("green")));
    assert_eq!(ColorSorting::execute(&mut w.clone(), &g, &mut p.clone(), &put("green"), &i).code, "nothing_held");
    // Retrying the grasp is the valid recovery, and it succeeds now.
    assert!(ColorSorting::valid_call(&w, &g, &p, &take("green_cube_1")));
    assert_eq!(ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_1"), &i).code, "ok");
}

#[test]
fn missed_detection_hides_the_cube_from_k() {
    let (mut w, g, i) = world_with(Request::SetAlternate, counts(1, 0));
    let mut p = PerturbState::new(vec![Perturbation::new(PerturbFamily::MissedDetection, "green_cube_1", 1, 0, 1)]);
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    assert!(!w.observed.contains_key("green_cube_1"));
    assert_eq!(
        ColorSorting::execute(&mut w.clone(), &g, &mut p.clone(), &take("green_cube_1"), &i).status,
        magma_schemas::FeedbackStatus::Error
    );
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    assert!(w.observed.contains_key("green_cube_1"));
}

#[test]
fn unreachable_cube_fails_and_is_restored_next_stage() {
    let s = setup();
    let mut w = ColorSorting::init(&s);
    let g = ColorSorting::instruct(&mut w, &Request::Store { counts: counts(1, 0) });
    w.displaced.insert("green_cube_2".into(), w.table.bodies["green_cube_2"].pos);
    w.table.push_out_of_reach("green_cube_2", UNREACHABLE_DISTANCE_M);
    let i = iface(&s);
    let mut p = PerturbState::default();
    ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
    let fb = ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_2"), &i);
    assert_eq!(fb.code, "unreachable");
    assert!(!ColorSorting::valid_call(&w, &g, &p, &take("green_cube_2")), "retrying a known unreachable cube");
    w.restore_displaced();
    assert!(w.table.reachable("green_cube_2"));
}

/// The physics decides where a slipped cube ends up: its pose is exactly
/// what rapier computes for the early release, and the feedback and box
/// contents follow that landing.
#[test]
fn slip_landing_is_decided_by_physics() {
    let mut outcomes = BTreeSet::new();
    // Far from the box (lands on the table) and right in front of it
    // (the early release may still drop it inside).
    for (x, z) in [(0.1, -0.4), (0.3, 0.25)] {
        let mut s = setup();
        if let Some(c) = s.cubes.iter_mut().find(|c| c.name == "green_cube_1") {
            (c.x_m, c.z_m) = (x, z);
        }
        let mut w = ColorSorting::init(&s);
        let g = ColorSorting::instruct(&mut w, &Request::Store { counts: counts(1, 0) });
        let i = iface(&s);
        let mut p = PerturbState::new(vec![Perturbation::new(PerturbFamily::Slip, "green_cube_1", 1, 0, 2)]);
        ColorSorting::execute(&mut w, &g, &mut p, &get(), &i);
        ColorSorting::execute(&mut w, &g, &mut p, &take("green_cube_1"), &i);
        let held = w.held.clone().unwrap();
        let mut expected = w.table.clone();
        let (at, vel) = w.slip_release("green_box", &held.body).unwrap();
        let landing = expected.release("green_cube_1", held.body.clone(), at, vel);
        let fb = ColorSorting::execute(&mut w, &g, &mut p, &put("green"), &i);
        assert_eq!(w.table, expected, "the world holds rapier's rest poses");
        assert_eq!(fb.code, "slipped");
        let inside = landing.container.as_deref() == Some("green_box");
        assert_eq!(w.table.contents("green_box").contains(&"green_cube_1".to_string()), inside);
        assert_eq!(fb.text.contains("fell into green_box"), inside, "{}", fb.text);
        assert_eq!(w.stage.placed.contains(&"green_cube_1".to_string()), inside);
        assert_eq!(ColorSorting::check(&w, &g, "done", &i).satisfied, inside);
        outcomes.insert(inside);
    }
    assert_eq!(outcomes.len(), 2, "a far slip lands on the table, a near one in the box");
}

#[test]
fn perturb_keeps_enough_reachable_cubes() {
    for seed in 0..300 {
        let s = setup();
        let mut w = ColorSorting::init(&s);
        let g = ColorSorting::instruct(&mut w, &Request::Store { counts: counts(2, 2) });
        let ps = ColorSorting::perturb(&mut w, &g, &mut Rng::new(seed));
        for c in ["green", "yellow"] {
            let n = w.loose_of(c).iter().filter(|n| w.table.reachable(n)).count();
            assert!(n >= 2, "seed {seed}: {ps:?}");
        }
    }
}
