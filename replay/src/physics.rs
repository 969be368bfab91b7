//! The tabletop physics of Color Sorting, Sorting and Laundry, on rapier3d
//! with `enhanced-determinism`.
//!
//! The persistent physical state is the `Table`: the rest pose of every
//! object on it, the containers, and the robot's reach. Each skill that moves
//! something builds a rapier world from that table (a pure function of it),
//! simulates the motion until the moved object rests, and writes the rest
//! poses back. A snapshot of the table is therefore a snapshot of the rapier
//! world, and restoring it and continuing gives bit-identical poses.

use std::collections::BTreeMap;

use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// Physics step, seconds.
pub const DT: f32 = 1.0 / 60.0;
/// Upper bound on simulated steps per skill (4 s).
pub const SETTLE_STEPS_MAX: u32 = 240;
/// Height of the gripper above a container's rim when it opens.
pub const RELEASE_CLEARANCE_M: f32 = 0.06;

/// An object resting on the table (or inside a container).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Body {
    /// Half extents of the object's box, metres.
    pub half: [f32; 3],
    pub pos: [f32; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub rot: [f32; 4],
}

/// An open-top container (a box, the drum, an area tray).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Container {
    pub name: String,
    /// Centre of the floor, `(x, z)`.
    pub center: [f32; 2],
    /// Inner half extents `(x, z)`.
    pub half_inner: [f32; 2],
    pub wall_height: f32,
}

const WALL_THICKNESS: f32 = 0.01;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Table {
    /// Objects at rest, by canonical name (sorted: the build order of the
    /// rapier world, hence part of determinism).
    pub bodies: BTreeMap<String, Body>,
    pub containers: Vec<Container>,
    /// Horizontal reach of the arm from the base at the origin.
    pub reach_m: f32,
}

/// Where a released object came to rest.
#[derive(Clone, Debug, PartialEq)]
pub struct Landing {
    pub pos: [f32; 3],
    /// The container it rests in, if any.
    pub container: Option<String>,
    pub steps: u32,
}

impl Table {
    pub fn new(reach_m: f32) -> Table {
        Table { bodies: BTreeMap::new(), containers: Vec::new(), reach_m }
    }

    /// Puts `name` at rest on the table top at `(x, z)`.
    pub fn place(&mut self, name: &str, half: [f32; 3], x: f32, z: f32) {
        self.bodies.insert(name.to_string(), Body { half, pos: [x, half[1], z], rot: [0.0, 0.0, 0.0, 1.0] });
    }

    pub fn add_container(&mut self, name: &str, x: f32, z: f32, half_inner: [f32; 2], wall_height: f32) {
        self.containers.push(Container { name: name.to_string(), center: [x, z], half_inner, wall_height });
    }

    pub fn container(&self, name: &str) -> Option<&Container> {
        self.containers.iter().find(|c| c.name == name)
    }

    /// Horizontal distance from the arm's base.
    pub fn distance(pos: [f32; 3]) -> f32 {
        (pos[0] * pos[0] + pos[2] * pos[2]).sqrt()
    }

    /// Whether the arm reaches `name` where it rests.
    pub fn reachable(&self, name: &str) -> bool {
        self.bodies.get(name).is_some_and(|b| Table::distance(b.pos) <= self.reach_m)
    }

    /// The container `pos` lies in, if any.
    pub fn container_at(&self, pos: [f32; 3]) -> Option<&Container> {
        self.containers.iter().find(|c| {
            (pos[0] - c.center[0]).abs() <= c.half_inner[0]
                && (pos[2] - c.center[1]).abs() <= c.half_inner[1]
                && pos[1] <= c.wall_height + 0.05
        })
    }

    /// The container `name` rests in, if any.
    pub fn container_of(&self, name: &str) -> Option<String> {
        self.bodies.get(name).and_then(|b| self.container_at(b.pos)).map(|c| c.name.clone())
    }

    /// Objects inside container `name`, sorted.
    pub fn contents(&self, container: &str) -> Vec<String> {
        self.bodies.keys().filter(|n| self.container_of(n).as_deref() == Some(container)).cloned().collect()
    }

    /// Objects on the table top (in no container), sorted.
    pub fn loose(&self) -> Vec<String> {
        self.bodies.keys().filter(|n| self.container_of(n).is_none()).cloned().collect()
    }

    /// Lifts `name` off the table into the gripper.
    pub fn lift(&mut self, name: &str) -> Option<Body> {
        self.bodies.remove(name)
    }

    /// Moves a resting object out of the arm's reach (a perturbation): along
    /// its bearing from the base to `distance_m`.
    pub fn push_out_of_reach(&mut self, name: &str, distance_m: f32) {
        if let Some(b) = self.bodies.get_mut(name) {
            let d = Table::distance(b.pos).max(1e-3);
            let (ux, uz) = if Table::distance(b.pos) < 1e-3 { (1.0, 0.0) } else { (b.pos[0] / d, b.pos[2] / d) };
            b.pos[0] = ux * distance_m;
            b.pos[2] = uz * distance_m;
        }
    }

    /// Release point over the middle of container `name`.
    pub fn above(&self, container: &str, body: &Body) -> Option<[f32; 3]> {
        let c = self.container(container)?;
        Some([c.center[0], c.wall_height + RELEASE_CLEARANCE_M + body.half[1], c.center[1]])
    }

    /// Drops `body` (held as `name`) from `at` with velocity `vel`, lets the
    /// rapier world run until it rests, and records the rest poses of every
    /// object it touched.
    pub fn release(&mut self, name: &str, body: Body, at: [f32; 3], vel: [f32; 3]) -> Landing {
        let mut world = PhysicsWorld::new();
        world.integration_parameters.dt = DT;
        // Table top: its upper face is y = 0.
        let ground = world.bodies.insert(RigidBodyBuilder::fixed().translation(Vector::new(0.0, -0.05, 0.0)));
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(3.0, 0.05, 3.0).friction(0.8),
            ground,
            &mut world.bodies,
        );
        for c in &self.containers {
            let (cx, cz) = (c.center[0], c.center[1]);
            let (hx, hz) = (c.half_inner[0], c.half_inner[1]);
            let hh = c.wall_height / 2.0;
            let t = WALL_THICKNESS / 2.0;
            let parts = [
                (Vector::new(cx - hx - t, hh, cz), Vector::new(t, hh, hz + 2.0 * t)),
                (Vector::new(cx + hx + t, hh, cz), Vector::new(t, hh, hz + 2.0 * t)),
                (Vector::new(cx, hh, cz - hz - t), Vector::new(hx, hh, t)),
                (Vector::new(cx, hh, cz + hz + t), Vector::new(hx, hh, t)),
            ];
            for (pos, half) in parts {
                let h = world.bodies.insert(RigidBodyBuilder::fixed().translation(pos));
                world.colliders.insert_with_parent(
                    ColliderBuilder::cuboid(half.x, half.y, half.z).friction(0.6),
                    h,
                    &mut world.bodies,
                );
            }
        }
        let mut handles = Vec::new();
        for (n, b) in &self.bodies {
            let h = world.bodies.insert(RigidBodyBuilder::dynamic().pose(pose_of(b.pos, b.rot)).sleeping(true));
            world.colliders.insert_with_parent(
                ColliderBuilder::cuboid(b.half[0], b.half[1], b.half[2]).friction(0.7).density(300.0),
                h,
                &mut world.bodies,
            );
            handles.push((n.clone(), h, b.half));
        }
        let moving = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(pose_of(at, body.rot))
                .linvel(Vector::new(vel[0], vel[1], vel[2]))
                .ccd_enabled(true),
        );
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(body.half[0], body.half[1], body.half[2]).friction(0.7).density(300.0),
            moving,
            &mut world.bodies,
        );
        let mut steps = 0;
        while steps < SETTLE_STEPS_MAX {
            world.step();
            steps += 1;
            if world.bodies[moving].is_sleeping() {
                break;
            }
        }
        for (n, h, half) in handles {
            let rb = &world.bodies[h];
            self.bodies.insert(n, body_of(rb, half));
        }
        let rb = &world.bodies[moving];
        let rest = body_of(rb, body.half);
        let pos = rest.pos;
        self.bodies.insert(name.to_string(), rest);
        Landing { pos, container: self.container_at(pos).map(|c| c.name.clone()), steps }
    }
}

fn pose_of(pos: [f32; 3], rot: [f32; 4]) -> Pose {
    Pose::from_parts(
        Vector::new(pos[0], pos[1], pos[2]),
        Rotation::from_xyzw(rot[0], rot[1], rot[2], rot[3]).normalize(),
    )
}

fn body_of(rb: &RigidBody, half: [f32; 3]) -> Body {
    let t = rb.translation();
    let r = rb.rotation();
    Body { half, pos: [t.x, t.y, t.z], rot: [r.x, r.y, r.z, r.w] }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> Table {
        let mut t = Table::new(0.8);
        t.add_container("box_a", 0.3, 0.3, [0.08, 0.08], 0.08);
        t.place("cube", [0.02; 3], 0.4, -0.2);
        t.place("other", [0.02; 3], -0.3, 0.1);
        t
    }

    #[test]
    fn release_over_container_lands_inside() {
        let mut t = table();
        let b = t.lift("cube").unwrap();
        let at = t.above("box_a", &b).unwrap();
        let l = t.release("cube", b, at, [0.0; 3]);
        assert_eq!(l.container.as_deref(), Some("box_a"), "{l:?}");
        assert_eq!(t.contents("box_a"), vec!["cube".to_string()]);
    }

    #[test]
    fn release_over_table_lands_loose() {
        let mut t = table();
        let b = t.lift("cube").unwrap();
        let l = t.release("cube", b, [0.0, 0.1, -0.3], [0.3, 0.0, 0.0]);
        assert_eq!(l.container, None);
        assert!(l.pos[1] < 0.05, "{l:?}");
    }

    #[test]
    fn release_is_deterministic_and_snapshot_exact() {
        let mut a = table();
        let snap = a.clone();
        let b = a.lift("cube").unwrap();
        let at = a.above("box_a", &b).unwrap();
        a.release("cube", b, at, [0.1, 0.0, 0.0]);
        let mut c = snap.clone();
        let b = c.lift("cube").unwrap();
        c.release("cube", b, at, [0.1, 0.0, 0.0]);
        assert_eq!(a, c);
    }

    #[test]
    fn reach() {
        let mut t = table();
        assert!(t.reachable("cube"));
        t.push_out_of_reach("cube", 1.1);
        assert!(!t.reachable("cube"));
    }
}
