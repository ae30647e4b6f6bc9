//! Roach's dense driving reward (`reference/bev_and_metrics.md` §1.11), exactly.
//!
//! Per step r = r_speed + r_position + r_rotation + r_action + r_terminal:
//!
//! | term | value | constants |
//! |---|---|---|
//! | r_speed | 1 − \|v − v_des\| / v_max | v_des = min(v_max, hazard ramps); v_max = [`Scenario::max_speed`](crate::Scenario::max_speed), Roach's [`V_MAX`] = 6 m/s by default |
//! | r_position | −[`POSITION_WEIGHT`] · lateral distance to the route [m] | 0.5 per m |
//! | r_rotation | −\|heading error\| [rad] | wrapped to [−π, π) |
//! | r_action | −[`ACTION_PENALTY`] if \|steer_t − steer_{t−1}\| > [`STEER_CHANGE`] | 0.1, 0.01 |
//! | r_terminal | −1 on a failed end, −1 − v on an unsafe one | see [`TerminalReward`] |
//!
//! Every hazard slows the desired speed along a linear ramp v_max·clip(d − d₀, 0, 5)/5 (0 m/s at
//! d₀, v_max at d₀ + 5 m); [`detect_hazards`] applies Roach's detection gates:
//! - **vehicle** (d₀ = [`D0_VEHICLE`] = 8 m): among the 10 nearest vehicles within 15 m, the
//!   first, by centre distance, within 9.5 m, with \|bearing\| < 45° and \|relative yaw\| ≤ 150°
//!   (so oncoming traffic does not count);
//! - **walker** (d₀ = [`D0_WALKER`] = 6 m): the nearest walker standing on the drivable area
//!   (not on a sidewalk) within 9.5 m and with \|bearing\| < 162°/(clip(d, 1.5, 10.5) + 0.3);
//! - **traffic light** (d₀ = [`D0_LIGHT`] = 5 m): a red or yellow stop line of the ego's lane
//!   (or of a successor lane shorter than 4 m: Roach's "lane 4 m before the stop line") within
//!   18 m of a point 0.8 half-lengths behind the ego centre, the lane heading within 90° of the
//!   ego's. Where several lines share a lane (a turn arrow beside a straight signal), the one
//!   leading onto the route counts. As Roach's `TrafficLightHandler.get_light_state`, the
//!   point behind the centre only finds the lane and gates the range: the distance the ramp
//!   reads is from the ego *centre* to the stop-line waypoint (`loc_in_ev`, the waypoint in the
//!   ego's own frame);
//! - **stop sign** (d₀ = [`D0_STOP`] = 5 m): the distance to the trigger-zone centre of the
//!   targeted, not yet completed sign: the ego or one of the next 20 route waypoints inside the
//!   zone, the zone centre within 50 m, the lane heading within 90° of the ego's, and no stop
//!   below the criteria's stop speed made inside that zone yet.
//!
//! Because the vehicle gate is 9.5 m, a detected vehicle caps v_des at 0.3·v_max (1.8 m/s), a
//! walker at 0.7·v_max (4.2 m/s).
//!
//! **One desired speed.** [`Hazards::desired_speed`] is also the scripted expert's speed target
//! (see [`crate::expert`]): the demonstrator drives at the speed the reward asks for, as
//! Roach's expert, trained on this reward, does. A scenario that raises v_max moves both. The reference transform for the position and rotation terms is the last passed
//! route waypoint (the monitor's route index), its yaw pointing at the next waypoint, as in
//! Roach's `get_route_transform`.
//!
//! The terminal term depends on who asks ([`TerminalReward`]): Roach's RL terminal (the
//! default of [`crate::Scenario`], for training data) gives −1 on every failed end (route
//! deviation, blocked, timeout, collision) and a further −v [m/s] when the end is unsafe (a
//! collision, or a red light or stop sign run in the ending step). A completed route and a
//! step-limit truncation are not failures and get 0. Roach's *leaderboard* terminal, which
//! MILE's and HsO-VP's normalised reward use, gives no terminal reward at all: the evaluation
//! harness therefore sets [`TerminalReward::None`].

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::env::Env;
use crate::geom::{point_in_polygon, wrap_angle, Pose};
use crate::infractions::{Infraction, InfractionKind, Termination};
use crate::map::{LaneGraph, Route};

/// Roach's speed cap of the speed term and top of every hazard ramp [m/s] (`_maxium_speed`):
/// the default of [`crate::Scenario::max_speed`].
pub const V_MAX: f32 = 6.0;
/// Length of a hazard ramp from 0 to v_max [m] (Roach: 5).
pub const RAMP: f32 = 5.0;
/// Distance at which a vehicle ahead asks for a standstill [m] (Roach: 8).
pub const D0_VEHICLE: f32 = 8.0;
/// Distance at which a walker on the road asks for a standstill [m] (Roach: 6).
pub const D0_WALKER: f32 = 6.0;
/// Distance to a red or yellow stop line that asks for a standstill [m] (Roach: 5).
pub const D0_LIGHT: f32 = 5.0;
/// Distance to the stop-sign zone centre that asks for a standstill [m] (Roach: 5).
pub const D0_STOP: f32 = 5.0;
/// Vehicles and walkers count within this centre distance [m] (Roach: 9.5).
pub const HAZARD_RANGE: f32 = 9.5;
/// Vehicles are searched among the nearest [`VEHICLE_CANDIDATES`] within this radius [m].
pub const VEHICLE_SEARCH_RADIUS: f32 = 15.0;
/// How many nearest vehicles are candidates (Roach: 10).
pub const VEHICLE_CANDIDATES: usize = 10;
/// Largest bearing of a vehicle that counts [deg] (Roach: 45).
pub const VEHICLE_BEARING_DEG: f32 = 45.0;
/// Largest relative yaw of a vehicle that counts [deg] (Roach: 150).
pub const VEHICLE_REL_YAW_DEG: f32 = 150.0;
/// Stop lines count within this distance [m] (Roach: 18).
pub const LIGHT_RANGE: f32 = 18.0;
/// Stop-sign zones count within this distance [m] (Roach: 50).
pub const STOP_RANGE: f32 = 50.0;
/// Route waypoints (1 m apart) looked through for a stop-sign zone (Roach: 20).
pub const STOP_LOOKAHEAD: usize = 20;
/// Weight of the lateral distance [1/m] (Roach: 0.5).
pub const POSITION_WEIGHT: f32 = 0.5;
/// Penalty for a steering change (Roach: 0.1).
pub const ACTION_PENALTY: f32 = 0.1;
/// Steering change above which [`ACTION_PENALTY`] applies (Roach: 0.01).
pub const STEER_CHANGE: f32 = 0.01;

/// Which terminal reward applies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TerminalReward {
    /// Roach's RL terminal: −1 on a failed end, −1 − v on an unsafe one (training, data).
    #[default]
    Roach,
    /// Roach's leaderboard terminal, as MILE and HsO-VP evaluate: never a terminal reward.
    None,
}

/// How an episode ended, as far as the terminal term cares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TerminalCause {
    /// Completed, or truncated by a step limit: no terminal reward.
    NotFailed,
    /// Blocked, deviated or timed out: −1.
    Failed,
    /// Ended on a collision, red light or stop sign: −1 − v.
    Unsafe,
}

impl TerminalCause {
    /// Classifies an episode end from the termination and the ending step's events.
    pub fn of(termination: Termination, events: &[Infraction]) -> Self {
        let unsafe_event = events.iter().any(|e| {
            matches!(
                e.kind,
                InfractionKind::CollisionWalker
                    | InfractionKind::CollisionVehicle
                    | InfractionKind::CollisionLayout
                    | InfractionKind::RedLight
                    | InfractionKind::StopSign
            )
        });
        match termination {
            Termination::Completed | Termination::StepLimit => Self::NotFailed,
            Termination::Collision | Termination::RedLight | Termination::StopSign => Self::Unsafe,
            _ if unsafe_event => Self::Unsafe,
            Termination::RouteDeviation | Termination::Blocked | Termination::Timeout => {
                Self::Failed
            }
        }
    }
}

/// Distances to the hazards that slow the desired speed [m]; `None`: no such hazard.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Hazards {
    /// Centre distance to the detected vehicle.
    pub vehicle: Option<f32>,
    /// Centre distance to the detected walker.
    pub walker: Option<f32>,
    /// Distance to the red or yellow stop line.
    pub light: Option<f32>,
    /// Distance to the targeted stop sign's zone centre.
    pub stop_sign: Option<f32>,
}

/// A hazard ramp: 0 at `d0`, `v_max` at `d0` + [`RAMP`] [m/s].
pub fn ramp(d: f32, d0: f32, v_max: f32) -> f32 {
    v_max * (d - d0).clamp(0.0, RAMP) / RAMP
}

impl Hazards {
    /// v_des = min(v_max, each hazard's ramp) [m/s].
    pub fn desired_speed(&self, v_max: f32) -> f32 {
        let mut v = v_max;
        for (d, d0) in [
            (self.vehicle, D0_VEHICLE),
            (self.walker, D0_WALKER),
            (self.light, D0_LIGHT),
            (self.stop_sign, D0_STOP),
        ] {
            if let Some(d) = d {
                v = v.min(ramp(d, d0, v_max));
            }
        }
        v
    }
}

/// Everything the reward formula reads, for one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardInput {
    /// Planar ego speed [m/s].
    pub speed: f32,
    /// Desired speed [m/s] (see [`Hazards::desired_speed`]).
    pub desired_speed: f32,
    /// The speed cap v_max that scales the speed term [m/s] ([`V_MAX`] by default).
    pub max_speed: f32,
    /// Lateral distance to the route reference line [m].
    pub lateral: f32,
    /// Heading error to the route reference [rad] (wrapped here).
    pub heading_error: f32,
    /// Steering command of this step (CARLA sign; only its change matters).
    pub steer: f32,
    /// Steering command of the previous step.
    pub prev_steer: f32,
    /// How the episode ended, if it did this step.
    pub terminal: Option<TerminalCause>,
}

/// One step's reward, term by term.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Reward {
    /// The sum of the five terms.
    pub total: f32,
    /// 1 − |v − v_des| / v_max.
    pub speed: f32,
    /// −0.5 · lateral distance.
    pub position: f32,
    /// −|heading error| [rad].
    pub rotation: f32,
    /// −0.1 on a steering change.
    pub action: f32,
    /// The terminal term (0 unless the episode ended, and always 0 with [`TerminalReward::None`]).
    pub terminal: f32,
    /// The desired speed the speed term used [m/s].
    pub desired_speed: f32,
}

/// Roach's reward of one step.
pub fn reward(input: &RewardInput, terminal: TerminalReward) -> Reward {
    let speed = 1.0 - (input.speed - input.desired_speed).abs() / input.max_speed;
    let position = -POSITION_WEIGHT * input.lateral.abs();
    let rotation = -wrap_angle(input.heading_error).abs();
    let action = if (input.steer - input.prev_steer).abs() > STEER_CHANGE {
        -ACTION_PENALTY
    } else {
        0.0
    };
    let terminal = match (terminal, input.terminal) {
        (TerminalReward::None, _) | (_, None) | (_, Some(TerminalCause::NotFailed)) => 0.0,
        (TerminalReward::Roach, Some(TerminalCause::Failed)) => -1.0,
        (TerminalReward::Roach, Some(TerminalCause::Unsafe)) => -1.0 - input.speed,
    };
    Reward {
        total: speed + position + rotation + action + terminal,
        speed,
        position,
        rotation,
        action,
        terminal,
        desired_speed: input.desired_speed,
    }
}

/// The route reference at waypoint `index`: its position and the yaw towards the next
/// waypoint (or, at the end or for a shorter gap than 0.1 m, the route's own heading).
pub fn route_reference(route: &Route, index: usize) -> Pose {
    let pts = route.line.points();
    let i = index.min(pts.len() - 1);
    let d = if i + 1 < pts.len() {
        pts[i + 1] - pts[i]
    } else {
        Vec2::ZERO
    };
    let yaw = if d.length() >= 0.1 {
        d.y.atan2(d.x)
    } else {
        let s: f32 = pts[..=i].windows(2).map(|w| w[0].distance(w[1])).sum();
        route.line.heading_at(s)
    };
    Pose::new(pts[i], yaw)
}

/// Lateral distance [m] and heading error [rad] of `ego` to the route reference `reference`.
pub fn route_errors(reference: &Pose, ego: &Pose) -> (f32, f32) {
    let lateral = reference.to_local(ego.pos).y.abs();
    (lateral, wrap_angle(ego.yaw - reference.yaw))
}

/// The first qualifying vehicle's centre distance, Roach's way (see the module docs).
pub fn detect_vehicle(ego: &Pose, vehicles: impl IntoIterator<Item = Pose>) -> Option<f32> {
    let mut near: Vec<(f32, usize, Pose)> = vehicles
        .into_iter()
        .enumerate()
        .map(|(i, p)| (p.pos.distance(ego.pos), i, p))
        .filter(|(d, _, _)| *d <= VEHICLE_SEARCH_RADIUS)
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    near.iter()
        .take(VEHICLE_CANDIDATES)
        .find(|(d, _, p)| {
            let local = ego.to_local(p.pos);
            let bearing = local.y.atan2(local.x).to_degrees().abs();
            let rel_yaw = wrap_angle(p.yaw - ego.yaw).to_degrees().abs();
            *d <= HAZARD_RANGE && bearing < VEHICLE_BEARING_DEG && rel_yaw <= VEHICLE_REL_YAW_DEG
        })
        .map(|(d, _, _)| *d)
}

/// The nearest qualifying walker's distance: on the road (`on_road`), within 9.5 m and inside
/// the distance-dependent bearing cone 162°/(clip(d, 1.5, 10.5) + 0.3).
pub fn detect_walker(
    ego: &Pose,
    walkers: impl IntoIterator<Item = Vec2>,
    on_road: impl Fn(Vec2) -> bool,
) -> Option<f32> {
    walkers
        .into_iter()
        .filter_map(|w| {
            let d = w.distance(ego.pos);
            if d > HAZARD_RANGE {
                return None;
            }
            let local = ego.to_local(w);
            let bearing = local.y.atan2(local.x).to_degrees().abs();
            let cone = 162.0 / (d.clamp(1.5, 10.5) + 0.3);
            (bearing < cone && on_road(w)).then_some(d)
        })
        .min_by(|a, b| a.total_cmp(b))
}

/// The distance from the ego centre to the red or yellow stop line of its lane at time `t`;
/// the lane is found, and the 18 m range gated, at the query point 0.8 half-lengths behind the
/// centre (see the module docs).
pub fn detect_light(
    map: &LaneGraph,
    route: &Route,
    ego: &Pose,
    half_length: f32,
    t: f32,
) -> Option<f32> {
    let q = ego.pos - ego.forward() * (0.8 * half_length);
    let lane = map
        .nearest_lane_aligned(q, ego.yaw, 1.0, 3.0)
        .map(|h| h.lane)?;
    // The ego's lane, and successors short enough that their stop line is within 4 m of it.
    let candidates = std::iter::once(lane).chain(
        map.lane(lane)
            .successors
            .iter()
            .copied()
            .filter(|&l| map.lane(l).length() < 4.0),
    );
    let mut best: Option<f32> = None;
    for l in candidates {
        let lines: Vec<_> = map.stop_lines.iter().filter(|s| s.lane == l).collect();
        if lines.is_empty() {
            continue;
        }
        let lane_ref = map.lane(l);
        if wrap_angle(lane_ref.centre.heading_at(lane_ref.length()) - ego.yaw).abs()
            > std::f32::consts::FRAC_PI_2
        {
            continue;
        }
        let on_route: Vec<_> = lines
            .iter()
            .filter(|s| s.connectors.iter().any(|&c| route.contains_lane(c)))
            .collect();
        let stop = if on_route.is_empty() {
            lines
                .iter()
                .all(|s| map.signal_state(s.signal, t).must_stop())
        } else {
            on_route
                .iter()
                .any(|s| map.signal_state(s.signal, t).must_stop())
        };
        if !stop {
            continue;
        }
        // The line of this lane nearest the query point gates the range; the ramp reads its
        // distance from the centre.
        let (gate, d) = lines
            .iter()
            .map(|s| {
                let mid = (s.a + s.b) / 2.0;
                (mid.distance(q), mid.distance(ego.pos))
            })
            .fold((f32::INFINITY, f32::INFINITY), |a, b| {
                if b.0 < a.0 {
                    b
                } else {
                    a
                }
            });
        if gate <= LIGHT_RANGE {
            best = Some(best.map_or(d, |b| b.min(d)));
        }
    }
    best
}

/// The distance to the targeted, not yet completed stop sign's zone centre (see the module
/// docs). `completed` names the sign the ego has already stopped at, if any.
pub fn detect_stop_sign(
    map: &LaneGraph,
    route: &Route,
    route_index: usize,
    ego: &Pose,
    completed: Option<u32>,
) -> Option<f32> {
    let pts = route.line.points();
    let ahead = &pts[route_index.min(pts.len() - 1)..];
    let ahead = &ahead[..ahead.len().min(STOP_LOOKAHEAD + 1)];
    map.stop_signs
        .iter()
        .enumerate()
        .filter(|(i, _)| completed != Some(*i as u32))
        .filter_map(|(_, s)| {
            let centre = (s.zone[0] + s.zone[1] + s.zone[2] + s.zone[3]) / 4.0;
            let d = centre.distance(ego.pos);
            if d > STOP_RANGE {
                return None;
            }
            let lane = map.lane(s.lane);
            if wrap_angle(lane.centre.heading_at(lane.length()) - ego.yaw).abs()
                >= std::f32::consts::FRAC_PI_2
            {
                return None;
            }
            let targeted = point_in_polygon(ego.pos, &s.zone)
                || ahead.iter().any(|p| point_in_polygon(*p, &s.zone));
            targeted.then_some(d)
        })
        .min_by(|a, b| a.total_cmp(b))
}

/// All four hazards of the current state of `env`.
pub fn detect_hazards(env: &Env) -> Hazards {
    let map = env.map();
    let route = &env.scenario().route;
    let ego = env.ego_state().pose;
    let half_length = env.scenario().vehicle.length / 2.0;
    let completed = env
        .monitor()
        .stop_sign_status()
        .and_then(|(id, done)| done.then_some(id));
    Hazards {
        vehicle: detect_vehicle(&ego, env.traffic().vehicles.iter().map(|v| v.pose(map))),
        walker: detect_walker(&ego, env.walkers().positions(), |p| map.is_drivable(p)),
        light: detect_light(map, route, &ego, half_length, env.time()),
        stop_sign: detect_stop_sign(map, route, env.monitor().route_index(), &ego, completed),
    }
}

/// The reward of the step `env` has just made: `prev_steer` and `steer` are the steering
/// commands before and in the step, `termination` and `events` what the step reported.
pub fn step_reward(
    env: &Env,
    prev_steer: f32,
    steer: f32,
    termination: Option<Termination>,
    events: &[Infraction],
) -> Reward {
    let ego = env.ego_state();
    let reference = route_reference(&env.scenario().route, env.monitor().route_index());
    let (lateral, heading_error) = route_errors(&reference, &ego.pose);
    let max_speed = env.scenario().max_speed;
    let input = RewardInput {
        speed: ego.speed,
        desired_speed: detect_hazards(env).desired_speed(max_speed),
        max_speed,
        lateral,
        heading_error,
        steer,
        prev_steer,
        terminal: termination.map(|t| TerminalCause::of(t, events)),
    };
    reward(&input, env.scenario().terminal_reward)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(speed: f32, desired: f32) -> RewardInput {
        RewardInput {
            speed,
            desired_speed: desired,
            max_speed: V_MAX,
            lateral: 0.0,
            heading_error: 0.0,
            steer: 0.2,
            prev_steer: 0.2,
            terminal: None,
        }
    }

    fn close(a: f32, b: f32) {
        assert!((a - b).abs() < 1e-5, "{a} != {b}");
    }

    #[test]
    fn perfect_driving_scores_one() {
        for v in [6.0, 3.0, 0.0] {
            let r = reward(&input(v, v), TerminalReward::Roach);
            close(r.total, 1.0);
            assert_eq!(
                (r.position, r.rotation, r.action, r.terminal),
                (0.0, 0.0, 0.0, 0.0)
            );
        }
    }

    #[test]
    fn each_term_has_its_sign_and_scale() {
        // Speed: 3 m/s off the desired speed, either side, costs 0.5.
        close(reward(&input(3.0, 6.0), TerminalReward::None).speed, 0.5);
        close(reward(&input(9.0, 6.0), TerminalReward::None).speed, 0.5);
        // A scenario's v_max scales the term: 4 m/s off with v_max 8 costs 0.5.
        let mut i = input(4.0, 8.0);
        i.max_speed = 8.0;
        close(reward(&i, TerminalReward::None).speed, 0.5);
        // Position: 1 m off the route.
        let mut i = input(6.0, 6.0);
        i.lateral = 1.0;
        close(reward(&i, TerminalReward::None).position, -0.5);
        close(reward(&i, TerminalReward::None).total, 0.5);
        // Rotation: 0.2 rad either way; a full turn wraps.
        let mut i = input(6.0, 6.0);
        i.heading_error = -0.2;
        close(reward(&i, TerminalReward::None).rotation, -0.2);
        i.heading_error = 0.2 + std::f32::consts::TAU;
        close(reward(&i, TerminalReward::None).rotation, -0.2);
        // Action: a jump costs 0.1, a change of 0.01 is free.
        let mut i = input(6.0, 6.0);
        i.steer = 0.5;
        close(reward(&i, TerminalReward::None).action, -0.1);
        i.steer = 0.205;
        close(reward(&i, TerminalReward::None).action, 0.0);
    }

    #[test]
    fn terminal_term_follows_the_switch() {
        let mut i = input(4.0, 6.0);
        i.terminal = Some(TerminalCause::Unsafe);
        close(reward(&i, TerminalReward::Roach).terminal, -5.0);
        close(reward(&i, TerminalReward::None).terminal, 0.0);
        i.terminal = Some(TerminalCause::Failed);
        close(reward(&i, TerminalReward::Roach).terminal, -1.0);
        i.terminal = Some(TerminalCause::NotFailed);
        close(reward(&i, TerminalReward::Roach).terminal, 0.0);

        let ev = |kind| Infraction {
            kind,
            time: 0.0,
            position: [0.0, 0.0],
            other: None,
        };
        use TerminalCause as C;
        assert_eq!(C::of(Termination::Completed, &[]), C::NotFailed);
        assert_eq!(C::of(Termination::StepLimit, &[]), C::NotFailed);
        assert_eq!(C::of(Termination::Blocked, &[]), C::Failed);
        assert_eq!(C::of(Termination::Timeout, &[]), C::Failed);
        assert_eq!(C::of(Termination::RouteDeviation, &[]), C::Failed);
        assert_eq!(C::of(Termination::Collision, &[]), C::Unsafe);
        assert_eq!(C::of(Termination::RedLight, &[]), C::Unsafe);
        assert_eq!(C::of(Termination::StopSign, &[]), C::Unsafe);
        assert_eq!(
            C::of(Termination::Timeout, &[ev(InfractionKind::RedLight)]),
            C::Unsafe
        );
    }

    #[test]
    fn hazard_ramps() {
        let h = |vehicle, walker, light, stop_sign| Hazards {
            vehicle,
            walker,
            light,
            stop_sign,
        };
        close(h(None, None, None, None).desired_speed(V_MAX), 6.0);
        close(h(Some(9.0), None, None, None).desired_speed(V_MAX), 1.2);
        close(h(None, Some(8.0), None, None).desired_speed(V_MAX), 2.4);
        close(h(None, None, Some(7.5), None).desired_speed(V_MAX), 3.0);
        close(h(None, None, None, Some(4.0)).desired_speed(V_MAX), 0.0);
        close(h(None, None, Some(30.0), None).desired_speed(V_MAX), 6.0);
        // The minimum wins.
        close(
            h(Some(9.0), None, Some(7.5), None).desired_speed(V_MAX),
            1.2,
        );
    }

    #[test]
    fn vehicle_gates() {
        let ego = Pose::new(Vec2::ZERO, 0.0);
        let at = |x: f32, y: f32, yaw: f32| Pose::new(Vec2::new(x, y), yaw);
        // 9 m ahead, same heading: v_des = 6 · (9 − 8) / 5 = 1.2 m/s.
        let d = detect_vehicle(&ego, [at(9.0, 0.0, 0.0)]);
        close(d.unwrap(), 9.0);
        close(
            Hazards {
                vehicle: d,
                ..Default::default()
            }
            .desired_speed(V_MAX),
            1.2,
        );
        // Too far, beside (bearing 90°), oncoming (180°), behind.
        assert_eq!(detect_vehicle(&ego, [at(10.0, 0.0, 0.0)]), None);
        assert_eq!(detect_vehicle(&ego, [at(0.0, 5.0, 0.0)]), None);
        assert_eq!(
            detect_vehicle(&ego, [at(6.0, 0.0, std::f32::consts::PI)]),
            None
        );
        assert_eq!(detect_vehicle(&ego, [at(-6.0, 0.0, 0.0)]), None);
        // A crossing vehicle (90° relative yaw) ahead counts; the nearest qualifying wins.
        let d = detect_vehicle(
            &ego,
            [at(9.0, 0.0, 0.0), at(7.0, 1.0, 1.5), at(3.0, 0.0, 3.0)],
        );
        close(d.unwrap(), (50.0f32).sqrt());
    }

    #[test]
    fn walker_gates() {
        let ego = Pose::new(Vec2::ZERO, 0.0);
        let road = |_: Vec2| true;
        close(
            detect_walker(&ego, [Vec2::new(8.0, 0.0)], road).unwrap(),
            8.0,
        );
        // Off the road (on a sidewalk): ignored.
        assert_eq!(detect_walker(&ego, [Vec2::new(8.0, 0.0)], |_| false), None);
        // At 8 m the cone is 162 / 8.3 ≈ 19.5°: 15° counts, 25° does not.
        let dir = |deg: f32| Vec2::from_angle(deg.to_radians()) * 8.0;
        assert!(detect_walker(&ego, [dir(15.0)], road).is_some());
        assert!(detect_walker(&ego, [dir(-25.0)], road).is_none());
        // Close by the cone widens: at 1 m (clipped to 1.5) it is 90°, so 80° counts.
        let near = Vec2::from_angle(80f32.to_radians());
        assert!(detect_walker(&ego, [near], road).is_some());
    }
}
