//! Sorting: the world's side. T_z on the rules, the stage's perturbations
//! and the person's events, the tools' effects on the rapier tabletop and
//! their feedback, validity and the stage oracle.

use super::*;

/// `Scenario::instruct` of Sorting.
pub(super) fn instruct(world: &mut World, request: &Request) -> Goal {
    world.log = StageLog::default();
    // Human additions are local to their stage: the person takes back
    // what the robot left on the table.
    let back: Vec<String> = world.reserve.iter().map(|o| o.name.clone()).filter(|n| world.loose(n)).collect();
    for n in back {
        world.table.bodies.remove(&n);
        world.seen.remove(&n);
    }
    let scope = match request {
        Request::AssignCategory { category: key, target } | Request::AssignObject { object: key, target } => {
            world.rules.assign.insert(key.clone(), target.clone());
            return Goal::Acknowledge { note: format!("Noted: {key} go into {target} from now on.") };
        }
        Request::SetRecipe { items } => {
            world.rules.recipe = Some(items.clone());
            return Goal::Acknowledge { note: format!("Noted: the default recipe is {}.", recipe_text(items)) };
        }
        Request::RunRecipe => Scope::Recipe,
        Request::PutAway { category } => Scope::Category { category: category.clone() },
        Request::ClearTable => Scope::Table,
    };
    let base = world.base_required(&scope);
    Goal::Store { scope, base, assign: world.rules.assign.clone() }
}

/// `Scenario::perturb` of Sorting.
pub(super) fn perturb(world: &mut World, goal: &Goal, rng: &mut Rng) -> Vec<Perturbation> {
    let Goal::Store { scope, assign, .. } = goal else {
        return Vec::new();
    };
    let req = required(world, goal);
    if req.is_empty() {
        return Vec::new();
    }
    let names: Vec<String> = req.keys().cloned().collect();
    let n = names.len() as u32;
    let mut out = Vec::new();
    if rng.chance(GRASP_FAILURE_P) {
        let t = rng.pick(&names).clone();
        let count = rng.range(1, GRASP_FAILS_MAX);
        // Each failed grasp costs one retry of the same take.
        out.push(Perturbation::new(PerturbFamily::GraspFailure, &t, count, 0, count));
    }
    // Only a recipe names the objects it needs, so only there can a
    // missing report be noticed (and answered with a re-detect).
    if matches!(scope, Scope::Recipe) && rng.chance(MISSED_DETECTION_P) {
        let t = rng.pick(&names).clone();
        let count = rng.range(1, DETECTION_MISSES_MAX);
        out.push(Perturbation::new(PerturbFamily::MissedDetection, &t, count, 0, count));
    }
    if rng.chance(HUMAN_ADD_P) {
        let avail: Vec<&ObjectSpec> = world
            .reserve
            .iter()
            .filter(|o| !world.table.bodies.contains_key(&o.name) && !world.gone.contains(&o.name))
            .filter(|o| world.holding.as_ref().is_none_or(|h| h.name != o.name))
            .collect();
        if !avail.is_empty() {
            let o = *rng.pick(&avail);
            let joins = added_target(scope, assign, &o.name, &o.category).is_some();
            // Any call of a straight run: after the first detect up to the last put.
            let at = rng.range(0, 2 * n);
            let extra = if joins { HUMAN_ADD_JOINS_EXTRA_STEPS } else { HUMAN_EVENT_EXTRA_STEPS };
            out.push(Perturbation::new(PerturbFamily::HumanAdd, &o.name, 1, at, extra));
        }
    }
    if rng.chance(HUMAN_REMOVE_P) {
        // Never empty the goal: a required object only goes when another remains.
        let cands: Vec<String> = world.table.loose().into_iter().filter(|o| n >= 2 || !req.contains_key(o)).collect();
        if !cands.is_empty() {
            let t = rng.pick(&cands).clone();
            let at = rng.range(0, 2 * n - 1);
            out.push(Perturbation::new(PerturbFamily::HumanRemove, &t, 1, at, HUMAN_EVENT_EXTRA_STEPS));
        }
    }
    out
}

/// `Scenario::execute` of Sorting.
pub(super) fn execute(
    world: &mut World,
    goal: &Goal,
    perts: &mut PerturbState,
    call: &CanonCall,
    iface: &Interface,
) -> Feedback {
    world.log.failed_take = None;
    let mut fb = match call.tool.as_str() {
        DETECT => detect(world, perts, iface),
        TAKE => match call.str_arg("name") {
            Some(n) => take(world, perts, n, iface),
            None => Feedback::error("wrong_type", "Error: the object name must be a string."),
        },
        PUT => match call.str_arg("target") {
            Some(t) => put(world, goal, t, iface),
            None => Feedback::error("wrong_type", "Error: the container name must be a string."),
        },
        other => skills::unknown_tool(other),
    };
    if fb.status != FeedbackStatus::Error {
        world.log.acted = true;
        // The person acts after the call's own effect (the episode counts
        // only executed calls, so an error never fires an event twice).
        for note in apply_human_events(world, perts) {
            fb.text.push(' ');
            fb.text.push_str(note);
        }
    }
    fb
}

/// `Scenario::valid_call` of Sorting.
pub(super) fn valid_call(world: &World, goal: &Goal, _perts: &PerturbState, call: &CanonCall) -> bool {
    if matches!(goal, Goal::Acknowledge { .. }) {
        return false;
    }
    match call.tool.as_str() {
        DETECT => true,
        TAKE => {
            let Some(n) = call.str_arg("name") else { return false };
            world.holding.is_none() && world.seen.contains(n) && world.loose(n) && pending(world, goal).contains_key(n)
        }
        PUT => {
            let Some(t) = call.str_arg("target") else { return false };
            world.holding.as_ref().is_some_and(|h| required(world, goal).get(&h.name).map(String::as_str) == Some(t))
        }
        _ => false,
    }
}

/// `Scenario::check` of Sorting.
pub(super) fn check(world: &World, goal: &Goal, text: &str, _iface: &Interface) -> GoalCheck {
    let said = !text.trim().is_empty();
    match goal {
        Goal::Acknowledge { .. } => GoalCheck {
            satisfied: !world.log.acted,
            needs_action: false,
            text_ok: said && !text::is_refusal(text),
            detail: if world.log.acted { "a tool was called for a rule-only request".into() } else { String::new() },
        },
        Goal::Store { .. } => {
            let req = required(world, goal);
            let left = pending(world, goal);
            let holding_other = world.holding.as_ref().is_some_and(|h| !req.contains_key(&h.name));
            let deviated = !world.log.misplaced.is_empty() || holding_other;
            let complete = left.is_empty() && world.holding.is_none() && !deviated;
            let detail = if complete {
                String::new()
            } else if !world.log.misplaced.is_empty() {
                format!("misplaced {:?}; expected {:?}", world.log.misplaced, req)
            } else if let Some(h) = &world.holding {
                format!("still holding {}; expected {:?}", h.name, req)
            } else {
                format!("not stored yet: {left:?}")
            };
            GoalCheck {
                satisfied: complete,
                needs_action: !complete && !deviated,
                // With nothing to store, saying so in any words is fine.
                text_ok: said && (req.is_empty() || !text::is_refusal(text)),
                detail,
            }
        }
    }
}

/// `Scenario::attributes` of Sorting.
pub(super) fn attributes(world: &World, iface: &Interface) -> Map<String, Value> {
    let mut m = Map::new();
    let detected: Map<String, Value> =
        world.seen.iter().map(|n| (iface.surface(n).to_string(), json!(iface.surface(world.category(n))))).collect();
    m.insert(iface.attribute("detected_objects").into(), Value::Object(detected));
    m.insert(
        iface.attribute("holding").into(),
        world.holding.as_ref().map_or(Value::Null, |h| json!(iface.surface(&h.name))),
    );
    m.insert(
        iface.attribute("containers").into(),
        Value::Array(world.containers.iter().map(|c| json!(iface.surface(c))).collect()),
    );
    m
}

/// How far a failed grasp lifts the object before it drops back.
pub(super) const FAILED_LIFT_M: f32 = 0.015;

/// Clearance between a dropped object and the container walls.
pub(super) const DROP_MARGIN_M: f32 = 0.01;

/// Perturbation draw per action stage.
pub(super) const GRASP_FAILURE_P: f64 = 0.3;

pub(super) const GRASP_FAILS_MAX: u32 = 2;

pub(super) const MISSED_DETECTION_P: f64 = 0.35;

pub(super) const DETECTION_MISSES_MAX: u32 = 2;

pub(super) const HUMAN_ADD_P: f64 = 0.3;

pub(super) const HUMAN_REMOVE_P: f64 = 0.25;

/// Recovery after a human event: one re-detect, plus a take and a put when
/// the added object joins the goal.
pub(super) const HUMAN_EVENT_EXTRA_STEPS: u32 = 1;

pub(super) const HUMAN_ADD_JOINS_EXTRA_STEPS: u32 = 3;

pub(super) const NOTE_ADDED: &str = "Meanwhile, a person put an object on the table.";

pub(super) const NOTE_REMOVED: &str = "Meanwhile, a person took an object off the table.";

/// The surface form of an object or container the world knows, without
/// echoing unknown strings (which may be hidden canonical names).
pub(super) fn known_surface<'a>(world: &World, iface: &'a Interface, name: &'a str) -> &'a str {
    if world.categories.contains_key(name) || world.containers.iter().any(|c| c == name) {
        iface.surface(name)
    } else {
        "that object"
    }
}

pub(super) fn detect(world: &mut World, perts: &mut PerturbState, iface: &Interface) -> Feedback {
    let misses = perts.detection_misses();
    let visible: Vec<String> = world.table.loose().into_iter().filter(|n| !misses.contains(n)).collect();
    world.seen = visible.iter().cloned().collect();
    world.log.detects += 1;
    world.log.scene_changed = false;
    for n in &visible {
        if world.log.added.contains(n) {
            world.log.detected_added.insert(n.clone());
        }
    }
    if visible.is_empty() {
        return Feedback::ok("No objects detected on the table.");
    }
    let parts: Vec<String> =
        visible.iter().map(|n| format!("{} ({})", iface.surface(n), iface.surface(world.category(n)))).collect();
    Feedback::ok(format!("Detected on the table: {}.", parts.join(", ")))
}

pub(super) fn take(world: &mut World, perts: &mut PerturbState, name: &str, iface: &Interface) -> Feedback {
    if !world.seen.contains(name) || !world.loose(name) {
        return Feedback::error(
            "unknown_object",
            format!("Error: {} is not among the detected objects on the table.", known_surface(world, iface, name)),
        );
    }
    if let Some(h) = &world.holding {
        return Feedback::failed(
            "gripper_full",
            format!("The gripper already holds {}; nothing was taken.", iface.surface(&h.name)),
        );
    }
    // A failed grasp: the fingers close on the object, lift it a little and
    // lose it; physics decides where it comes back to rest.
    match skills::grasp(&mut world.table, perts, name, FAILED_LIFT_M) {
        Grasp::Held(body) => {
            world.seen.remove(name);
            world.holding = Some(Held { name: name.to_string(), body });
            Feedback::ok(format!("Picked up {}.", iface.surface(name)))
        }
        Grasp::OutOfReach => {
            world.log.failed_take = Some(name.to_string());
            Feedback::failed("unreachable", format!("{} is out of reach.", iface.surface(name)))
        }
        Grasp::Absent => Feedback::error("unknown_object", "Error: that object is not on the table."),
        Grasp::Failed => {
            world.log.failed_take = Some(name.to_string());
            Feedback::failed(
                "grasp_failed",
                format!("The grasp failed: {} slipped out of the gripper back onto the table.", iface.surface(name)),
            )
        }
    }
}

pub(super) fn put(world: &mut World, goal: &Goal, target: &str, iface: &Interface) -> Feedback {
    if world.table.container(target).is_none() {
        return Feedback::error(
            "unknown_object",
            format!("Error: {} is not a container.", known_surface(world, iface, target)),
        );
    }
    let Some(held) = world.holding.take() else {
        return Feedback::failed("nothing_held", "The gripper is empty: nothing was put.");
    };
    let want = required(world, goal).get(&held.name).cloned();
    let Some(at) = drop_point(&world.table, target, &held.body) else {
        world.holding = Some(held);
        return Feedback::error("unknown_object", "Error: that is not a container.");
    };
    let name = held.name.clone();
    let landed = skills::put(&mut world.table, &name, held.body, at, [0.0; 3], target);
    if let Some(c) = landed.container(target).filter(|c| want.as_deref() != Some(*c)) {
        world.log.misplaced.push((name.clone(), c.to_string()));
    }
    match landed {
        Landed::Target => Feedback::ok(format!("Put {} into {}.", iface.surface(&name), iface.surface(target))),
        Landed::Elsewhere(c) => Feedback::failed(
            "landed_elsewhere",
            format!("{} bounced and landed in {}.", iface.surface(&name), iface.surface(&c)),
        ),
        Landed::Table => {
            world.seen.insert(name.clone());
            Feedback::failed(
                "missed_container",
                format!("{} fell onto the table next to {}.", iface.surface(&name), iface.surface(target)),
            )
        }
    }
}

/// Where the gripper opens over `container`: above the free spot of a 3x3
/// grid inside it farthest from what it already holds, so objects are set
/// side by side rather than piled up.
pub(super) fn drop_point(table: &Table, container: &str, body: &Body) -> Option<[f32; 3]> {
    let above = table.above(container, body)?;
    let c = table.container(container)?;
    let reach = body.half[0].max(body.half[2]);
    let ox = (c.half_inner[0] - reach - DROP_MARGIN_M).max(0.0);
    let oz = (c.half_inner[1] - reach - DROP_MARGIN_M).max(0.0);
    let held: Vec<[f32; 3]> =
        table.contents(container).iter().filter_map(|n| table.bodies.get(n)).map(|b| b.pos).collect();
    let mut best = (above[0], above[2]);
    let mut best_d = f32::NEG_INFINITY;
    for (dx, dz) in
        [(0.0, 0.0), (-ox, -oz), (ox, -oz), (-ox, oz), (ox, oz), (0.0, -oz), (0.0, oz), (-ox, 0.0), (ox, 0.0)]
    {
        let (x, z) = (above[0] + dx, above[2] + dz);
        let d = held.iter().map(|p| ((p[0] - x).powi(2) + (p[2] - z).powi(2)).sqrt()).fold(f32::INFINITY, f32::min);
        if d > best_d + 1e-4 {
            best = (x, z);
            best_d = d;
        }
    }
    Some([best.0, above[1], best.1])
}

/// Applies the human events scheduled after the current call; returns the
/// notes the robot perceives.
pub(super) fn apply_human_events(world: &mut World, perts: &PerturbState) -> Vec<&'static str> {
    let mut notes = Vec::new();
    for ev in perts.human_events() {
        let t = ev.target.as_str();
        match ev.family {
            PerturbFamily::HumanAdd => {
                let held = world.holding.as_ref().is_some_and(|h| h.name == t);
                let Some(spec) = world.reserve.iter().find(|o| o.name == t).cloned() else { continue };
                if world.table.bodies.contains_key(t) || held || world.gone.contains(t) {
                    continue;
                }
                world.table.place(t, spec.half, spec.x, spec.z);
                world.log.added.insert(t.to_string());
                world.log.scene_changed = true;
                notes.push(NOTE_ADDED);
            }
            PerturbFamily::HumanRemove => {
                if !world.loose(t) {
                    continue;
                }
                world.table.bodies.remove(t);
                world.gone.insert(t.to_string());
                world.log.removed.insert(t.to_string());
                world.log.scene_changed = true;
                notes.push(NOTE_REMOVED);
            }
            _ => {}
        }
    }
    notes
}
