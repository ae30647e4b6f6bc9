//! Route planning: A* over lanes, with lane changes, into a 1 m polyline.
//!
//! A search node is a lane; its cost is the distance driven to reach the lane's end.
//! Following a successor costs the successor's length; a lane change to a neighbour costs a
//! fixed penalty (the neighbour runs alongside, so its length is already paid) . The heuristic is the straight-line distance from
//! the lane's end to the goal, which never overestimates because lane-change penalties are
//! non-negative. The planned lane sequence becomes [`RouteStep`]s; the route polyline is the
//! centre lines of those steps, with a lane change drawn as a straight blend over
//! [`LANE_CHANGE_LENGTH`], resampled every metre as CARLA's planner does.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use glam::Vec2;

use super::{LaneGraph, LaneId};
use crate::geom::Polyline;

/// Extra cost of a lane change [m]: discourages weaving without forbidding needed changes.
pub const LANE_CHANGE_PENALTY: f32 = 15.0;
/// Length over which the route polyline blends from one lane to its neighbour [m].
pub const LANE_CHANGE_LENGTH: f32 = 12.0;
/// How far from a lane a route end point may be [m].
pub const MAX_SNAP_DISTANCE: f32 = 10.0;

/// Why a route could not be planned.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RouteError {
    /// The start or end point is not near any lane.
    #[error("the route's {which} point ({x:.1}, {y:.1}) is more than {MAX_SNAP_DISTANCE} m from every lane")]
    OffMap {
        /// "start" or "end".
        which: &'static str,
        /// x [m].
        x: f32,
        /// y [m].
        y: f32,
    },
    /// No sequence of lanes joins the start to the end.
    #[error("no lane path leads from lane '{from}' to lane '{to}'")]
    Unreachable {
        /// The start lane's name.
        from: String,
        /// The end lane's name.
        to: String,
    },
}

/// One piece of a route: a lane driven from `s0` to `s1` [m].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteStep {
    /// The lane.
    pub lane: LaneId,
    /// Arc position where the route enters the lane [m].
    pub s0: f32,
    /// Arc position where the route leaves the lane [m].
    pub s1: f32,
}

/// A planned route.
#[derive(Clone, Debug)]
pub struct Route {
    /// The lanes in driving order. Consecutive steps are successors or lane-change neighbours.
    pub steps: Vec<RouteStep>,
    /// The route as a polyline with vertices 1 m apart.
    pub line: Polyline,
}

impl Route {
    /// Route length [m].
    pub fn length(&self) -> f32 {
        self.line.length()
    }

    /// Whether `lane` is one of the route's lanes.
    pub fn contains_lane(&self, lane: LaneId) -> bool {
        self.steps.iter().any(|s| s.lane == lane)
    }
}

#[derive(Clone, Copy, PartialEq)]
struct Node {
    f: f32,
    g: f32,
    lane: LaneId,
}
impl Eq for Node {}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on f, ties on the lower lane id, so the search order is fixed.
        o.f.total_cmp(&self.f).then_with(|| o.lane.cmp(&self.lane))
    }
}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// How a node was reached.
#[derive(Clone, Copy, PartialEq)]
enum Via {
    Start,
    Successor(LaneId),
    LaneChange(LaneId),
}

impl LaneGraph {
    /// Plans a route from `start` (heading `start_yaw` [rad], used to pick the lane direction)
    /// to `end`.
    pub fn plan_route(&self, start: Vec2, start_yaw: f32, end: Vec2) -> Result<Route, RouteError> {
        let from = self
            .nearest_lane_aligned(
                start,
                start_yaw,
                std::f32::consts::FRAC_PI_2,
                MAX_SNAP_DISTANCE,
            )
            .ok_or(RouteError::OffMap {
                which: "start",
                x: start.x,
                y: start.y,
            })?;
        let to = self
            .nearest_lane(end, MAX_SNAP_DISTANCE)
            .ok_or(RouteError::OffMap {
                which: "end",
                x: end.x,
                y: end.y,
            })?;
        self.plan_between(from.lane, from.s, to.lane, to.s)
    }

    /// Draws a random route between `min_len` and `max_len` metres: random start and end
    /// points on lanes outside junctions, planned, kept if the length fits. `None` after
    /// `tries` failures.
    pub fn random_route(
        &self,
        rng: &mut impl rand::Rng,
        min_len: f32,
        max_len: f32,
        tries: usize,
    ) -> Option<Route> {
        let open: Vec<LaneId> = (0..self.lanes.len() as LaneId)
            .filter(|&l| self.lane(l).junction.is_none())
            .collect();
        if open.is_empty() {
            return None;
        }
        for _ in 0..tries {
            let a = open[rng.random_range(0..open.len())];
            let b = open[rng.random_range(0..open.len())];
            let sa = rng.random_range(0.0..1.0) * self.lane(a).length();
            let sb = rng.random_range(0.0..1.0) * self.lane(b).length();
            if let Ok(r) = self.plan_between(a, sa, b, sb) {
                if (min_len..=max_len).contains(&r.length()) {
                    return Some(r);
                }
            }
        }
        None
    }

    /// Plans a route from arc position `s_from` on lane `from` to `s_to` on lane `to`.
    pub fn plan_between(
        &self,
        from: LaneId,
        s_from: f32,
        to: LaneId,
        s_to: f32,
    ) -> Result<Route, RouteError> {
        let lane_seq =
            self.search(from, s_from, to, s_to)
                .ok_or_else(|| RouteError::Unreachable {
                    from: self.lane(from).name.clone(),
                    to: self.lane(to).name.clone(),
                })?;
        Ok(self.route_from_sequence(&lane_seq, s_from, s_to))
    }

    /// A* over lanes; returns the lane sequence with how each lane was entered.
    fn search(
        &self,
        from: LaneId,
        s_from: f32,
        to: LaneId,
        s_to: f32,
    ) -> Option<Vec<(LaneId, Via)>> {
        let n = self.lanes.len();
        let goal = self.lane(to).centre.point_at(s_to);
        let h = |l: LaneId| self.lane(l).centre.point_at(f32::INFINITY).distance(goal);
        let mut g = vec![f32::INFINITY; n];
        let mut via = vec![Via::Start; n];
        let mut closed = vec![false; n];
        let mut heap = BinaryHeap::new();
        let g0 = self.lane(from).length() - s_from;
        g[from as usize] = g0;
        heap.push(Node {
            f: g0 + h(from),
            g: g0,
            lane: from,
        });
        // Reaching the goal on the start lane itself, ahead of the start.
        if from == to && s_to >= s_from {
            return Some(vec![(from, Via::Start)]);
        }
        while let Some(Node { g: gc, lane, .. }) = heap.pop() {
            if closed[lane as usize] {
                continue;
            }
            closed[lane as usize] = true;
            if lane == to && lane != from {
                break;
            }
            let l = self.lane(lane);
            let mut relax = |next: LaneId, cost: f32, how: Via, heap: &mut BinaryHeap<Node>| {
                let ng = gc + cost;
                if ng < g[next as usize] && !closed[next as usize] {
                    g[next as usize] = ng;
                    via[next as usize] = how;
                    heap.push(Node {
                        f: ng + h(next),
                        g: ng,
                        lane: next,
                    });
                }
            };
            for &s in &l.successors {
                relax(s, self.lane(s).length(), Via::Successor(lane), &mut heap);
            }
            if l.junction.is_none() {
                for nb in [l.left_neighbour, l.right_neighbour].into_iter().flatten() {
                    relax(nb, LANE_CHANGE_PENALTY, Via::LaneChange(lane), &mut heap);
                }
            }
        }
        if !closed[to as usize] || (to == from) {
            // `to == from` behind the start needs a loop back to the same lane: handled by the
            // successor search reaching `to` through other lanes, which closes `to` only once
            // (as the start); such loops are not planned.
            return None;
        }
        let mut seq = vec![(to, via[to as usize])];
        let mut cur = to;
        loop {
            match via[cur as usize] {
                Via::Start => break,
                Via::Successor(p) | Via::LaneChange(p) => {
                    cur = p;
                    seq.push((cur, via[cur as usize]));
                    if seq.len() > n {
                        return None;
                    }
                }
            }
        }
        seq.reverse();
        Some(seq)
    }

    /// Turns a lane sequence into route steps and the 1 m polyline.
    fn route_from_sequence(&self, seq: &[(LaneId, Via)], s_from: f32, s_to: f32) -> Route {
        // Entry positions: the start lane at s_from, a successor at 0, a lane change at the
        // projection of the change point.
        let mut steps: Vec<RouteStep> = Vec::with_capacity(seq.len());
        for (k, &(lane, how)) in seq.iter().enumerate() {
            let len = self.lane(lane).length();
            let s0 = match how {
                Via::Start => s_from,
                Via::Successor(_) => 0.0,
                Via::LaneChange(_) => {
                    let prev = steps.last_mut().expect("a lane change follows a step");
                    let prev_lane = self.lane(prev.lane);
                    // Change early (a third of the way through what remains, but after the
                    // blend of a change into this lane has finished) and never past half.
                    let remaining = (prev.s1 - prev.s0).max(0.0);
                    let change_at = prev.s0
                        + (remaining * 0.3)
                            .max(LANE_CHANGE_LENGTH + 1.0)
                            .min(remaining * 0.5);
                    prev.s1 = change_at;
                    let p = prev_lane.centre.point_at(change_at);
                    self.lane(lane).centre.project(p).s
                }
            };
            let s1 = if k + 1 == seq.len() {
                s_to.max(s0)
            } else {
                len
            };
            steps.push(RouteStep { lane, s0, s1 });
        }
        let mut pts: Vec<Vec2> = Vec::new();
        for (k, st) in steps.iter().enumerate() {
            let centre = &self.lane(st.lane).centre;
            let is_change = k > 0 && matches!(seq[k].1, Via::LaneChange(_));
            let mut s = st.s0;
            if is_change {
                // Replace the straight continuation with a blend from the previous lane.
                let prev = &self.lane(steps[k - 1].lane).centre;
                let prev_s = steps[k - 1].s1;
                let blend = LANE_CHANGE_LENGTH.min((st.s1 - st.s0).max(1.0));
                let mut d = 1.0;
                while d < blend {
                    let t = d / blend;
                    let a = prev.point_at(prev_s + d);
                    let b = centre.point_at(st.s0 + d);
                    pts.push(a.lerp(b, t));
                    d += 1.0;
                }
                s = st.s0 + blend;
            }
            while s < st.s1 {
                pts.push(centre.point_at(s));
                s += 1.0;
            }
            if k + 1 == steps.len() || !matches!(seq[k + 1].1, Via::LaneChange(_)) {
                pts.push(centre.point_at(st.s1));
            }
        }
        let raw = Polyline::new(pts.clone()).unwrap_or_else(|| {
            // A route shorter than a few centimetres: keep (up to) one metre of its first lane,
            // ending no later than the lane's end, which may be where the route starts.
            let c = &self.lane(steps[0].lane).centre;
            let s = s_from.min(c.length() - 1.0).max(0.0);
            c.slice(s, s + 1.0).unwrap_or_else(|| c.clone())
        });
        let line = Polyline::new(raw.resample(1.0)).unwrap_or(raw);
        Route { steps, line }
    }
}
