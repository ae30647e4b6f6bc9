//! World-frame snapshots of what the dynamic channels show, kept in a 20-deep ring.
//!
//! Roach keeps the last 20 snapshots of world-frame boxes and stop lines and draws the ones at
//! queue positions −16, −11, −6 and −1 re-projected with the current ego pose, so a past object
//! appears where it *was*, seen from where the ego *is* (`bev_and_metrics.md` §1.7). Storing
//! world-frame data (not pixels) is what makes the re-projection exact, and keeping the slots'
//! vectors between steps means a step allocates nothing once the ring is warm.
//!
//! The box scaling happens at capture: vehicles keep their half-extents but at least 0.8 m,
//! walkers are doubled and at least 0.8 m (Roach's `scale_bbox`); any box whose centre lies
//! within 1 m of the ego on both world axes is dropped (Roach's rule that keeps the ego out of
//! the masks even when it is in the actor list).

use glam::Vec2;

use crate::geom::Pose;
use crate::map::{LaneGraph, LightState, StopSignId};
use crate::traffic::Traffic;
use crate::walkers::{Walkers, WALKER_HALF_EXTENT};

use super::value;

/// Snapshots kept.
pub const HISTORY_DEPTH: usize = 20;
/// Queue positions drawn, oldest first: t−15, t−10, t−5, t steps.
pub const HISTORY_INDICES: [isize; 4] = [-16, -11, -6, -1];
/// Minimum half-extent of any drawn box [m].
pub const MIN_HALF_EXTENT: f32 = 0.8;
/// Walker boxes are scaled by this before the minimum applies.
pub const WALKER_SCALE: f32 = 2.0;
/// Stop lines of lights farther than this from the ego are not captured [m].
pub const LIGHT_RADIUS: f32 = 50.0;
/// Actors farther than this from the ego are not captured [m]: the farthest corner of the view
/// is 36 m away, plus what the ego can drive in 1.5 s of history.
pub const CAPTURE_RADIUS: f32 = 70.0;
/// Boxes whose centre is this close to the ego on both axes are the ego itself [m].
pub const SELF_DISTANCE: f32 = 1.0;

/// An oriented box in the world frame, already scaled for drawing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActorBox {
    /// Centre and heading.
    pub pose: Pose,
    /// Half-length along the heading [m].
    pub half_length: f32,
    /// Half-width [m].
    pub half_width: f32,
}

/// A stop line with the value its light had at the snapshot's time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LightMark {
    /// One end [m].
    pub a: Vec2,
    /// Other end [m].
    pub b: Vec2,
    /// 80 green, 170 yellow, 255 red.
    pub value: u8,
}

/// What the dynamic channels show at one time, in the world frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    /// Vehicle boxes (scaled).
    pub vehicles: Vec<ActorBox>,
    /// Walker boxes (scaled).
    pub walkers: Vec<ActorBox>,
    /// Stop lines of lights near the ego, in drawing order (green, then yellow, then red).
    pub lights: Vec<LightMark>,
    /// The square zone of the stop sign the ego must still obey, drawn last.
    pub stop_sign: Option<[Vec2; 4]>,
}

fn is_self(ego: Vec2, p: Vec2) -> bool {
    (p.x - ego.x).abs() < SELF_DISTANCE && (p.y - ego.y).abs() < SELF_DISTANCE
}

/// The value a light state gives its stop line; `None` for a light that is off.
pub fn light_value(state: LightState) -> Option<u8> {
    match state {
        LightState::Green => Some(value::GREEN),
        LightState::Yellow => Some(value::YELLOW),
        LightState::Red => Some(value::RED),
        LightState::Off => None,
    }
}

/// A rectangle given by four corners made square about its centre with half-extent
/// max(half-length, half-width), keeping its orientation (Roach's stop-sign box).
pub fn square_zone(zone: &[Vec2; 4]) -> [Vec2; 4] {
    let c = (zone[0] + zone[1] + zone[2] + zone[3]) / 4.0;
    let u = (zone[1] - zone[0]) / 2.0;
    let v = (zone[3] - zone[0]) / 2.0;
    let h = u.length().max(v.length());
    let (u, v) = (u.normalize_or(Vec2::X) * h, v.normalize_or(Vec2::Y) * h);
    [c - u - v, c + u - v, c + u + v, c - u + v]
}

impl Snapshot {
    /// Empties the snapshot, keeping its capacity.
    pub fn clear(&mut self) {
        self.vehicles.clear();
        self.walkers.clear();
        self.lights.clear();
        self.stop_sign = None;
    }

    /// Makes this snapshot equal to `other`, reusing this one's buffers.
    pub fn copy_from(&mut self, other: &Snapshot) {
        self.vehicles.clone_from(&other.vehicles);
        self.walkers.clone_from(&other.walkers);
        self.lights.clone_from(&other.lights);
        self.stop_sign = other.stop_sign;
    }

    /// Adds a vehicle box (raw half-extents; the 0.8 m minimum is applied here) unless it is
    /// the ego at `ego` or farther than [`CAPTURE_RADIUS`].
    pub fn add_vehicle(&mut self, ego: Vec2, pose: Pose, half_length: f32, half_width: f32) {
        if is_self(ego, pose.pos)
            || pose.pos.distance_squared(ego) > CAPTURE_RADIUS * CAPTURE_RADIUS
        {
            return;
        }
        self.vehicles.push(ActorBox {
            pose,
            half_length: half_length.max(MIN_HALF_EXTENT),
            half_width: half_width.max(MIN_HALF_EXTENT),
        });
    }

    /// Adds a walker box (raw half-extents; doubled, then at least 0.8 m) unless it is at the
    /// ego or farther than [`CAPTURE_RADIUS`].
    pub fn add_walker(&mut self, ego: Vec2, pose: Pose, half_length: f32, half_width: f32) {
        if is_self(ego, pose.pos)
            || pose.pos.distance_squared(ego) > CAPTURE_RADIUS * CAPTURE_RADIUS
        {
            return;
        }
        self.walkers.push(ActorBox {
            pose,
            half_length: (half_length * WALKER_SCALE).max(MIN_HALF_EXTENT),
            half_width: (half_width * WALKER_SCALE).max(MIN_HALF_EXTENT),
        });
    }

    /// Adds every stop line of `map` whose midpoint is within [`LIGHT_RADIUS`] of `ego`, with
    /// its light's state at time `t` [s], and orders them for drawing.
    pub fn add_lights(&mut self, map: &LaneGraph, ego: Vec2, t: f32) {
        for line in &map.stop_lines {
            let mid = (line.a + line.b) / 2.0;
            if mid.distance_squared(ego) > LIGHT_RADIUS * LIGHT_RADIUS {
                continue;
            }
            if let Some(value) = light_value(map.signal_state(line.signal, t)) {
                self.lights.push(LightMark {
                    a: line.a,
                    b: line.b,
                    value,
                });
            }
        }
        // Green, then yellow, then red: each overwrites the previous where they overlap.
        self.lights.sort_by_key(|m| m.value);
    }

    /// Fills the snapshot from the simulator state at time `t` [s]: traffic, walkers, lights
    /// near `ego`, and the stop sign `stop_sign` (the one the ego must still obey) if any.
    pub fn capture(
        &mut self,
        map: &LaneGraph,
        t: f32,
        ego: Pose,
        traffic: &Traffic,
        walkers: &Walkers,
        stop_sign: Option<StopSignId>,
    ) {
        self.clear();
        let e = ego.pos;
        for v in &traffic.vehicles {
            self.add_vehicle(e, v.pose(map), v.half_length, v.half_width);
        }
        for w in &walkers.walkers {
            self.add_walker(e, w.pose, WALKER_HALF_EXTENT, WALKER_HALF_EXTENT);
        }
        self.add_lights(map, e, t);
        self.stop_sign = stop_sign
            .and_then(|id| map.stop_signs.get(id as usize))
            .map(|s| square_zone(&s.zone));
    }
}

/// The ring of the last [`HISTORY_DEPTH`] snapshots.
#[derive(Clone, Debug)]
pub struct History {
    slots: Vec<Snapshot>,
    /// Index of the newest snapshot in `slots`.
    head: usize,
    /// Snapshots pushed since the last clear, at most [`HISTORY_DEPTH`].
    len: usize,
}

impl Default for History {
    fn default() -> Self {
        Self {
            slots: vec![Snapshot::default(); HISTORY_DEPTH],
            head: HISTORY_DEPTH - 1,
            len: 0,
        }
    }
}

impl History {
    /// Forgets every snapshot (episode start), keeping the buffers.
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = HISTORY_DEPTH - 1;
    }

    /// Snapshots held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no snapshot is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Makes room for a new snapshot (dropping the oldest once full) and returns it, empty,
    /// for the caller to fill.
    pub fn push(&mut self) -> &mut Snapshot {
        self.head = (self.head + 1) % HISTORY_DEPTH;
        self.len = (self.len + 1).min(HISTORY_DEPTH);
        let s = &mut self.slots[self.head];
        s.clear();
        s
    }

    /// The snapshot at queue position `pos` (−1 newest, −20 oldest), clamped to the oldest
    /// one held, as Roach does early in an episode; `None` when empty.
    pub fn at(&self, pos: isize) -> Option<&Snapshot> {
        if self.len == 0 {
            return None;
        }
        let back = ((-pos).max(1) as usize).min(self.len) - 1;
        Some(&self.slots[(self.head + HISTORY_DEPTH - back) % HISTORY_DEPTH])
    }
}
