//! Rigid-body physics of the ego and the contacts between all actors, on rapier2d.
//!
//! # What lives here
//!
//! * **The ego** is a rapier *dynamic* body with a cuboid collider the size of its box. Rapier
//!   handles its integration and its contacts; this module computes the road forces of a
//!   single-track (bicycle) vehicle model every substep and applies them as a force at the
//!   centre of mass (which is the box centre, i.e. the ego pose) and a yaw torque.
//! * **Background vehicles and walkers** are *kinematic* bodies. The caller sets their pose
//!   once per control step ([`Physics::set_kinematic_target`]); they move there over the step
//!   and push the ego if it hits them (a kinematic body has infinite mass). Contacts between
//!   two kinematic bodies are detected too (`KINEMATIC_KINEMATIC`), except walker–walker pairs,
//!   which crowds would make noisy and which nobody scores.
//! * **The static layout** is one *fixed* body ([`Physics::set_layout`]) whose colliders are
//!   the map's building line ([`crate::layout`]) as parry polylines. Only the ego collides
//!   with it (collision groups, which rapier's broad phase applies before making a pair),
//!   solidly, so a car driven into it stops as it would at a CARLA wall, and the contact is
//!   reported like any other ([`BodyKind::Layout`]; once while any of its colliders touches).
//!   It is inserted after the other bodies and adds no constraint until the ego touches it,
//!   so episodes that never reach it are bit for bit those of a world without it.
//! * **Contact events**: [`Physics::step`] returns the contacts that *started* during the
//!   control step (rapier `CollisionEvent::Started`, which fires within rapier's 2 cm
//!   prediction distance), once per pair, sorted. A pair that stays in contact is not reported
//!   again; one that separates is re-armed only after
//!   [`PhysicsParams::contact_rearm_steps`] control steps apart, because rapier's touching
//!   state flickers while boxes scrape along each other.
//!
//! # Vehicle model
//!
//! Body frame at the centre of mass: `vx` forward, `vy` left, `r` yaw rate (CCW), front axle at
//! `a` ahead, rear axle at `b` behind, `L = a + b`, road-wheel angle `δ`.
//!
//! * **Steering**: `δ` moves toward `steer × max_steer` at most `max_steer_rate` per second.
//! * **Drive**: `F_d = throttle · min(F_max, P_max / max(vx, 1 m/s))`, split by
//!   `drive_front_share` (front-wheel drive by default).
//! * **Resistance**: drag `½ ρ C_dA vx|vx|`; brake `brake · F_brake` (split by
//!   `brake_front_share`) plus rolling resistance `c_rr m g` act as a Coulomb force: the applied
//!   value is the one that would stop the car within the substep, clamped to ± their maximum.
//!   So brake (or zero throttle) at standstill holds the car exactly at rest, and braking
//!   never makes it go backwards. There is **no reverse gear**: the road forces never take a
//!   car that moves forward (or stands) backwards; only contacts can push it back.
//! * **Lateral tyres**: linear in the slip velocity, `F_y = −C · v_lat / max(|v_long|, v_min)`
//!   per axle (`v_lat`, `v_long` in the wheel frame, so the front sees `δ` exactly, not a
//!   small-angle version). That is `−C · tan α` for `|v_long| ≥ v_min`.
//! * **Friction circle**: per axle, `√(F_x² + F_y²) ≤ μ F_z` with the static loads
//!   `F_z,f = m g b / L`, `F_z,r = m g a / L` (no load transfer); an over-long force vector is
//!   scaled down, which is ideal ABS / traction control (no wheel lock or spin dynamics).
//!
//! # Low speed and stiffness
//!
//! At low speed the slip angle `atan(v_lat / v_long)` is singular and the lateral dynamics
//! `m v / C` become much faster than any affordable substep. Both are handled by one trick:
//! the lateral tyre forces are solved **implicitly** (backward Euler in `vy`, `r`, a 2×2
//! linear system per substep, with `vx` and `δ` frozen), and the slip denominator is floored at
//! `min_slip_speed`. An implicit solve of a very stiff linear law converges to its constraint,
//! here `v_lat,f = v_lat,r = 0`: the kinematic bicycle (`r = v tan δ / L` at the rear axle).
//! So the model blends continuously into a kinematic bicycle below about `min_slip_speed`
//! (1.5 m/s), stays stable at any substep length, and at rest with no command all forces are
//! exactly zero (no creep, no jitter). The friction circle still bounds the constraint forces,
//! so a car pushed sideways slides once the push exceeds `μ F_z`.
//!
//! # Substeps
//!
//! Control runs at 10 Hz. [`Physics::step`] splits the control step into
//! [`PhysicsParams::substeps`] rapier steps (default 4, 25 ms), recomputing the tyre forces
//! each. Thanks to the implicit lateral solve this is about accuracy (steer rate, power
//! limit, contact response), not stability. Kinematic bodies move to their targets linearly
//! over the substeps (yaw along the shortest arc), so their velocity is constant during the
//! step and the contact solver sees the true closing speed instead of one jump per step.
//!
//! # Determinism
//!
//! rapier2d is built with `enhanced-determinism`; bodies are inserted in caller order, the
//! id → body maps are `BTreeMap`s and the contact list is sorted, so the same calls give the
//! same bits.
//!
//! Units: metres, seconds, kilograms, newtons, radians, world frame as in [`crate::geom`].

mod vehicle;

#[cfg(test)]
mod tests;

pub use vehicle::{VehicleParams, GRAVITY};

use std::collections::BTreeMap;
use std::sync::Mutex;

use glam::Vec2;
use rapier2d::prelude::*;

use crate::geom::{wrap_angle, Pose};

/// Who a body is: the ego, a background vehicle or walker with a caller-given id, or the
/// static layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum BodyKind {
    /// The ego vehicle (the dynamic body).
    Ego,
    /// A background vehicle (kinematic).
    Vehicle(u32),
    /// A walker (kinematic).
    Walker(u32),
    /// The static layout (fixed; [`Physics::set_layout`]), which only the ego touches.
    Layout,
}

impl BodyKind {
    fn encode(self) -> u128 {
        match self {
            BodyKind::Ego => 0,
            BodyKind::Vehicle(id) => (1u128 << 32) | id as u128,
            BodyKind::Walker(id) => (2u128 << 32) | id as u128,
            BodyKind::Layout => 3u128 << 32,
        }
    }
    fn decode(v: u128) -> Option<Self> {
        let id = (v & 0xffff_ffff) as u32;
        match v >> 32 {
            0 => Some(BodyKind::Ego),
            1 => Some(BodyKind::Vehicle(id)),
            2 => Some(BodyKind::Walker(id)),
            3 => Some(BodyKind::Layout),
            _ => None,
        }
    }
}

/// The driver's command for one control step. Out-of-range values are clamped, non-finite
/// ones read as 0.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Control {
    /// Throttle [0, 1].
    pub throttle: f32,
    /// Brake [0, 1].
    pub brake: f32,
    /// Steer [−1, 1], positive to the left (counter-clockwise).
    pub steer: f32,
}

impl Control {
    fn sanitized(self) -> Self {
        let c = |v: f32, lo: f32| if v.is_finite() { v.clamp(lo, 1.0) } else { 0.0 };
        Self {
            throttle: c(self.throttle, 0.0),
            brake: c(self.brake, 0.0),
            steer: c(self.steer, -1.0),
        }
    }
}

/// A contact that started during a control step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Contact {
    /// The first party (the smaller [`BodyKind`]; the ego when it is involved).
    pub a: BodyKind,
    /// The second party.
    pub b: BodyKind,
    /// An approximate contact point in the world frame [m] (mean of the first manifold's
    /// points, or the midpoint of the two bodies if rapier gave none).
    pub point: Vec2,
}

/// The ego's kinematic state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoState {
    /// Pose of the box centre (= centre of mass).
    pub pose: Pose,
    /// Velocity of the centre of mass, world frame [m/s].
    pub velocity: Vec2,
    /// Yaw rate [rad/s], counter-clockwise positive.
    pub yaw_rate: f32,
    /// Current road-wheel angle [rad], positive to the left.
    pub steer_angle: f32,
}

impl EgoState {
    /// Speed [m/s].
    pub fn speed(&self) -> f32 {
        self.velocity.length()
    }
    /// Velocity in the vehicle frame: (forward, left) [m/s].
    pub fn local_velocity(&self) -> Vec2 {
        Vec2::new(
            self.velocity.dot(self.pose.forward()),
            self.velocity.dot(self.pose.left()),
        )
    }
}

/// World-level settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhysicsParams {
    /// Rapier steps per [`Physics::step`] call [-] (at least 1).
    pub substeps: u32,
    /// Friction coefficient of body–body contacts [-] (not the road: that is `mu` of `step`).
    pub body_friction: f32,
    /// Control steps a pair must stay apart before a new contact between them is reported
    /// [steps]. Rapier's touching state flickers while two boxes scrape or bounce; without
    /// this one impact would read as several. 0 reports every re-touch.
    pub contact_rearm_steps: u32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            substeps: 4,
            body_friction: 0.3,
            contact_rearm_steps: 10,
        }
    }
}

/// A kinematic actor: its body and where it should be at the end of the step.
struct Kinematic {
    body: RigidBodyHandle,
    start: Pose,
    target: Pose,
}

struct Ego {
    body: RigidBodyHandle,
    params: VehicleParams,
    steer: f32,
}

/// A collision event of rapier, in our terms: (started?, first party, second party, point).
type PairEvent = (bool, BodyKind, BodyKind, Vec2);

/// Collects the collision events (started and stopped, in emission order) of rapier steps.
#[derive(Default)]
struct Collector {
    events: Mutex<Vec<PairEvent>>,
}

impl EventHandler for Collector {
    fn handle_collision_event(
        &self,
        _bodies: &RigidBodySet,
        colliders: &ColliderSet,
        event: CollisionEvent,
        contact_pair: Option<&ContactPair>,
    ) {
        let (started, h1, h2) = match event {
            CollisionEvent::Started(h1, h2, _) => (true, h1, h2),
            CollisionEvent::Stopped(h1, h2, _) => (false, h1, h2),
        };
        let (Some(c1), Some(c2)) = (colliders.get(h1), colliders.get(h2)) else {
            return;
        };
        let (Some(k1), Some(k2)) = (
            BodyKind::decode(c1.user_data),
            BodyKind::decode(c2.user_data),
        ) else {
            return;
        };
        let mut point = 0.5 * (c1.translation() + c2.translation());
        if !started {
            // Nothing to locate.
        } else if let Some(PairContacts::Rigid(rigid)) = contact_pair.map(|p| &p.contacts) {
            if let Some(m) = rigid.manifolds.iter().find(|m| !m.points.is_empty()) {
                let (p1, p2) = (c1.position(), c2.position());
                // The manifold's collider order may differ from the event's.
                let swap = contact_pair.is_some_and(|p| p.collider1 != h1);
                let (p1, p2) = if swap { (p2, p1) } else { (p1, p2) };
                let sum = m.points.iter().fold(Vec2::ZERO, |acc, c| {
                    acc + p1.transform_point(c.local_p1) + p2.transform_point(c.local_p2)
                });
                point = sum / (2 * m.points.len()) as f32;
            }
        }
        let (a, b) = if k1 <= k2 { (k1, k2) } else { (k2, k1) };
        if let Ok(mut v) = self.events.lock() {
            v.push((started, a, b, point));
        }
    }

    fn handle_contact_force_event(
        &self,
        _dt: Real,
        _bodies: &RigidBodySet,
        _colliders: &ColliderSet,
        _contact_pair: &ContactPair,
        _total_force_magnitude: Real,
    ) {
    }

    fn handle_soft_body_tear_event(&self, _soft_bodies: &SoftBodySet, _event: &SoftBodyTearEvent) {}
}

const GROUP_EGO: Group = Group::GROUP_1;
const GROUP_VEHICLE: Group = Group::GROUP_2;
const GROUP_WALKER: Group = Group::GROUP_3;
const GROUP_LAYOUT: Group = Group::GROUP_4;

/// The physics world: one dynamic ego and any number of kinematic vehicles and walkers.
pub struct Physics {
    world: PhysicsWorld,
    params: PhysicsParams,
    ego: Option<Ego>,
    kinematics: BTreeMap<BodyKind, Kinematic>,
    layout: Option<RigidBodyHandle>,
    collector: Collector,
    /// Pairs in contact now, with how many of their collider pairs touch (by rapier's
    /// started/stopped events; the layout is several colliders).
    touching: BTreeMap<(BodyKind, BodyKind), u32>,
    /// Pairs that separated recently, with the control step at which they did.
    released: BTreeMap<(BodyKind, BodyKind), u64>,
    /// Control steps done.
    step_count: u64,
}

fn to_rapier(pose: Pose) -> rapier2d::math::Pose {
    rapier2d::math::Pose::new(pose.pos, pose.yaw)
}

fn pose_of(body: &RigidBody) -> Pose {
    let rot = body.rotation();
    Pose::new(body.translation(), rot.sin().atan2(rot.cos()))
}

fn pose_is_finite(p: &Pose) -> bool {
    p.pos.is_finite() && p.yaw.is_finite()
}

impl Physics {
    /// An empty world (no ego yet).
    pub fn new(params: PhysicsParams) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec2::ZERO;
        let ip = &mut world.integration_parameters;
        ip.num_solver_iterations = 1;
        ip.max_ccd_substeps = 0;
        let params = PhysicsParams {
            substeps: params.substeps.max(1),
            body_friction: if params.body_friction.is_finite() {
                params.body_friction.max(0.0)
            } else {
                0.3
            },
            contact_rearm_steps: params.contact_rearm_steps,
        };
        Self {
            world,
            params,
            ego: None,
            kinematics: BTreeMap::new(),
            layout: None,
            collector: Collector::default(),
            touching: BTreeMap::new(),
            released: BTreeMap::new(),
            step_count: 0,
        }
    }

    /// Places the ego at `pose`, moving forward at `speed` [m/s] (negative reads as 0), with
    /// wheels straight. Replaces any previous ego. Bad parameters are replaced by defaults.
    pub fn spawn_ego(&mut self, pose: Pose, speed: f32, vehicle: VehicleParams) {
        self.remove(BodyKind::Ego);
        let vehicle = vehicle.sanitized();
        let pose = if pose_is_finite(&pose) {
            pose
        } else {
            Pose::default()
        };
        let speed = if speed.is_finite() {
            speed.max(0.0)
        } else {
            0.0
        };
        let rb = RigidBodyBuilder::dynamic()
            .pose(to_rapier(pose))
            .linvel(pose.forward() * speed)
            .can_sleep(false)
            .ccd_enabled(false)
            .additional_mass_properties(MassProperties::new(
                Vec2::ZERO,
                vehicle.mass,
                vehicle.yaw_inertia,
            ));
        let collider = ColliderBuilder::cuboid(0.5 * vehicle.length, 0.5 * vehicle.width)
            .density(0.0)
            .friction(self.params.body_friction)
            .restitution(0.0)
            .user_data(BodyKind::Ego.encode())
            .active_events(ActiveEvents::COLLISION_EVENTS)
            .collision_groups(InteractionGroups::new(
                GROUP_EGO,
                Group::ALL,
                InteractionTestMode::And,
            ));
        let (body, _) = self.world.insert(rb, collider);
        self.ego = Some(Ego {
            body,
            params: vehicle,
            steer: 0.0,
        });
    }

    /// Adds a kinematic vehicle or walker box (half extents [m]) at `pose`, replacing one with
    /// the same kind. Returns `false` (and does nothing) for [`BodyKind::Ego`] or
    /// [`BodyKind::Layout`], a non-finite pose or non-positive extents.
    pub fn add_kinematic(
        &mut self,
        kind: BodyKind,
        pose: Pose,
        half_length: f32,
        half_width: f32,
    ) -> bool {
        let valid = |v: f32| v.is_finite() && v > 0.0;
        if matches!(kind, BodyKind::Ego | BodyKind::Layout)
            || !pose_is_finite(&pose)
            || !valid(half_length)
            || !valid(half_width)
        {
            return false;
        }
        self.remove(kind);
        let (member, filter) = match kind {
            BodyKind::Walker(_) => (GROUP_WALKER, GROUP_EGO | GROUP_VEHICLE),
            _ => (GROUP_VEHICLE, Group::ALL),
        };
        let rb = RigidBodyBuilder::kinematic_position_based().pose(to_rapier(pose));
        let collider = ColliderBuilder::cuboid(half_length, half_width)
            .friction(self.params.body_friction)
            .restitution(0.0)
            .user_data(kind.encode())
            .active_events(ActiveEvents::COLLISION_EVENTS)
            .active_collision_types(
                ActiveCollisionTypes::default() | ActiveCollisionTypes::KINEMATIC_KINEMATIC,
            )
            .collision_groups(InteractionGroups::new(
                member,
                filter,
                InteractionTestMode::And,
            ));
        let (body, _) = self.world.insert(rb, collider);
        self.kinematics.insert(
            kind,
            Kinematic {
                body,
                start: pose,
                target: pose,
            },
        );
        true
    }

    /// Sets where a kinematic body must be at the end of the next [`Physics::step`]; it moves
    /// there linearly over the substeps. Returns `false` for an unknown kind or a non-finite
    /// pose. Without a call the body stays where it is.
    pub fn set_kinematic_target(&mut self, kind: BodyKind, pose: Pose) -> bool {
        match self.kinematics.get_mut(&kind) {
            Some(k) if pose_is_finite(&pose) => {
                k.target = pose;
                true
            }
            _ => false,
        }
    }

    /// Sets the static layout: `shapes` (world coordinates, e.g. the pieces of the map's
    /// building line) as the colliders of one fixed body, solid, that only the ego collides
    /// with; its contacts are reported as [`BodyKind::Layout`], once while any piece touches.
    /// Replaces any previous layout.
    pub fn set_layout(&mut self, shapes: impl IntoIterator<Item = SharedShape>) {
        self.remove(BodyKind::Layout);
        let body = self.world.insert_body(RigidBodyBuilder::fixed());
        for shape in shapes {
            let collider = ColliderBuilder::new(shape)
                .friction(self.params.body_friction)
                .restitution(0.0)
                .user_data(BodyKind::Layout.encode())
                .collision_groups(InteractionGroups::new(
                    GROUP_LAYOUT,
                    GROUP_EGO,
                    InteractionTestMode::And,
                ));
            self.world.insert_collider(collider, Some(body));
        }
        self.layout = Some(body);
    }

    /// Removes a body (the ego and the layout too). Returns whether it existed.
    pub fn remove(&mut self, kind: BodyKind) -> bool {
        let handle = match kind {
            BodyKind::Ego => self.ego.take().map(|e| e.body),
            BodyKind::Layout => self.layout.take(),
            _ => self.kinematics.remove(&kind).map(|k| k.body),
        };
        self.touching.retain(|&(a, b), _| a != kind && b != kind);
        self.released.retain(|&(a, b), _| a != kind && b != kind);
        match handle {
            Some(h) => {
                self.world.remove_body_with_colliders(h, true);
                true
            }
            None => false,
        }
    }

    /// Advances the world by `dt` [s] with the ego command `control` and road friction `mu`
    /// (dry 1.0, wet ≈ 0.7, hard rain ≈ 0.5; non-finite reads as 1, clamped to [0, 2]).
    /// Returns the contacts that started during the step, one per pair, sorted by parties.
    /// A non-positive or non-finite `dt` does nothing.
    pub fn step(&mut self, dt: f32, control: Control, mu: f32) -> Vec<Contact> {
        if !(dt.is_finite() && dt > 0.0) {
            return Vec::new();
        }
        let control = control.sanitized();
        let mu = if mu.is_finite() {
            mu.clamp(0.0, 2.0)
        } else {
            1.0
        };
        let n = self.params.substeps;
        let h = dt / n as f32;
        self.world.integration_parameters.dt = h;
        for k in 1..=n {
            let t = k as f32 / n as f32;
            for kin in self.kinematics.values() {
                if kin.start != kin.target {
                    let pos = kin.start.pos.lerp(kin.target.pos, t);
                    let yaw = kin.start.yaw + wrap_angle(kin.target.yaw - kin.start.yaw) * t;
                    if let Some(body) = self.world.bodies.get_mut(kin.body) {
                        body.set_next_kinematic_position(rapier2d::math::Pose::new(pos, yaw));
                    }
                }
            }
            if let Some(ego) = self.ego.as_mut() {
                if let Some(body) = self.world.bodies.get_mut(ego.body) {
                    let p = &ego.params;
                    let target = control.steer * p.max_steer;
                    let max_d = p.max_steer_rate * h;
                    ego.steer += (target - ego.steer).clamp(-max_d, max_d);
                    let pose = pose_of(body);
                    let v = body.linvel();
                    let (fwd, left) = (pose.forward(), pose.left());
                    let f = vehicle::body_forces(
                        p,
                        v.dot(fwd),
                        v.dot(left),
                        body.angvel(),
                        ego.steer,
                        control.throttle,
                        control.brake,
                        mu,
                        h,
                    );
                    body.reset_forces(false);
                    body.reset_torques(false);
                    body.add_force(fwd * f.force.x + left * f.force.y, true);
                    body.add_torque(f.torque, true);
                }
            }
            self.world.step_with_events(&(), &self.collector);
        }
        for kin in self.kinematics.values_mut() {
            kin.start = kin.target;
        }
        self.step_count += 1;
        let now = self.step_count;
        let events = match self.collector.events.lock() {
            Ok(mut v) => std::mem::take(&mut *v),
            Err(_) => Vec::new(),
        };
        // One report per pair: the first start of a pair that is not touching and has been
        // apart for more than `contact_rearm_steps` (events come in substep order).
        let rearm = u64::from(self.params.contact_rearm_steps);
        let mut out: Vec<Contact> = Vec::new();
        for (started, a, b, point) in events {
            let pair = (a, b);
            if started {
                let armed = self.released.get(&pair).is_none_or(|&t| now - t > rearm);
                let count = self.touching.entry(pair).or_insert(0);
                *count += 1;
                if *count == 1 && armed && !out.iter().any(|c| (c.a, c.b) == pair) {
                    out.push(Contact { a, b, point });
                }
            } else if let Some(count) = self.touching.get_mut(&pair) {
                *count -= 1;
                if *count == 0 {
                    self.touching.remove(&pair);
                    self.released.insert(pair, now);
                }
            }
        }
        self.released.retain(|_, t| now - *t <= rearm);
        out.sort_by_key(|c| (c.a, c.b));
        out
    }

    /// The ego's state, or `None` before [`Physics::spawn_ego`].
    pub fn ego(&self) -> Option<EgoState> {
        let ego = self.ego.as_ref()?;
        let body = self.world.bodies.get(ego.body)?;
        Some(EgoState {
            pose: pose_of(body),
            velocity: body.linvel(),
            yaw_rate: body.angvel(),
            steer_angle: ego.steer,
        })
    }

    /// The current pose of a kinematic body, if it exists.
    pub fn kinematic_pose(&self, kind: BodyKind) -> Option<Pose> {
        let k = self.kinematics.get(&kind)?;
        self.world.bodies.get(k.body).map(pose_of)
    }

    /// Feeds the bits of the ego state (pose, velocity, yaw rate, steer angle) to `h`, for
    /// run digests. Feeds nothing without an ego.
    pub fn digest_into(&self, h: &mut impl FnMut(&[u8])) {
        if let Some(s) = self.ego() {
            for v in [
                s.pose.pos.x,
                s.pose.pos.y,
                s.pose.yaw,
                s.velocity.x,
                s.velocity.y,
                s.yaw_rate,
                s.steer_angle,
            ] {
                h(&v.to_bits().to_le_bytes());
            }
        }
    }
}
