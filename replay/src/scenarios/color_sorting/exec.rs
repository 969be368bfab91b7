//! Color Sorting: the world's side. T_z on the order rule, the stage's
//! perturbations, the tools' effects on the rapier tabletop and their
//! feedback, validity and the stage oracle.

use super::*;

/// `Scenario::instruct` of ColorSorting.
pub(super) fn instruct(world: &mut World, request: &Request) -> Goal {
    world.stage = StageLog::default();
    match request {
        Request::SetPriority { first, then } => {
            world.rule = OrderRule::Priority { first: first.clone(), then: then.clone() };
            Goal::Acknowledge
        }
        Request::ReversePriority => {
            if let OrderRule::Priority { first, then } = &world.rule {
                world.rule = OrderRule::Priority { first: then.clone(), then: first.clone() };
            }
            Goal::Acknowledge
        }
        Request::SetAlternate => {
            world.rule = OrderRule::Alternate;
            Goal::Acknowledge
        }
        Request::Store { counts } => Goal::Store { counts: counts.clone(), rule: world.rule.clone() },
        Request::Clean => Goal::Clean { rule: world.rule.clone() },
    }
}

/// `Scenario::perturb` of ColorSorting.
pub(super) fn perturb(world: &mut World, goal: &Goal, rng: &mut Rng) -> Vec<Perturbation> {
    world.restore_displaced();
    let needed: Vec<String> = match goal {
        Goal::Acknowledge => return Vec::new(),
        Goal::Store { counts, .. } => counts.iter().filter(|(_, n)| **n > 0).map(|(c, _)| c.clone()).collect(),
        Goal::Clean { .. } => world.colors.clone(),
    };
    let n = rng.weighted(&[3, 4, 3]).unwrap_or(0);
    let mut out: Vec<Perturbation> = Vec::new();
    for _ in 0..n {
        let family = *rng.pick(ColorSorting::perturbation_families());
        let pool: Vec<String> = needed
            .iter()
            .flat_map(|c| world.loose_of(c))
            .filter(|n| world.table.reachable(n) && !out.iter().any(|p| p.target == *n))
            .collect();
        if pool.is_empty() {
            continue;
        }
        let target = rng.pick(&pool).clone();
        match family {
            PerturbFamily::GraspFailure | PerturbFamily::MissedDetection => {
                // Each failed grasp costs one retry, each missed query one more query.
                let count = rng.range(1, FAILURES_PER_TARGET_MAX);
                out.push(Perturbation::new(family, &target, count, 0, count));
            }
            PerturbFamily::Unreachable => {
                if out.iter().any(|p| p.family == PerturbFamily::Unreachable) {
                    continue;
                }
                // Keep enough reachable cubes of the color for the request.
                if let Goal::Store { counts, .. } = goal {
                    let c = world.color(&target).to_string();
                    let reachable = world.loose_of(&c).iter().filter(|n| world.table.reachable(n)).count() as u32;
                    if reachable < counts.get(&c).copied().unwrap_or(0) + 1 {
                        continue;
                    }
                }
                if let Some(b) = world.table.bodies.get(&target) {
                    world.displaced.insert(target.clone(), b.pos);
                }
                world.table.push_out_of_reach(&target, UNREACHABLE_DISTANCE_M);
                // The expert tries it once, learns, and moves on.
                out.push(Perturbation::new(family, &target, 1, 0, 1));
            }
            // Only slips that leave the cube loose and reachable: the
            // expert must be able to pick it up again.
            PerturbFamily::Slip if world.slip_recoverable(&target) => {
                out.push(Perturbation::new(family, &target, 1, 0, SLIP_EXTRA_STEPS));
            }
            _ => {}
        }
    }
    out
}

/// `Scenario::execute` of ColorSorting.
pub(super) fn execute(
    world: &mut World,
    goal: &Goal,
    perts: &mut PerturbState,
    call: &CanonCall,
    iface: &Interface,
) -> Feedback {
    let s = |n: &str| iface.surface(n).to_string();
    world.stage.failed_take = None;
    match call.tool.as_str() {
        GET => {
            let misses = perts.detection_misses();
            world.observed = world
                .cube_color
                .keys()
                .filter(|n| !misses.contains(n) || world.location(n) == Location::Gripper)
                .map(|n| (n.clone(), world.location(n)))
                .collect();
            world.stage.queries += 1;
            world.stage.queries_since_move += 1;
            let items: Vec<String> = world
                .observed
                .iter()
                .map(|(n, l)| {
                    let at = match l {
                        Location::Table => "on the table".to_string(),
                        Location::Gripper => "in the gripper".to_string(),
                        Location::InBox(b) => format!("in {}", s(b)),
                    };
                    format!("{} ({}) {at}", s(n), s(world.color(n)))
                })
                .collect();
            let boxes: Vec<String> = world.box_of.iter().map(|(c, b)| format!("{} ({})", s(b), s(c))).collect();
            let cubes = if items.is_empty() { "no cubes".to_string() } else { items.join("; ") };
            Feedback::ok(format!("Detected {cubes}. Boxes: {}.", boxes.join(", ")))
        }
        TAKE => {
            let Some(name) = call.str_arg("name") else {
                return Feedback::error("wrong_type", "Error: the cube id must be a string.");
            };
            if !world.observed.contains_key(name) || !world.cube_color.contains_key(name) {
                return Feedback::error("unknown_object", format!("Error: there is no detected object '{name}'."));
            }
            let name = name.to_string();
            if let Some(h) = &world.held {
                return Feedback::failed("gripper_full", format!("The gripper already holds {}.", s(&h.name)));
            }
            if let Some(b) = world.table.container_of(&name) {
                world.observed.insert(name.clone(), Location::InBox(b.clone()));
                return Feedback::failed("in_box", format!("{} is already in {}.", s(&name), s(&b)));
            }
            world.stage.manipulated = true;
            world.stage.queries_since_move = 0;
            // A failed grasp: the fingers close on an edge, the cube rises
            // a little and drops back.
            match skills::grasp(&mut world.table, perts, &name, GRASP_FAIL_LIFT_M) {
                Grasp::Held(body) => {
                    world.held = Some(Held { name: name.clone(), body });
                    world.observed.insert(name.clone(), Location::Gripper);
                    Feedback::ok(format!("{} grasped.", s(&name)))
                }
                Grasp::OutOfReach => {
                    world.stage.unreachable_seen.insert(name.clone());
                    world.stage.failed_take = Some(name.clone());
                    Feedback::failed("unreachable", format!("{} is out of reach.", s(&name)))
                }
                Grasp::Absent => Feedback::error("unknown_object", format!("Error: there is no object '{name}'.")),
                Grasp::Failed => {
                    world.observed.insert(name.clone(), world.location(&name));
                    world.stage.failed_take = Some(name.clone());
                    Feedback::failed(
                        "grasp_failed",
                        format!("The grasp of {} failed; the cube is still on the table.", s(&name)),
                    )
                }
            }
        }
        PUT => {
            let Some(color) = call.str_arg("color") else {
                return Feedback::error("wrong_type", "Error: the box color must be a string.");
            };
            let Some(bx) = world.box_of.get(color).cloned() else {
                return Feedback::error("unknown_object", format!("Error: there is no box of color '{color}'."));
            };
            world.stage.manipulated = true;
            world.stage.queries_since_move = 0;
            // Judged with the cube still in hand (it counts as remaining).
            let in_order = world.held.as_ref().is_some_and(|h| world.allowed(goal, world.color(&h.name)));
            let Some(held) = world.held.take() else {
                return Feedback::failed("nothing_held", "The gripper is empty: nothing was put in the box.");
            };
            let own = world.color(&held.name).to_string();
            let name = held.name.clone();
            let slipped = perts.transport_slips(&name);
            let release = if slipped {
                world.slip_release(&bx, &held.body)
            } else {
                world.slot_in(&bx, &held.body).map(|at| (at, [0.0; 3]))
            };
            let Some((at, vel)) = release else {
                world.held = Some(held);
                return Feedback::error("unknown_object", format!("Error: there is no box '{bx}'."));
            };
            let landed = skills::put(&mut world.table, &name, held.body, at, vel, &bx);
            let container = landed.container(&bx).map(str::to_string);
            match &container {
                Some(b) if world.box_of.get(&own) == Some(b) => {
                    world.stage.placed.push(name.clone());
                    if !in_order {
                        world.stage.rule_broken = true;
                    }
                }
                Some(_) => world.stage.misplaced.push(name.clone()),
                None => {}
            }
            world.observed.insert(name.clone(), world.location(&name));
            match (&container, slipped) {
                (Some(b), false) if *b == bx => Feedback::ok(format!("{} put in {}.", s(&name), s(b))),
                (Some(b), true) => Feedback::failed(
                    "slipped",
                    format!("{} slipped from the gripper on the way and fell into {}.", s(&name), s(b)),
                ),
                (None, true) => Feedback::failed(
                    "slipped",
                    format!("{} slipped from the gripper on the way and fell on the table.", s(&name)),
                ),
                (Some(b), false) => {
                    Feedback::failed("missed_container", format!("{} bounced into {}.", s(&name), s(b)))
                }
                (None, false) => Feedback::failed(
                    "missed_container",
                    format!("{} missed {} and lies on the table.", s(&name), s(&bx)),
                ),
            }
        }
        other => skills::unknown_tool(other),
    }
}

/// `Scenario::valid_call` of ColorSorting.
pub(super) fn valid_call(world: &World, goal: &Goal, _perts: &PerturbState, call: &CanonCall) -> bool {
    match call.tool.as_str() {
        // Looking is always harmless (it costs a step).
        GET => true,
        TAKE => {
            let Some(name) = call.str_arg("name") else { return false };
            !matches!(goal, Goal::Acknowledge)
                && world.held.is_none()
                && world.observed.get(name) == Some(&Location::Table)
                && world.loose(name)
                && !world.stage.unreachable_seen.contains(name)
                && world.allowed(goal, world.color(name))
        }
        PUT => {
            let (Some(color), Some(h)) = (call.str_arg("color"), world.held.as_ref()) else { return false };
            world.color(&h.name) == color && world.allowed(goal, color)
        }
        _ => false,
    }
}

/// `Scenario::check` of ColorSorting.
pub(super) fn check(world: &World, goal: &Goal, text: &str, _iface: &Interface) -> GoalCheck {
    let satisfied = world.complete(goal);
    let needs_action = !satisfied && !matches!(goal, Goal::Acknowledge) && !world.deviated();
    let detail = if satisfied {
        String::new()
    } else if matches!(goal, Goal::Acknowledge) {
        "a rule-storing request moved cubes".to_string()
    } else if world.stage.rule_broken {
        format!("placements {:?} break the rule {:?} or the requested counts", world.stage.placed, goal.rule())
    } else if !world.stage.misplaced.is_empty() {
        format!("cubes in a box of another color: {:?}", world.stage.misplaced)
    } else {
        format!("still to store: {:?}", world.remaining(goal))
    };
    GoalCheck { satisfied, needs_action, text_ok: !text.trim().is_empty() && !text::is_refusal(text), detail }
}

/// `Scenario::attributes` of ColorSorting.
pub(super) fn attributes(world: &World, iface: &Interface) -> Map<String, Value> {
    let mut m = Map::new();
    let objects: Vec<Value> = world
        .observed
        .iter()
        .map(|(n, l)| {
            let at = match l {
                Location::Table => "table".to_string(),
                Location::Gripper => "gripper".to_string(),
                Location::InBox(b) => iface.surface(b).to_string(),
            };
            json!({"id": iface.surface(n), "color": iface.surface(world.color(n)), "location": at})
        })
        .collect();
    m.insert(iface.attribute("objects").into(), Value::Array(objects));
    m.insert(
        iface.attribute("held_object").into(),
        world.held.as_ref().map_or(Value::Null, |h| json!(iface.surface(&h.name))),
    );
    let boxes: Map<String, Value> =
        world.box_of.iter().map(|(c, b)| (iface.surface(b).to_string(), json!(iface.surface(c)))).collect();
    m.insert(iface.attribute("boxes").into(), Value::Object(boxes));
    m
}

/// Where an `Unreachable` perturbation pushes a cube (beyond `REACH_M`).
pub(super) const UNREACHABLE_DISTANCE_M: f32 = 0.95;

/// How far a failed grasp lifts the cube before it drops back.
pub(super) const GRASP_FAIL_LIFT_M: f32 = 0.01;

/// Retaking and re-placing a slipped cube.
pub(super) const SLIP_EXTRA_STEPS: u32 = 2;
