//! Unit tests of `policy`.

use crate::models::parse_policy;
use magma_replay::testing::generated;
use magma_schemas::{FeedbackStatus, ScenarioId};

use super::*;

/// Samples drawn at each state in the rate tests.
const SAMPLES: usize = 1000;

/// A profile with only the named probabilities set: the tests pin the
/// mechanisms, not the fitted files.
fn only(name: &str, set: &[(&str, f64)]) -> Profile {
    let mut p = Profile::small();
    p.name = name.into();
    for n in Profile::PROBABILITIES {
        p.set(n, 0.0);
    }
    for (n, v) in set {
        p.set(n, *v);
    }
    p
}

/// The first state of a generated Color Sorting task right after the
/// expert's take failed (`grasp_failed`).
fn after_failed_grasp() -> World {
    for seed in 0..100 {
        let mut w = World::new(generated(ScenarioId::ColorSorting, seed, None, 20));
        while !w.done() {
            let out = w.step(&w.expert_action());
            let fb = out.feedback.filter(|_| out.closed.is_none());
            if fb.is_some_and(|f| f.status == FeedbackStatus::Failed && f.code == "grasp_failed") {
                return w;
            }
        }
    }
    panic!("no failed grasp over 100 seeds");
}

/// How many of `SAMPLES` samples are the ignoring move, and how many
/// draws `kind` tags `IgnoredFailure`, for `profile` at `world`.
fn ignored(profile: Profile, world: &World, seed: u64) -> (usize, usize) {
    let policy = NoisyOracle { profile };
    let tools = world.spec().surface_tools();
    let req = PolicyRequest { world, messages: &[], tools: &tools, rates: &Default::default() };
    let ignoring = world.expert_ignoring_failure().map(|a| parse_raw(&render_raw(&a)).expect("renders"));
    let samples = policy.sample(&req, SAMPLES, seed);
    let as_action = samples.iter().filter(|s| Some(&s.action) == ignoring.as_ref()).count();
    let tagged = (0..SAMPLES)
        .filter(|i| {
            let mut rng = Rng::derived(seed, "sample", *i as u64);
            policy.kind(ignoring.is_some(), false, &mut rng) == Some(ErrorKind::IgnoredFailure)
        })
        .count();
    (as_action, tagged)
}

#[test]
fn the_embedded_profiles_parse_and_bad_ones_are_one_line_errors() {
    for (name, file, text) in PROFILES {
        let p = Profile::parse(file, text).expect("parses");
        assert_eq!(&p.name, name);
        assert_eq!(Profile::parse(file, &p.to_toml("header")).expect("round trip"), p);
    }
    let bad = Profile::small().to_toml("").replace("p_error = ", "p_error = 1");
    let e = Profile::parse("x.toml", &bad).unwrap_err().to_string();
    assert!(e.starts_with("x.toml: p_error = 1") && !e.contains('\n'), "{e}");
    let e = Profile::parse("y.toml", "name = \"a\"\nbogus = 1\n").unwrap_err().to_string();
    assert!(e.starts_with("y.toml:") && !e.contains('\n'), "{e}");
    let e = parse_policy("noisy-oracle:nope").err().expect("unknown").to_string();
    assert!(e.contains("unknown noisy-oracle profile"), "{e}");
}

#[test]
fn ignoring_a_failed_call_has_the_profiles_rate() {
    let w = after_failed_grasp();
    let a = w.expert_ignoring_failure().expect("a failed grasp can be ignored");
    let name = a.tool_call().map(|c| c.name.clone()).expect("a call");
    let tool = w.spec().interface().tools.iter().find(|t| t.name == name).expect("a surface tool");
    assert_eq!(tool.canonical, "put_to_box");
    assert!(!w.valid(&a));
    for p in [0.5, 0.1] {
        let (as_action, tagged) = ignored(only("t", &[("p_ignore_failure", p)]), &w, 7);
        assert!((tagged as f64 / SAMPLES as f64 - p).abs() < 0.04, "{p}: {tagged}");
        // Without generic errors, the ignoring move is exactly the tagged draws.
        assert_eq!(as_action, tagged);
    }
}

#[test]
fn no_ignoring_without_a_failed_call() {
    let w = World::new(generated(ScenarioId::ColorSorting, 0, None, 20));
    assert!(w.expert_ignoring_failure().is_none());
    assert_eq!(ignored(only("t", &[("p_ignore_failure", 0.5)]), &w, 7), (0, 0));
}

#[test]
fn a_blind_stage_ignores_every_failed_call_on_every_sample() {
    let w = after_failed_grasp();
    let ignoring = w.expert_ignoring_failure().map(|a| parse_raw(&render_raw(&a)).expect("renders"));
    let policy = NoisyOracle { profile: only("t", &[("p_blind", 1.0)]) };
    let tools = w.spec().surface_tools();
    let req = PolicyRequest { world: &w, messages: &[], tools: &tools, rates: &Default::default() };
    for seed in 0..20 {
        assert!(policy.sample(&req, 4, seed).iter().all(|s| Some(&s.action) == ignoring.as_ref()));
    }
}

/// A state of a generated task where `profile` slips on a rule and the
/// slip bears on the next decision.
fn slipping_state(profile: &Profile, scenario: ScenarioId) -> (World, RuleSlip) {
    let policy = NoisyOracle { profile: profile.clone() };
    for seed in 0..200 {
        let mut w = World::new(generated(scenario, seed, None, 30));
        while !w.done() {
            if let Some(slip) = policy.rule_slip(&w).filter(|s| w.expert_with_rule_error(*s).is_some()) {
                return (w, slip);
            }
            let a = w.expert_action();
            w.step(&a);
        }
    }
    panic!("{scenario}: no slip over 200 seeds");
}

#[test]
fn a_rule_slip_is_the_same_on_every_retry() {
    // Without one-off errors, every sample of every seed (a retry samples
    // with its own seed) takes the slipped move.
    let profile = only("t", &[("p_rule_slip", 0.3)]);
    for scenario in ScenarioId::ALL {
        let (w, slip) = slipping_state(&profile, scenario);
        let slipped = w.expert_with_rule_error(slip).map(|a| parse_raw(&render_raw(&a)).expect("renders"));
        assert_ne!(slipped.as_ref(), Some(&w.expert_action()), "{scenario}");
        let policy = NoisyOracle { profile: profile.clone() };
        let tools = w.spec().surface_tools();
        let req = PolicyRequest { world: &w, messages: &[], tools: &tools, rates: &Default::default() };
        for seed in 0..10 {
            for s in policy.sample(&req, 4, seed) {
                assert_eq!(Some(&s.action), slipped.as_ref(), "{scenario} seed {seed} {slip:?}");
            }
        }
    }
}

#[test]
fn rule_slips_are_drawn_per_task_profile_and_stage() {
    // The rate over stages is the profile's, and the draw depends on the
    // task seed and stage alone: the same on a world replayed anew.
    for p in [0.3, 0.1] {
        let policy = NoisyOracle { profile: only("t", &[("p_rule_slip", p)]) };
        let (mut stages, mut slips) = (0, 0);
        for seed in 0..300 {
            let spec = generated(ScenarioId::WarehouseSorting, seed, None, 30);
            let mut w = World::new(spec.clone());
            while !w.done() {
                let j = w.stage();
                let slip = policy.rule_slip(&w);
                stages += 1;
                slips += slip.is_some() as u32;
                while !w.done() && w.stage() == j {
                    assert_eq!(policy.rule_slip(&w), slip, "the slip holds for the whole stage");
                    let a = w.expert_action();
                    w.step(&a);
                }
            }
            let fresh = World::new(spec);
            assert_eq!(policy.rule_slip(&fresh), policy.rule_slip(&World::new(fresh.spec().clone())));
        }
        let rate = slips as f64 / stages as f64;
        assert!((rate - p).abs() < 0.03, "{p}: {rate} over {stages} stages");
    }
}

#[test]
fn a_misconception_repeats_at_its_decision_in_every_scenario_and_rises_with_the_stage() {
    // Every decision along the expert's path: each misconceived decision
    // gets the same wrong action from every sample seed, in every
    // scenario; over all scenarios the share with a misconception is the
    // profile's at the first stage and higher later.
    let policy = NoisyOracle { profile: only("t", &[("p_persist", 0.2), ("p_persist_per_stage", 0.1)]) };
    let mut by_stage = [(0u32, 0u32); 3];
    for scenario in ScenarioId::ALL {
        let (mut seen, mut coincided) = (0, 0);
        for seed in 0..60 {
            let mut w = World::new(generated(scenario, seed, None, 30));
            while !w.done() {
                let correct = w.expert_action();
                let j = (w.stage() as usize).min(2);
                let held = policy.misconception(&w, &correct);
                by_stage[j].0 += 1;
                by_stage[j].1 += held.is_some() as u32;
                if held.is_some() {
                    let tools = w.spec().surface_tools();
                    let req = PolicyRequest { world: &w, messages: &[], tools: &tools, rates: &Default::default() };
                    let first = policy.sample(&req, 1, 0).remove(0).action;
                    for sample_seed in 1..6 {
                        assert_eq!(policy.sample(&req, 2, sample_seed)[1].action, first, "{scenario}");
                    }
                    // A random wrong call may happen to be the right one.
                    coincided += usize::from(first == correct);
                    seen += 1;
                }
                w.step(&correct);
            }
        }
        assert!(seen > 10, "{scenario}: {seen}");
        assert!(coincided * 5 < seen, "{scenario}: {coincided} of {seen} misconceptions were right");
    }
    let rate = |(n, k): (u32, u32)| k as f64 / n.max(1) as f64;
    assert!((rate(by_stage[0]) - 0.2).abs() < 0.04, "stage 0 {:?}", by_stage[0]);
    assert!(rate(by_stage[2]) > rate(by_stage[0]) + 0.1, "{by_stage:?}");
}

#[test]
fn a_derailed_stage_errs_at_its_own_rate() {
    let policy = NoisyOracle { profile: only("t", &[("p_error", 0.05), ("p_error_derailed", 0.6)]) };
    let count = |derailed: bool| {
        (0..SAMPLES as u64)
            .filter(|i| policy.kind(false, derailed, &mut Rng::derived(3, "sample", *i)).is_some())
            .count() as f64
            / SAMPLES as f64
    };
    assert!((count(false) - 0.05).abs() < 0.02);
    assert!((count(true) - 0.6).abs() < 0.05);
}
