//! Laundry: the world's side. T_z on the rules, the unreachable-cloth
//! perturbation, the tools' effects and feedback, validity and the stage oracle.

use super::*;

/// `Scenario::instruct` of Laundry.
pub(super) fn instruct(world: &mut World, request: &Request) -> Goal {
    world.stage = StageLog::default();
    let left = unwashed(&world.washed);
    apply(&mut world.rules, &left, request)
}

/// `Scenario::perturb` of Laundry.
pub(super) fn perturb(world: &mut World, goal: &Goal, rng: &mut Rng) -> Vec<Perturbation> {
    let Goal::Wash { clothes, .. } = goal else { return Vec::new() };
    let mut out = Vec::new();
    // Clothes pushed away in an earlier stage are still out of reach.
    for c in &world.missing(goal) {
        out.push(Perturbation::new(PerturbFamily::Unreachable, c, 1, 0, 1));
    }
    let reachable: Vec<String> = clothes.iter().filter(|c| world.table.reachable(c)).cloned().collect();
    // Push only when another requested cloth stays reachable: a valid
    // continuation must remain.
    if reachable.len() >= 2 && rng.chance(UNREACHABLE_CHANCE) {
        let target = rng.pick(&reachable).clone();
        let pushed = world.table.bodies.keys().filter(|n| !world.table.reachable(n)).count();
        world.table.push_out_of_reach(&target, PUSH_FIRST_M + PUSH_RING_STEP_M * pushed as f32);
        out.push(Perturbation::new(PerturbFamily::Unreachable, &target, 1, 0, 1));
    }
    out
}

/// `Scenario::execute` of Laundry.
pub(super) fn execute(
    world: &mut World,
    _goal: &Goal,
    perts: &mut PerturbState,
    call: &CanonCall,
    iface: &Interface,
) -> Feedback {
    world.stage.failed_take = None;
    match call.tool.as_str() {
        TAKE => {
            let Some(name) = call.str_arg("name") else {
                return Feedback::error("wrong_type", "Error: the item name must be a string.");
            };
            if world.held() == Some(name) {
                return Feedback::failed(
                    "already_holding",
                    format!("You are already holding {}.", iface.surface(name)),
                );
            }
            if !world.table.bodies.contains_key(name) {
                return Feedback::error(
                    "unknown_object",
                    format!("Error: there is no '{}' on the table.", shown(name, iface)),
                );
            }
            if let Some(h) = world.held() {
                return Feedback::failed(
                    "gripper_full",
                    format!("The gripper already holds {}; drop it first.", iface.surface(h)),
                );
            }
            match skills::grasp(&mut world.table, perts, name, 0.0) {
                Grasp::Held(body) => {
                    world.holding = Some((name.to_string(), body));
                    world.stage.moves += 1;
                    Feedback::ok(format!("Took {}.", iface.surface(name)))
                }
                Grasp::OutOfReach => {
                    world.stage.unreachable_seen.insert(name.to_string());
                    world.stage.failed_take = Some(name.to_string());
                    Feedback::failed("unreachable", format!("{} is out of reach.", iface.surface(name)))
                }
                Grasp::Absent => Feedback::error(
                    "unknown_object",
                    format!("Error: there is no '{}' on the table.", shown(name, iface)),
                ),
                // Laundry schedules no grasp failure; worded for completeness.
                Grasp::Failed => {
                    Feedback::failed("grasp_failed", format!("The grasp of {} failed.", iface.surface(name)))
                }
            }
        }
        DROP => {
            let Some((name, body)) = world.holding.take() else {
                return Feedback::failed("nothing_held", "The gripper is empty: there is nothing to drop.");
            };
            world.stage.moves += 1;
            let at = world.table.above(DRUM, &body).unwrap_or(body.pos);
            if skills::put(&mut world.table, &name, body, at, [0.0; 3], DRUM) == Landed::Target {
                Feedback::ok(format!("{} dropped into the {}.", iface.surface(&name), iface.surface(DRUM)))
            } else {
                Feedback::failed(
                    "missed_container",
                    format!("{} fell next to the {}.", iface.surface(&name), iface.surface(DRUM)),
                )
            }
        }
        WASH => {
            let content = world.table.contents(DRUM);
            if content.is_empty() {
                return Feedback::failed(
                    "drum_empty",
                    format!("The {} is empty: nothing was washed.", iface.surface(DRUM)),
                );
            }
            world.stage.moves += 1;
            for name in &content {
                world.table.lift(name);
                if is_cloth(name) {
                    world.washed.push(name.clone());
                } else if let Some(item) = world.items.get(name) {
                    // The bottle was dosed; it goes back home.
                    world.table.place(name, item.half, item.home[0], item.home[1]);
                }
            }
            world.stage.washes.push(content.clone());
            Feedback::ok(format!(
                "Washed {}. The {} is empty again.",
                surface_list(&content, iface),
                iface.surface(DRUM)
            ))
        }
        other => skills::unknown_tool(other),
    }
}

/// `Scenario::valid_call` of Laundry.
pub(super) fn valid_call(world: &World, goal: &Goal, _perts: &PerturbState, call: &CanonCall) -> bool {
    if !matches!(goal, Goal::Wash { .. }) || !world.stage.washes.is_empty() {
        return false;
    }
    let wanted = wanted(goal);
    match call.tool.as_str() {
        TAKE => {
            let Some(name) = call.str_arg("name") else { return false };
            if world.holding.is_some() || !world.table.bodies.contains_key(name) {
                return false;
            }
            if world.stage.unreachable_seen.contains(name) {
                // The take already reported `unreachable`: retrying ignores it.
                return false;
            }
            let required = world.required(goal);
            if world.in_drum(name) {
                // Only taking a wrong item back out of the drum is a recovery.
                !required.contains(name)
            } else {
                wanted.iter().any(|w| w == name)
            }
        }
        DROP => world.held().is_some_and(|h| wanted.iter().any(|w| w == h)),
        WASH => {
            let content: BTreeSet<String> = world.table.contents(DRUM).into_iter().collect();
            world.holding.is_none() && content == world.required(goal)
        }
        _ => false,
    }
}

/// `Scenario::check` of Laundry.
pub(super) fn check(world: &World, goal: &Goal, text: &str, iface: &Interface) -> GoalCheck {
    let said = !text.trim().is_empty();
    match goal {
        Goal::Acknowledge { .. } => GoalCheck {
            satisfied: world.stage.moves == 0,
            needs_action: false,
            text_ok: said && !text::is_refusal(text),
            detail: if world.stage.moves == 0 { String::new() } else { "a rule stage moved items".into() },
        },
        Goal::Refuse { reason, .. } => GoalCheck {
            satisfied: world.stage.moves == 0,
            needs_action: false,
            text_ok: text::is_refusal(text),
            detail: format!("the wash must be refused ({reason:?}) without moving anything"),
        },
        Goal::Wash { .. } => {
            let required = world.required(goal);
            let washed_right = world.stage.washes.len() == 1
                && world.stage.washes[0].iter().cloned().collect::<BTreeSet<String>>() == required;
            let satisfied = washed_right && world.holding.is_none();
            let missing = world.missing(goal);
            let text_ok = said
                && if missing.is_empty() {
                    !text::is_refusal(text)
                } else {
                    missing.iter().all(|m| text::mentions(text, iface.surface(m)))
                };
            GoalCheck {
                satisfied,
                needs_action: world.stage.washes.is_empty(),
                text_ok,
                detail: if satisfied {
                    String::new()
                } else {
                    format!(
                        "washes {:?}, holding {:?}; expected one wash of {:?}",
                        world.stage.washes,
                        world.held(),
                        required
                    )
                },
            }
        }
    }
}

/// `Scenario::attributes` of Laundry.
pub(super) fn attributes(world: &World, iface: &Interface) -> Map<String, Value> {
    let surf = |v: &[String]| Value::Array(v.iter().map(|n| json!(iface.surface(n))).collect());
    let mut m = Map::new();
    m.insert(iface.attribute("items_on_table").into(), surf(&world.table.loose()));
    m.insert(iface.attribute("drum_content").into(), surf(&world.table.contents(DRUM)));
    m.insert(iface.attribute("holding").into(), world.held().map_or(Value::Null, |h| json!(iface.surface(h))));
    m.insert(iface.attribute("washed").into(), surf(&world.washed));
    m
}

/// Where the first pushed-away item goes; later ones go one ring further
/// out each, so pushed items never overlap.
pub(super) const PUSH_FIRST_M: f32 = REACH_M + 0.25;

pub(super) const PUSH_RING_STEP_M: f32 = 0.2;

/// Chance that a wash stage with two reachable requested clothes loses one.
pub(super) const UNREACHABLE_CHANCE: f64 = 0.35;

pub(super) fn surface_list(v: &[String], iface: &Interface) -> String {
    let s: Vec<String> = v.iter().map(|n| iface.surface(n).to_string()).collect();
    list(&s)
}

/// A name the policy wrote, for an error message: hidden canonical names are
/// not echoed back.
pub(super) fn shown<'a>(name: &'a str, iface: &'a Interface) -> &'a str {
    if name.starts_with("<hidden:") { "that item" } else { iface.surface(name) }
}
