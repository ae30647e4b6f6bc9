//! Infraction events and the route criteria of the CARLA leaderboard 1.0.
//!
//! [`Criteria`] holds every threshold as a field (defaults from the leaderboard's code, see
//! the field docs); [`Monitor`] watches the ego each step and emits [`Infraction`]s with the
//! time, the position and the other party, and decides when a route ends.
//!
//! Choices where a 2D world differs from CARLA's, and where we follow it:
//! - *Collisions* of every kind come from the physics' contact events, as LB1's
//!   `CollisionTest` reads CARLA's collision sensor: with walkers, vehicles and the static
//!   layout, which is the building line beyond the sidewalk ([`crate::layout`]), never the
//!   sidewalk, the kerb or a lane line (LB1 skips `static.sidewalk` by name). Leaving the
//!   lanes is scored by the outside-lanes rule alone. De-duplication is LB1's: the same actor
//!   within 5 s, or within 3 m of a registered collision (measured at the ego's position,
//!   as LB1 does). Layout contacts skip the same-actor rule, since CARLA's layout is many
//!   actors and ours is one body, and are de-duplicated by the 3 m rule alone.
//! - *Red light* is LB1's `RunningRedLightTest` ([`red_light`]): the segment behind the ego's
//!   centre crossing a red stop line of its own lane, swept over the step because we run at
//!   10 Hz where LB1 runs at 20.
//! - *Route progress* looks up to [`Criteria::progress_window`] waypoints ahead, not the
//!   leaderboard's 3: it runs at 20 Hz, we at 10 Hz, and highway speeds pass more than one 1 m
//!   waypoint a step.
//! - *Outside route lanes* follows the leaderboard's `OutsideRouteLanesTest`: route progress
//!   made while off every driving lane (farther than half the lane width + 1.3 m from its
//!   centre) or in a lane against its direction, outside junctions.

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::geom::{point_in_polygon, wrap_angle, Pose};
use crate::map::{LaneGraph, Route, StopSignId};
use crate::physics::BodyKind;

mod red_light;

use red_light::RedLightTest;
pub use red_light::{RED_LIGHT_DISTANCE, TAIL_FAR_MARGIN, TAIL_NEAR_SHARE};

/// Leaderboard 1.0 criteria parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Criteria {
    /// Seconds below `blocked_speed` that end the route as blocked (LB1: 180 s).
    pub blocked_seconds: f32,
    /// Speed under which the ego counts as standing [m/s] (LB1: 0.1).
    pub blocked_speed: f32,
    /// Route timeout per metre of route [s/m] (LB1: 0.8).
    pub timeout_seconds_per_metre: f32,
    /// Route timeout constant [s] (LB1: 5).
    pub timeout_base_seconds: f32,
    /// Distance to the route that ends it as deviated [m] (LB1: 30).
    pub deviation_distance: f32,
    /// Distance beyond which route progress counts as off-route progress [m] (LB1: 15).
    pub off_route_distance: f32,
    /// Share of the route driven off-route that ends it as deviated (LB1: 0.3).
    pub off_route_share: f32,
    /// Completion share over which, near the end, the route counts as completed (LB1: 0.99).
    pub completion_share: f32,
    /// Distance to the last waypoint within which completion counts [m] (LB1: 10).
    pub completion_distance: f32,
    /// Margin beyond half a lane width that counts as outside the lanes [m] (LB1: 1.3).
    pub outside_lane_margin: f32,
    /// Speed a stop at a stop sign must fall below [m/s] (LB1: 0.1).
    pub stop_speed: f32,
    /// Seconds during which a second collision with the same actor is ignored (LB1: 5).
    pub collision_same_actor_seconds: f32,
    /// A collision within this distance of a registered one is ignored [m] (LB1: 3).
    pub collision_merge_distance: f32,
    /// Registered collision points are forgotten beyond this distance [m] (LB1: 5).
    pub collision_forget_distance: f32,
    /// Route waypoints searched ahead for progress (LB1: 3 at 20 Hz; see the module docs).
    pub progress_window: usize,
    /// Whether any collision ends the episode (data collection; LB1: false).
    pub terminate_on_collision: bool,
    /// Whether a red-light or stop-sign run ends the episode (data collection; LB1: false).
    pub terminate_on_traffic_rule: bool,
}

impl Default for Criteria {
    fn default() -> Self {
        Self {
            blocked_seconds: 180.0,
            blocked_speed: 0.1,
            timeout_seconds_per_metre: 0.8,
            timeout_base_seconds: 5.0,
            deviation_distance: 30.0,
            off_route_distance: 15.0,
            off_route_share: 0.3,
            completion_share: 0.99,
            completion_distance: 10.0,
            outside_lane_margin: 1.3,
            stop_speed: 0.1,
            collision_same_actor_seconds: 5.0,
            collision_merge_distance: 3.0,
            collision_forget_distance: 5.0,
            progress_window: 10,
            terminate_on_collision: false,
            terminate_on_traffic_rule: false,
        }
    }
}

/// Route waypoints (1 m apart) searched ahead for a stop sign to target (Roach: 20).
pub const STOP_LOOKAHEAD: usize = 20;

/// Who the ego collided with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Party {
    /// A walker, by id.
    Walker(u32),
    /// A background vehicle, by id.
    Vehicle(u32),
    /// The static layout (the building line beyond the sidewalk).
    Layout,
}

/// What happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InfractionKind {
    /// Collision with a walker (×0.50).
    CollisionWalker,
    /// Collision with a vehicle (×0.60).
    CollisionVehicle,
    /// Collision with the layout (×0.65).
    CollisionLayout,
    /// Red light run (×0.70).
    RedLight,
    /// Stop sign run (×0.80).
    StopSign,
    /// Route deviation (ends the route).
    RouteDeviation,
    /// Agent blocked (ends the route).
    AgentBlocked,
    /// Route timeout (ends the route).
    Timeout,
}

/// An infraction event.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Infraction {
    /// What happened.
    pub kind: InfractionKind,
    /// Simulation time [s].
    pub time: f32,
    /// Where [m].
    pub position: [f32; 2],
    /// The other party, for collisions.
    pub other: Option<Party>,
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// Route completed.
    Completed,
    /// Drove too far from the route.
    RouteDeviation,
    /// Stood still too long.
    Blocked,
    /// Ran out of time.
    Timeout,
    /// Collided, with `Criteria::terminate_on_collision`.
    Collision,
    /// Ran a red light, with `Criteria::terminate_on_traffic_rule`.
    RedLight,
    /// Ran a stop sign, with `Criteria::terminate_on_traffic_rule`.
    StopSign,
    /// The scenario's step limit.
    StepLimit,
}

/// The ego state the monitor needs.
#[derive(Clone, Copy, Debug)]
pub struct EgoSample {
    /// Pose now.
    pub pose: Pose,
    /// Pose before the step.
    pub prev_pose: Pose,
    /// Speed [m/s].
    pub speed: f32,
    /// Half length [m].
    pub half_length: f32,
    /// Half width [m].
    pub half_width: f32,
    /// Simulation time after the step [s].
    pub time: f32,
    /// Step length [s].
    pub dt: f32,
}

/// Watches the ego along its route.
#[derive(Clone, Debug)]
pub struct Monitor {
    criteria: Criteria,
    /// Cumulative route distance at each waypoint [m].
    cum: Vec<f32>,
    /// Furthest passed waypoint.
    index: usize,
    /// Route length [m].
    length: f32,
    /// Route progress made while outside lanes [m].
    outside_m: f32,
    /// Route progress made while farther than `off_route_distance` [m].
    off_route_m: f32,
    standing_for: f32,
    timeout: f32,
    collisions: Vec<(Party, f32, Vec2)>,
    red_light: RedLightTest,
    stop_affected: Option<(StopSignId, f32)>,
    /// The stop sign ahead on the route (Roach's "targeted" sign) and whether the ego has
    /// completed its stop there.
    stop_targeted: Option<(StopSignId, bool)>,
    completed: bool,
}

/// The monitor's summary of a route so far.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Route completion in percent (0–100).
    pub completion: f32,
    /// Route length [m].
    pub route_length: f32,
    /// Route progress made outside the lanes [m].
    pub outside_lanes_m: f32,
    /// Whether the route was completed.
    pub completed: bool,
}

impl Monitor {
    /// A monitor for `route`.
    pub fn new(route: &Route, criteria: Criteria) -> Self {
        let pts = route.line.points();
        let mut cum = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        cum.push(0.0);
        for w in pts.windows(2) {
            acc += w[0].distance(w[1]);
            cum.push(acc);
        }
        let timeout = criteria.timeout_seconds_per_metre * acc + criteria.timeout_base_seconds;
        Self {
            criteria,
            cum,
            index: 0,
            length: acc,
            outside_m: 0.0,
            off_route_m: 0.0,
            standing_for: 0.0,
            timeout: timeout.floor(),
            collisions: Vec::new(),
            red_light: RedLightTest::default(),
            stop_affected: None,
            stop_targeted: None,
            completed: false,
        }
    }

    /// The criteria in force.
    pub fn criteria(&self) -> &Criteria {
        &self.criteria
    }

    /// Route completion so far.
    pub fn progress(&self) -> Progress {
        let completion = if self.completed {
            100.0
        } else {
            100.0 * self.cum[self.index] / self.length.max(1e-6)
        };
        Progress {
            completion,
            route_length: self.length,
            outside_lanes_m: self.outside_m,
            completed: self.completed,
        }
    }

    /// Index of the furthest passed route waypoint.
    pub fn route_index(&self) -> usize {
        self.index
    }

    /// Observes one step: the ego after it (with the time) and the parties of the physics
    /// contacts with the ego that started during it. Appends events to `events` and returns a termination.
    pub fn observe(
        &mut self,
        map: &LaneGraph,
        route: &Route,
        ego: &EgoSample,
        contacts: &[BodyKind],
        events: &mut Vec<Infraction>,
    ) -> Option<Termination> {
        let (t, dt) = (ego.time, ego.dt);
        let c = self.criteria.clone();
        let pos = ego.pose.pos;
        let at = |kind, other| Infraction {
            kind,
            time: t,
            position: [pos.x, pos.y],
            other,
        };
        let events_before = events.len();

        // Collisions: the physics' contact events with other actors and the static layout.
        self.collisions
            .retain(|(_, _, p)| p.distance(pos) <= c.collision_forget_distance);
        for other in contacts {
            let (party, kind) = match *other {
                BodyKind::Vehicle(id) => (Party::Vehicle(id), InfractionKind::CollisionVehicle),
                BodyKind::Walker(id) => (Party::Walker(id), InfractionKind::CollisionWalker),
                BodyKind::Layout => (Party::Layout, InfractionKind::CollisionLayout),
                BodyKind::Ego => continue,
            };
            if self.register_collision(party, t, pos) {
                events.push(at(kind, Some(party)));
            }
        }

        self.red_light.observe(map, ego, events);
        self.target_stop_sign(map, route, ego);
        self.stop_signs(map, ego, t, events);

        // Route progress.
        let pts = route.line.points();
        let before = self.cum[self.index];
        let last = pts.len() - 1;
        let end = (self.index + c.progress_window).min(last);
        for i in (self.index + 1)..=end {
            let fwd = if i < last {
                pts[i + 1] - pts[i]
            } else {
                pts[i] - pts[i - 1]
            };
            if (pos - pts[i]).dot(fwd) > 0.0 {
                self.index = i;
            }
        }
        let gained = self.cum[self.index] - before;

        // Outside lanes / wrong direction.
        if gained > 0.0 && self.outside_lanes(map, &ego.pose) {
            self.outside_m += gained;
        }

        // Route deviation.
        let search_end = (self.index + 5).min(last);
        let dist = pts[self.index..=search_end]
            .iter()
            .map(|p| p.distance(pos))
            .fold(f32::INFINITY, f32::min);
        if dist > c.off_route_distance {
            self.off_route_m += gained;
        }
        let deviated =
            dist >= c.deviation_distance || self.off_route_m > c.off_route_share * self.length;

        // Completion.
        let share = self.cum[self.index] / self.length.max(1e-6);
        if share > c.completion_share && pos.distance(pts[last]) < c.completion_distance {
            self.completed = true;
            return Some(Termination::Completed);
        }
        if deviated {
            events.push(at(InfractionKind::RouteDeviation, None));
            return Some(Termination::RouteDeviation);
        }
        // Blocked and timeout.
        if ego.speed < c.blocked_speed {
            self.standing_for += dt;
        } else {
            self.standing_for = 0.0;
        }
        if self.standing_for > c.blocked_seconds {
            events.push(at(InfractionKind::AgentBlocked, None));
            return Some(Termination::Blocked);
        }
        if t > self.timeout {
            events.push(at(InfractionKind::Timeout, None));
            return Some(Termination::Timeout);
        }
        let collided = events[events_before..].iter().any(|e| {
            matches!(
                e.kind,
                InfractionKind::CollisionWalker
                    | InfractionKind::CollisionVehicle
                    | InfractionKind::CollisionLayout
            )
        });
        if collided && c.terminate_on_collision {
            return Some(Termination::Collision);
        }
        if c.terminate_on_traffic_rule {
            for e in &events[events_before..] {
                match e.kind {
                    InfractionKind::RedLight => return Some(Termination::RedLight),
                    InfractionKind::StopSign => return Some(Termination::StopSign),
                    _ => {}
                }
            }
        }
        None
    }

    /// Applies the leaderboard's de-duplication; true when the collision counts.
    fn register_collision(&mut self, party: Party, t: f32, p: Vec2) -> bool {
        let c = &self.criteria;
        let same_actor_recent = party != Party::Layout
            && self
                .collisions
                .iter()
                .any(|(q, when, _)| *q == party && t - when < c.collision_same_actor_seconds);
        let near_registered = self
            .collisions
            .iter()
            .any(|(_, _, q)| q.distance(p) < c.collision_merge_distance);
        if same_actor_recent || near_registered {
            return false;
        }
        self.collisions.push((party, t, p));
        true
    }

    fn outside_lanes(&self, map: &LaneGraph, pose: &Pose) -> bool {
        let Some(hit) = map.nearest_lane(pose.pos, 30.0) else {
            return true;
        };
        let lane = map.lane(hit.lane);
        if hit.distance > lane.width / 2.0 + self.criteria.outside_lane_margin {
            return true;
        }
        if lane.junction.is_some()
            || map
                .junctions
                .iter()
                .any(|j| point_in_polygon(pose.pos, &j.polygon))
        {
            return false;
        }
        // Wrong lane: the nearest lane points against the ego and no aligned lane is as close.
        let against =
            wrap_angle(lane.centre.heading_at(hit.s) - pose.yaw).abs() > 150f32.to_radians();
        if !against {
            return false;
        }
        let aligned = map.nearest_lane_aligned(
            pose.pos,
            pose.yaw,
            120f32.to_radians(),
            lane.width / 2.0 + 0.01,
        );
        aligned.is_none()
    }

    fn stop_signs(
        &mut self,
        map: &LaneGraph,
        ego: &EgoSample,
        t: f32,
        events: &mut Vec<Infraction>,
    ) {
        let pos = ego.pose.pos;
        let inside = map.stop_signs.iter().enumerate().find(|(_, s)| {
            let lane = map.lane(s.lane);
            point_in_polygon(pos, &s.zone)
                && wrap_angle(lane.centre.heading_at(lane.length()) - ego.pose.yaw).abs()
                    < std::f32::consts::FRAC_PI_2
        });
        let inside = inside.map(|(i, _)| i as StopSignId);
        if let Some((id, _)) = self.stop_affected {
            if inside != Some(id) {
                // Left the zone of an affected sign: a run unless its stop was completed.
                let completed = matches!(self.stop_targeted, Some((t, true)) if t == id)
                    || self
                        .stop_affected
                        .is_some_and(|(_, v)| v < self.criteria.stop_speed);
                if !completed {
                    events.push(Infraction {
                        kind: InfractionKind::StopSign,
                        time: t,
                        position: [pos.x, pos.y],
                        other: None,
                    });
                }
                self.stop_affected = None;
            }
        }
        if let Some(i) = inside {
            let min_speed = match self.stop_affected {
                Some((id, v)) if id == i => v.min(ego.speed),
                _ => ego.speed,
            };
            self.stop_affected = Some((i, min_speed));
        }
    }
}

impl Monitor {
    /// The targeted stop sign whose stop is not completed yet (the one the BEV draws).
    pub fn pending_stop_sign(&self) -> Option<StopSignId> {
        self.stop_targeted
            .filter(|(_, done)| !done)
            .map(|(id, _)| id)
    }

    /// Roach's targeting: a sign is targeted while the ego, or one of the next
    /// [`STOP_LOOKAHEAD`] route waypoints, lies in its zone (heading along its lane). The stop
    /// is completed once the ego is below the stop speed while the sign is targeted; it stays
    /// completed until another sign is targeted or none is in reach.
    fn target_stop_sign(&mut self, map: &LaneGraph, route: &Route, ego: &EgoSample) {
        let pts = route.line.points();
        let ahead =
            &pts[self.index.min(pts.len() - 1)..(self.index + STOP_LOOKAHEAD).min(pts.len())];
        let found = map.stop_signs.iter().enumerate().find(|(_, s)| {
            let lane = map.lane(s.lane);
            let aligned = wrap_angle(lane.centre.heading_at(lane.length()) - ego.pose.yaw).abs()
                < std::f32::consts::FRAC_PI_2;
            aligned
                && (point_in_polygon(ego.pose.pos, &s.zone)
                    || ahead.iter().any(|p| point_in_polygon(*p, &s.zone)))
        });
        let Some((id, _)) = found else {
            self.stop_targeted = None;
            return;
        };
        let id = id as StopSignId;
        let done = matches!(self.stop_targeted, Some((t, true)) if t == id)
            || ego.speed < self.criteria.stop_speed;
        self.stop_targeted = Some((id, done));
    }

    /// The targeted stop sign and whether its stop has been completed.
    pub fn stop_sign_status(&self) -> Option<(StopSignId, bool)> {
        self.stop_targeted
    }
}
