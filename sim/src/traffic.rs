//! Background vehicles: lane following with the Intelligent Driver Model.
//!
//! Each vehicle lives on the lane graph as (lane, arc position s, speed) and drives a random
//! path chosen at each branching from its own seeded stream. Per control step:
//!
//! 1. **Leaders.** Vehicles are sorted by (lane, s) once; a vehicle's leader is the nearest one
//!    ahead on its lane or on the next lanes of its path. On a junction connector, vehicles on
//!    *sibling* connectors (leaving the same lane) near their start count too, because the two
//!    bodies still overlap there. The ego and walkers are found by a corridor test in the
//!    vehicle's frame, so background traffic reacts to the ego wherever it is.
//! 2. **Junction entry.** Before the last lane ahead of a junction ends, the vehicle asks for
//!    the connector it will take: it stops at the line for red (and for yellow when it can
//!    still stop at 6 m/s²), stops at stop signs until it has stood still, and enters only if
//!    no vehicle (nor the ego) is on a conflicting connector, nothing is approaching a
//!    conflicting priority connector when it must yield, and its exit lane has room. The
//!    permission is a reservation that others see at once, so two vehicles processed in the
//!    same step never both enter conflicting connectors.
//! 3. **IDM** gives the acceleration towards the nearest obstacle (leader or stop point);
//!    speed and position are integrated semi-implicitly.
//!
//! **Deadlock.** A vehicle that has not moved for [`STUCK_SECONDS`] while not waiting at a red
//! light or for its own leader chain to a light is removed and respawned on a free lane at
//! least [`RESPAWN_MIN_DISTANCE`] from the ego (outside its view), chosen from the respawn
//! stream; a vehicle whose path reaches a dead end is respawned the same way. This keeps the
//! town flowing whatever happens, and since the choice is seeded it stays deterministic.
//!
//! Background vehicles are kinematic bodies in the physics world: they push the ego if it
//! drives into them but are never pushed themselves, like CARLA's autopilot traffic.

use glam::Vec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::geom::Pose;
use crate::map::{LaneGraph, LaneId, LightState};
use crate::rng::{stream, Digest, Purpose};
use crate::weather::WeatherEffects;

/// Seconds without motion after which a vehicle is respawned.
pub const STUCK_SECONDS: f32 = 60.0;
/// Minimum distance from the ego for a respawn [m].
pub const RESPAWN_MIN_DISTANCE: f32 = 60.0;
/// Comfortable deceleration used to decide whether to stop for yellow [m/s²].
const YELLOW_STOP_DECEL: f32 = 6.0;
/// Hardest deceleration a background vehicle applies [m/s²].
const MAX_DECEL: f32 = 9.0;
/// Minimum spacing between spawned vehicles on a lane [m].
const SPAWN_SPACING: f32 = 12.0;
/// Time-to-line under which a priority vehicle makes a yielding vehicle wait [s].
const YIELD_HORIZON: f32 = 4.0;

/// IDM parameters of one driver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverParams {
    /// Maximum acceleration [m/s²].
    pub accel: f32,
    /// Comfortable deceleration [m/s²].
    pub decel: f32,
    /// Standstill gap [m].
    pub min_gap: f32,
    /// Desired time gap [s].
    pub time_gap: f32,
    /// Desired speed as a fraction of the lane's limit [-].
    pub speed_factor: f32,
}

/// One background vehicle.
#[derive(Clone, Debug)]
pub struct Vehicle {
    /// Stable id (also its physics body id).
    pub id: u32,
    /// Current lane.
    pub lane: LaneId,
    /// Arc position of the centre on `lane` [m].
    pub s: f32,
    /// Speed [m/s].
    pub speed: f32,
    /// Half length [m].
    pub half_length: f32,
    /// Half width [m].
    pub half_width: f32,
    /// Upcoming lanes after `lane`.
    pub path: Vec<LaneId>,
    /// Driver behaviour.
    pub driver: DriverParams,
    /// Seconds spent standing still while not held by a signal.
    pub stuck_for: f32,
    /// Whether it has come to a full stop at the stop sign ending its current lane.
    pub stopped_at_sign: bool,
    /// Whether it holds permission to enter the connector that follows its current lane.
    pub reserved: bool,
    /// Respawn counter, feeding its random stream after a respawn.
    pub generation: u32,
    /// Heading [rad], filtered so that a kinked lane does not swing the body.
    pub yaw: f32,
    /// Its random stream.
    rng: ChaCha8Rng,
}

impl Vehicle {
    /// World pose of the centre: the lane point at `s` with the smoothed heading.
    pub fn pose(&self, map: &LaneGraph) -> Pose {
        Pose::new(map.lane(self.lane).centre.point_at(self.s), self.yaw)
    }
}

/// Share of the heading error corrected each step (a first-order filter).
const YAW_FILTER: f32 = 0.5;

/// The lane's heading around `s`: the chord over ±1.5 m, which irons out the kinks that
/// converted networks have in short connector lanes.
fn chord_heading(map: &LaneGraph, lane: LaneId, s: f32) -> f32 {
    let c = &map.lane(lane).centre;
    let d = c.point_at(s + 1.5) - c.point_at(s - 1.5);
    if d.length_squared() < 1e-6 {
        c.heading_at(s)
    } else {
        d.y.atan2(d.x)
    }
}

/// What the traffic model needs to know about the ego each step.
#[derive(Clone, Copy, Debug)]
pub struct EgoView {
    /// Ego pose.
    pub pose: Pose,
    /// Ego speed [m/s].
    pub speed: f32,
    /// Ego half length [m].
    pub half_length: f32,
    /// Ego half width [m].
    pub half_width: f32,
}

/// Counters for tests and diagnostics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TrafficStats {
    /// Vehicles respawned because they were stuck.
    pub respawned_stuck: u32,
    /// Vehicles respawned because their path ended.
    pub respawned_dead_end: u32,
    /// Times a background vehicle's front crossed a stop line on red.
    pub red_light_runs: u32,
}

/// All background vehicles.
#[derive(Clone, Debug)]
pub struct Traffic {
    /// The vehicles, in id order.
    pub vehicles: Vec<Vehicle>,
    /// Counters.
    pub stats: TrafficStats,
    seed: u64,
    respawn_rng: ChaCha8Rng,
    /// (lane, s, vehicle index) sorted, rebuilt every step.
    order: Vec<(LaneId, f32, u32)>,
    /// Vehicle poses at the start of the step, in vehicle order.
    poses: Vec<Pose>,
}

/// An obstacle ahead: distance from the front bumper [m] and its speed [m/s].
#[derive(Clone, Copy, Debug)]
struct Obstacle {
    gap: f32,
    speed: f32,
}

fn nearer(a: Option<Obstacle>, b: Option<Obstacle>) -> Option<Obstacle> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if y.gap < x.gap { y } else { x }),
        (x, None) => x,
        (None, y) => y,
    }
}

/// IDM acceleration [m/s²] for speed `v` towards desired speed `v0` with an optional obstacle.
pub fn idm_accel(d: &DriverParams, v: f32, v0: f32, obstacle: Option<(f32, f32)>) -> f32 {
    let free = 1.0 - (v / v0.max(0.1)).powi(4);
    let interaction = match obstacle {
        Some((gap, lead_speed)) => {
            let dv = v - lead_speed;
            let s_star =
                d.min_gap + (v * d.time_gap + v * dv / (2.0 * (d.accel * d.decel).sqrt())).max(0.0);
            (s_star / gap.max(0.05)).powi(2)
        }
        None => 0.0,
    };
    d.accel * (free - interaction)
}

impl Traffic {
    /// Spawns `count` vehicles on random lanes outside junctions, spaced apart and away from
    /// `keep_clear` (the ego's start) by at least 15 m.
    pub fn spawn(
        map: &LaneGraph,
        count: usize,
        seed: u64,
        weather: &WeatherEffects,
        keep_clear: Vec2,
    ) -> Self {
        let mut spawn_rng = stream(seed, Purpose::VehicleSpawn, 0);
        let mut t = Traffic {
            vehicles: Vec::with_capacity(count),
            stats: TrafficStats::default(),
            seed,
            respawn_rng: stream(seed, Purpose::Respawn, 0),
            order: Vec::with_capacity(count),
            poses: Vec::with_capacity(count),
        };
        let candidates = spawn_lanes(map);
        if candidates.is_empty() {
            return t;
        }
        let mut attempts = 0;
        while t.vehicles.len() < count && attempts < count * 50 {
            attempts += 1;
            let lane = candidates[spawn_rng.random_range(0..candidates.len())];
            let len = map.lane(lane).length();
            if len < 16.0 {
                continue;
            }
            // Not near the lane's end, where a light may already be red.
            let s = spawn_rng.random_range(3.0..(len - 10.0));
            let p = map.lane(lane).centre.point_at(s);
            if p.distance(keep_clear) < 15.0 || !t.is_free(map, lane, s, p) {
                continue;
            }
            let id = t.vehicles.len() as u32;
            let v = new_vehicle(map, id, 0, lane, s, seed, weather);
            t.vehicles.push(v);
        }
        t
    }

    /// Whether a vehicle can be placed at (lane, s) without touching another.
    fn is_free(&self, map: &LaneGraph, lane: LaneId, s: f32, p: Vec2) -> bool {
        self.vehicles.iter().all(|v| {
            if v.lane == lane {
                (v.s - s).abs() > SPAWN_SPACING
            } else {
                v.pose(map).pos.distance(p) > SPAWN_SPACING * 0.6
            }
        })
    }

    /// Advances every vehicle by `dt` [s] at simulation time `t` [s] (the time after the step).
    /// `walkers` are walker positions.
    pub fn step(
        &mut self,
        map: &LaneGraph,
        dt: f32,
        t: f32,
        ego: &EgoView,
        walkers: &[Vec2],
        weather: &WeatherEffects,
    ) {
        self.order.clear();
        self.order.extend(
            self.vehicles
                .iter()
                .enumerate()
                .map(|(i, v)| (v.lane, v.s, i as u32)),
        );
        self.order
            .sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        self.poses.clear();
        self.poses.extend(self.vehicles.iter().map(|v| v.pose(map)));
        let n = self.vehicles.len();
        let accels: Vec<f32> = (0..n)
            .map(|i| {
                let obstacle = self.obstacle_for(map, i, t, ego, walkers);
                let v = &self.vehicles[i];
                let v0 = map.lane(v.lane).speed_limit * v.driver.speed_factor;
                idm_accel(&v.driver, v.speed, v0, obstacle.map(|o| (o.gap, o.speed)))
                    .max(-MAX_DECEL)
            })
            .collect();
        let mut respawn = Vec::new();
        for (i, (v, a)) in self.vehicles.iter_mut().zip(&accels).enumerate() {
            v.speed = (v.speed + a * dt).max(0.0);
            let before = v.lane;
            let front_before = v.s + v.half_length;
            v.s += v.speed * dt;
            // A red-light run: the front crosses the end of an approach lane on red.
            let before_len = map.lane(before).length();
            if map.lane(before).junction.is_none()
                && front_before <= before_len
                && v.s + v.half_length > before_len
            {
                let signal = v.path.first().and_then(|c| map.lane(*c).signal);
                if signal.is_some_and(|sig| map.signal_state(sig, t) == LightState::Red) {
                    self.stats.red_light_runs += 1;
                }
            }
            if v.speed < 0.1 {
                v.stuck_for += dt;
                if map.lane(v.lane).stop_sign.is_some() && map.lane(v.lane).length() - v.s < 8.0 {
                    v.stopped_at_sign = true;
                }
            } else {
                v.stuck_for = 0.0;
            }
            let mut dead_end = false;
            while v.s > map.lane(v.lane).length() {
                let overflow = v.s - map.lane(v.lane).length();
                if v.path.is_empty() {
                    dead_end = true;
                    break;
                }
                let next = v.path.remove(0);
                v.lane = next;
                v.s = overflow;
                v.reserved = false;
                v.stopped_at_sign = false;
            }
            if v.lane != before || v.path.len() < 3 {
                extend_path(map, v);
            }
            if !dead_end {
                let target = chord_heading(map, v.lane, v.s);
                v.yaw = crate::geom::wrap_angle(
                    v.yaw + YAW_FILTER * crate::geom::wrap_angle(target - v.yaw),
                );
            }
            // STUCK_SECONDS is longer than any red phase, so a queue at a light is not stuck.
            if dead_end {
                respawn.push((i, false));
            } else if v.stuck_for > STUCK_SECONDS {
                respawn.push((i, true));
            }
        }
        for (i, stuck) in respawn {
            if stuck {
                self.stats.respawned_stuck += 1;
            } else {
                self.stats.respawned_dead_end += 1;
            }
            self.respawn(map, i, ego.pose.pos, weather);
        }
    }

    /// Moves vehicle `i` to a free lane far from the ego.
    fn respawn(&mut self, map: &LaneGraph, i: usize, ego: Vec2, weather: &WeatherEffects) {
        let candidates = spawn_lanes(map);
        for _ in 0..200 {
            let lane = candidates[self.respawn_rng.random_range(0..candidates.len())];
            let len = map.lane(lane).length();
            if len < 16.0 {
                continue;
            }
            let s = self.respawn_rng.random_range(3.0..(len - 10.0));
            let p = map.lane(lane).centre.point_at(s);
            if p.distance(ego) < RESPAWN_MIN_DISTANCE {
                continue;
            }
            let others_free = self.vehicles.iter().enumerate().all(|(j, v)| {
                j == i
                    || if v.lane == lane {
                        (v.s - s).abs() > SPAWN_SPACING
                    } else {
                        v.pose(map).pos.distance(p) > SPAWN_SPACING * 0.6
                    }
            });
            if !others_free {
                continue;
            }
            let old = &self.vehicles[i];
            let (id, generation) = (old.id, old.generation + 1);
            self.vehicles[i] = new_vehicle(map, id, generation, lane, s, self.seed, weather);
            return;
        }
        // No free place: stay, try again on the next step.
        self.vehicles[i].stuck_for = 0.0;
    }

    /// The nearest obstacle ahead of vehicle `i`: leaders, junction stops, the ego, walkers.
    fn obstacle_for(
        &mut self,
        map: &LaneGraph,
        i: usize,
        t: f32,
        ego: &EgoView,
        walkers: &[Vec2],
    ) -> Option<Obstacle> {
        let me = &self.vehicles[i];
        let lookahead = (me.speed * 4.0 + 15.0).max(35.0);
        let mut best = self.leader(map, i, lookahead);
        let pose = self.poses[i];
        // Ego in the corridor ahead.
        let local = pose.to_local(ego.pose.pos);
        if local.x > 0.0
            && local.x < lookahead
            && local.y.abs() < me.half_width + ego.half_width + 0.3
        {
            let ego_long = ego.speed * (ego.pose.yaw - pose.yaw).cos();
            best = nearer(
                best,
                Some(Obstacle {
                    gap: local.x - me.half_length - ego.half_length,
                    speed: ego_long.max(0.0),
                }),
            );
        }
        // The ego along the lanes ahead: the straight corridor above misses it on a curve
        // until it is close, and a fast vehicle closing on a slow ego there brakes too late.
        if ego.pose.pos.distance(pose.pos) < lookahead + ego.half_length {
            let mut base = -me.s;
            let lanes = std::iter::once(me.lane).chain(me.path.iter().copied());
            for (k, lane) in lanes.enumerate() {
                if base > lookahead {
                    break;
                }
                let l = map.lane(lane);
                let hit = l.centre.project(ego.pose.pos);
                let aligned =
                    crate::geom::wrap_angle(l.centre.heading_at(hit.s) - ego.pose.yaw).abs() < 1.3;
                if (k > 0 || hit.s > me.s)
                    && aligned
                    && hit.distance < l.width / 2.0 + ego.half_width * 0.5
                {
                    let ego_long = ego.speed * (ego.pose.yaw - l.centre.heading_at(hit.s)).cos();
                    best = nearer(
                        best,
                        Some(Obstacle {
                            gap: base + hit.s - me.half_length - ego.half_length,
                            speed: ego_long.max(0.0),
                        }),
                    );
                    break;
                }
                base += l.length();
            }
        }
        // Any other vehicle close ahead in the corridor, heading roughly the same way: a
        // safety net for lanes that overlap or converge where the map's topology does not
        // say so (converted networks have some near junction corners).
        for (j, o) in self.vehicles.iter().enumerate() {
            if j == i {
                continue;
            }
            let op = self.poses[j];
            if op.pos.distance_squared(pose.pos) > 15.0 * 15.0 {
                continue;
            }
            let l = pose.to_local(op.pos);
            let aligned = crate::geom::wrap_angle(op.yaw - pose.yaw).abs() < 1.3;
            if aligned && l.x > 0.0 && l.x < 12.0 && l.y.abs() < me.half_width + o.half_width + 0.2
            {
                best = nearer(
                    best,
                    Some(Obstacle {
                        gap: l.x - me.half_length - o.half_length,
                        speed: o.speed,
                    }),
                );
            }
        }
        // Walkers in the corridor ahead.
        for w in walkers {
            if w.distance_squared(pose.pos) > 30.0 * 30.0 {
                continue;
            }
            let l = pose.to_local(*w);
            if l.x > 0.0 && l.x < 25.0 && l.y.abs() < me.half_width + 1.2 {
                best = nearer(
                    best,
                    Some(Obstacle {
                        gap: l.x - me.half_length - 1.0,
                        speed: 0.0,
                    }),
                );
            }
        }
        nearer(best, self.junction_stop(map, i, t, ego))
    }

    /// The nearest vehicle ahead along vehicle `i`'s lane and path, within `lookahead` [m].
    fn leader(&self, map: &LaneGraph, i: usize, lookahead: f32) -> Option<Obstacle> {
        let me = &self.vehicles[i];
        let mut base = -me.s;
        let mut best: Option<Obstacle> = None;
        let lanes = std::iter::once(me.lane).chain(me.path.iter().copied());
        for (k, lane) in lanes.enumerate() {
            if base > lookahead {
                break;
            }
            let min_s = if k == 0 { me.s } else { f32::NEG_INFINITY };
            if let Some((s, j)) = self.first_on_lane(lane, min_s, i) {
                let o = &self.vehicles[j];
                best = nearer(
                    best,
                    Some(Obstacle {
                        gap: base + s - me.half_length - o.half_length,
                        speed: o.speed,
                    }),
                );
            }
            // Sibling connectors: bodies overlap near the shared start.
            if map.lane(lane).junction.is_some() && (k > 0 || me.s < 8.0) {
                for &p in &map.lane(lane).predecessors {
                    for &sib in &map.lane(p).successors {
                        if sib == lane {
                            continue;
                        }
                        if let Some((s, j)) = self.first_on_lane(sib, min_s, i) {
                            if s < 8.0 {
                                let o = &self.vehicles[j];
                                best = nearer(
                                    best,
                                    Some(Obstacle {
                                        gap: base + s - me.half_length - o.half_length,
                                        speed: o.speed,
                                    }),
                                );
                            }
                        }
                    }
                }
            }
            if best.is_some() {
                break;
            }
            base += map.lane(lane).length();
        }
        best
    }

    /// The first vehicle on `lane` with s > `min_s`, other than `skip`.
    fn first_on_lane(&self, lane: LaneId, min_s: f32, skip: usize) -> Option<(f32, usize)> {
        let start = self
            .order
            .partition_point(|e| e.0 < lane || (e.0 == lane && e.1 <= min_s));
        self.order[start..]
            .iter()
            .take_while(|e| e.0 == lane)
            .find(|e| e.2 as usize != skip)
            .map(|e| (e.1, e.2 as usize))
    }

    /// A stop point at the end of the first approach lane (along vehicle `i`'s lane and path,
    /// within its decision distance) whose junction it may not enter: a red or yellow light,
    /// a stop sign not yet stopped at, or, for the nearest junction, no reservation. Every
    /// junction entry within reach is checked, so a red light behind a short lane between two
    /// junctions is seen before the first junction is entered.
    fn junction_stop(
        &mut self,
        map: &LaneGraph,
        i: usize,
        t: f32,
        ego: &EgoView,
    ) -> Option<Obstacle> {
        let me = &self.vehicles[i];
        let (cur, speed, half_length, stopped_at_sign) =
            (me.lane, me.speed, me.half_length, me.stopped_at_sign);
        // The path is at most a few lanes: copy it so the vehicle can be updated in the loop.
        let mut path = [0 as LaneId; 8];
        let n = me.path.len().min(path.len());
        path[..n].copy_from_slice(&me.path[..n]);
        let decide_at = (speed * speed / (2.0 * 4.0) + 8.0).max(12.0);
        let mut dist_to_end = map.lane(cur).length() - me.s;
        let mut first_entry = true;
        for idx in 0..n {
            let lane_id = if idx == 0 { cur } else { path[idx - 1] };
            if idx > 0 {
                dist_to_end += map.lane(lane_id).length();
            }
            let to_line = dist_to_end - half_length;
            if to_line > decide_at {
                return None;
            }
            let lane = map.lane(lane_id);
            let connector = map.lane(path[idx]);
            if lane.junction.is_some() || connector.junction.is_none() {
                continue;
            }
            let stop = Some(Obstacle {
                gap: to_line + 0.3,
                speed: 0.0,
            });
            // Signals override a reservation: a light that turns while the vehicle waits
            // behind its leader stops it again. Past the line (front beyond it) it goes on.
            if let Some(sig) = connector.signal {
                let must_stop = match map.signal_state(sig, t) {
                    LightState::Red => to_line > 0.0,
                    LightState::Yellow => {
                        // Stop if it can; also if a slow leader just past the line would keep
                        // it from clearing the line before red.
                        to_line > speed * speed / (2.0 * YELLOW_STOP_DECEL)
                            || self
                                .leader(map, i, to_line + 8.0)
                                .is_some_and(|l| l.gap < to_line + 8.0 && l.speed < 0.5 * speed)
                    }
                    _ => false,
                };
                if must_stop {
                    if first_entry {
                        self.vehicles[i].reserved = false;
                    }
                    return stop;
                }
            }
            if lane.stop_sign.is_some() && (idx > 0 || !stopped_at_sign) {
                return stop;
            }
            if first_entry {
                first_entry = false;
                if !self.vehicles[i].reserved {
                    if !self.may_enter(map, i, idx, t, ego) {
                        return stop;
                    }
                    self.vehicles[i].reserved = true;
                }
            }
        }
        None
    }

    /// Whether vehicle `i` may enter the junction whose first connector is `path[k]` now. SUMO
    /// splits turns into chains of connectors, so the whole chain up to the exit lane is
    /// checked: no conflicting connector of any link may be claimed by another vehicle.
    fn may_enter(&self, map: &LaneGraph, i: usize, k: usize, t: f32, ego: &EgoView) -> bool {
        let me = &self.vehicles[i];
        let chain: Vec<LaneId> = me.path[k..]
            .iter()
            .copied()
            .take_while(|l| map.lane(*l).junction.is_some())
            .collect();
        for &link in &chain {
            let conn = map.lane(link);
            for &other in &conn.conflicts {
                if chain.contains(&other) {
                    continue;
                }
                let busy = self
                    .vehicles
                    .iter()
                    .enumerate()
                    .any(|(j, v)| j != i && claims(map, v, other));
                if busy {
                    return false;
                }
                let oc = map.lane(other);
                let priority_may_go = oc
                    .signal
                    .is_none_or(|s| !map.signal_state(s, t).must_stop());
                if conn.yields && !oc.yields && priority_may_go {
                    // Priority traffic about to enter the conflicting connector.
                    let approaching = self.vehicles.iter().enumerate().any(|(j, v)| {
                        j != i
                            && map.lane(v.lane).junction.is_none()
                            && will_take(map, v, other)
                            && {
                                let d = map.lane(v.lane).length() - v.s;
                                d < 5.0 || d / v.speed.max(0.1) < YIELD_HORIZON
                            }
                    });
                    if approaching {
                        return false;
                    }
                }
                // The ego on or next to a conflicting connector.
                let hit = oc.centre.project(ego.pose.pos);
                if hit.distance < oc.width / 2.0 + ego.half_width
                    && hit.s > 0.5
                    && hit.s < oc.length() - 0.5
                {
                    return false;
                }
            }
            // The ego on this vehicle's own connectors.
            let own = conn.centre.project(ego.pose.pos);
            if own.distance < conn.width / 2.0 + ego.half_width && own.s < conn.length() - 0.5 {
                return false;
            }
        }
        // Room on the exit lane.
        if let Some(&exit) = me.path.get(k + chain.len()) {
            if let Some((s, j)) = self.first_on_lane(exit, f32::NEG_INFINITY, i) {
                let o = &self.vehicles[j];
                if s - o.half_length < me.half_length * 2.0 + 2.0 && o.speed < 1.0 {
                    return false;
                }
            }
        }
        true
    }

    /// World poses of all vehicles, in id order.
    pub fn poses(&self, map: &LaneGraph) -> Vec<Pose> {
        self.vehicles.iter().map(|v| v.pose(map)).collect()
    }

    /// Feeds the traffic state into a digest.
    pub fn digest(&self, d: &mut Digest) {
        for v in &self.vehicles {
            d.u64(((v.id as u64) << 32) | v.lane as u64);
            d.f32(v.s);
            d.f32(v.speed);
            d.f32(v.yaw);
        }
    }
}

/// Whether `v` holds junction connector `lane`: it drives on it, or it is inside the
/// junction or holds a reservation and `lane` lies on the rest of its connector chain.
fn claims(map: &LaneGraph, v: &Vehicle, lane: LaneId) -> bool {
    if v.lane == lane {
        return true;
    }
    if map.lane(v.lane).junction.is_none() && !v.reserved {
        return false;
    }
    will_take(map, v, lane)
}

/// Whether `lane` is on the connector chain at the head of `v`'s path.
fn will_take(map: &LaneGraph, v: &Vehicle, lane: LaneId) -> bool {
    v.path
        .iter()
        .take_while(|l| map.lane(**l).junction.is_some())
        .any(|l| *l == lane)
}

/// Lanes where vehicles may spawn: outside junctions, not ending at a dead end.
fn spawn_lanes(map: &LaneGraph) -> Vec<LaneId> {
    (0..map.lanes.len() as LaneId)
        .filter(|&l| map.lane(l).junction.is_none() && !map.lane(l).successors.is_empty())
        .collect()
}

fn new_vehicle(
    map: &LaneGraph,
    id: u32,
    generation: u32,
    lane: LaneId,
    s: f32,
    seed: u64,
    weather: &WeatherEffects,
) -> Vehicle {
    let mut rng = stream(
        seed,
        Purpose::Vehicle,
        ((generation as u64) << 32) | id as u64,
    );
    let driver = DriverParams {
        accel: rng.random_range(1.6..2.4),
        decel: 3.0,
        min_gap: rng.random_range(2.0..3.0),
        time_gap: rng.random_range(1.0..1.5) * weather.gap_factor,
        speed_factor: rng.random_range(0.8..1.0) * weather.speed_factor,
    };
    let half_length = rng.random_range(2.1..2.5);
    let half_width = rng.random_range(0.9..1.05);
    let mut v = Vehicle {
        id,
        lane,
        s,
        speed: 0.0,
        half_length,
        half_width,
        path: Vec::new(),
        driver,
        stuck_for: 0.0,
        stopped_at_sign: false,
        reserved: false,
        generation,
        yaw: chord_heading(map, lane, s),
        rng,
    };
    v.speed = map.lane(lane).speed_limit * 0.5 * v.driver.speed_factor;
    extend_path(map, &mut v);
    v
}

/// Extends a vehicle's path to at least three lanes ahead with random successors.
fn extend_path(map: &LaneGraph, v: &mut Vehicle) {
    while v.path.len() < 3 {
        let last = *v.path.last().unwrap_or(&v.lane);
        let succ = &map.lane(last).successors;
        if succ.is_empty() {
            return;
        }
        let pick = succ[v.rng.random_range(0..succ.len())];
        v.path.push(pick);
    }
}
