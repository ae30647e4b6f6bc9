//! Red-light runs, by CARLA leaderboard 1.0's `RunningRedLightTest`.
//!
//! LB1 (scenario_runner `atomic_criteria.py`, leaderboard-1.0 branch) tests a short segment
//! *behind* the vehicle centre, from −0.8·extent.x to −(extent.x + 1 m) along the heading
//! (extent.x is the half length). Each tick, for every light whose trigger volume is within
//! 15 m of the vehicle, that is red and is not the light of the last run, it looks up the lane
//! under the segment's far end; if that is the lane of one of the light's stop waypoints and
//! the vehicle heads along it, and the segment crosses the stop line there (±0.4 lane width
//! across the waypoint), the run is counted. So a car that stops with its nose over the line
//! has not run the light (its tail never reaches the line), and one that enters on late
//! yellow and is still crossing when the light turns red has.
//!
//! Ours differs in two places, each for a reason:
//! - *Sweep.* LB1 runs at 20 Hz, where the 1.5 m segment cannot jump over a line below about
//!   30 m/s; at our 10 Hz it could above 15 m/s. So the tested segment runs from the previous
//!   step's far end to this step's near end: the ground the tail segment covered during the
//!   step. A standing car tests exactly LB1's segment.
//! - *Shared lanes.* CARLA has one light per lane; a SUMO lane may feed connectors under
//!   different signals (a red turn arrow beside a green straight). When only some of a
//!   crossed lane's lines are red, the connector the ego then takes decides (within 3 s).
//!
//! The light's position is its stop line's midpoint (our maps place no light heads).

use glam::Vec2;

use super::{EgoSample, Infraction, InfractionKind};
use crate::geom::{segments_intersect, wrap_angle, Pose};
use crate::map::{LaneGraph, LaneId, LightState};

/// The near end of the tested segment behind the centre, in half lengths (LB1: 0.8).
pub const TAIL_NEAR_SHARE: f32 = 0.8;
/// The far end of the tested segment: one half length plus this behind the centre [m]
/// (LB1: 1).
pub const TAIL_FAR_MARGIN: f32 = 1.0;
/// Lights farther than this from the ego's centre are not tested [m] (LB1: 15).
pub const RED_LIGHT_DISTANCE: f32 = 15.0;
/// Steps a crossing of a partly red lane waits for the connector the ego takes.
const PENDING_STEPS: u32 = 30;
/// How far the lane under the tail may lie from it [m].
const TAIL_LANE_RADIUS: f32 = 10.0;

/// A crossing of a lane whose lines disagree, waiting for the connector the ego takes.
#[derive(Clone, Debug)]
struct Pending {
    time: f32,
    position: Vec2,
    lane: LaneId,
    waited: u32,
}

/// The test's state: the lane of the last run (LB1's `_last_red_light_id`) and a pending
/// crossing.
#[derive(Clone, Debug, Default)]
pub(super) struct RedLightTest {
    last_run: Option<LaneId>,
    pending: Option<Pending>,
}

/// The ends of the tested segment for `pose`: (near, far).
fn tail(pose: &Pose, half_length: f32) -> (Vec2, Vec2) {
    let f = pose.forward();
    (
        pose.pos - f * (TAIL_NEAR_SHARE * half_length),
        pose.pos - f * (half_length + TAIL_FAR_MARGIN),
    )
}

impl RedLightTest {
    /// Tests one step; a run is pushed to `events` at the step's time (or, for a pending
    /// crossing, the time it crossed), placed at the stop line's midpoint.
    pub(super) fn observe(
        &mut self,
        map: &LaneGraph,
        ego: &EgoSample,
        events: &mut Vec<Infraction>,
    ) {
        let t = ego.time;
        self.resolve_pending(map, ego, events);
        let (near, _) = tail(&ego.pose, ego.half_length);
        let (_, prev_far) = tail(&ego.prev_pose, ego.half_length);
        // LB1 looks up the lane under the far end, which is still before the line while the
        // segment crosses it; the previous far end is, for the swept segment.
        let Some(lane) = map.nearest_lane(prev_far, TAIL_LANE_RADIUS).map(|h| h.lane) else {
            return;
        };
        if self.last_run == Some(lane) || self.pending.as_ref().is_some_and(|p| p.lane == lane) {
            return;
        }
        let l = map.lane(lane);
        if wrap_angle(l.centre.heading_at(l.length()) - ego.pose.yaw).abs()
            >= std::f32::consts::FRAC_PI_2
        {
            return;
        }
        let (mut total, mut reds, mut at) = (0, 0, Vec2::ZERO);
        for line in map.stop_lines.iter().filter(|s| s.lane == lane) {
            let mid = (line.a + line.b) / 2.0;
            if mid.distance(ego.pose.pos) > RED_LIGHT_DISTANCE
                || !segments_intersect(prev_far, near, line.a, line.b)
            {
                continue;
            }
            total += 1;
            at = mid;
            if map.signal_state(line.signal, t) == LightState::Red {
                reds += 1;
            }
        }
        if reds == 0 {
            return;
        }
        if reds == total {
            self.last_run = Some(lane);
            events.push(run(t, at));
        } else {
            self.pending = Some(Pending {
                time: t,
                position: at,
                lane,
                waited: 0,
            });
        }
    }

    /// Decides a pending crossing once the ego is on one of its lane's connectors: a run if
    /// that connector's line was red when the tail crossed it. Gives up after
    /// [`PENDING_STEPS`].
    fn resolve_pending(&mut self, map: &LaneGraph, ego: &EgoSample, events: &mut Vec<Infraction>) {
        let Some(p) = self.pending.as_mut() else {
            return;
        };
        p.waited += 1;
        let on = map
            .nearest_lane_aligned(ego.pose.pos, ego.pose.yaw, 1.0, 3.0)
            .map(|h| h.lane);
        let taken = map
            .stop_lines
            .iter()
            .filter(|l| l.lane == p.lane)
            .find(|l| on.is_some_and(|c| l.connectors.contains(&c)));
        let red = match taken {
            Some(l) => map.signal_state(l.signal, p.time) == LightState::Red,
            None if p.waited > PENDING_STEPS => false,
            None => return,
        };
        let (time, position, lane) = (p.time, p.position, p.lane);
        self.pending = None;
        if red {
            self.last_run = Some(lane);
            events.push(run(time, position));
        }
    }
}

fn run(time: f32, at: Vec2) -> Infraction {
    Infraction {
        kind: InfractionKind::RedLight,
        time,
        position: [at.x, at.y],
        other: None,
    }
}
