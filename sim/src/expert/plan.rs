//! What the expert precomputes about its route, and where it is on it.
//!
//! A [`RoutePlan`] is built once per route (the route polyline is fixed for an episode): the
//! cumulative arc length of every 1 m waypoint, the curvature around it, the speed limit of
//! the lane it lies on, the arc position where each route step starts, and the junction
//! entries (the first connector of each run of junction connectors, with the approach lane
//! before it, the signal and the stop sign that control it, and where the run ends).
//!
//! Localisation projects a point on the route polyline inside a window of waypoints that
//! starts just behind the expert's cursor, so that a route that passes the same place twice
//! (a loop) is never confused with its other pass.

use glam::Vec2;

use crate::geom::{closest_on_segment, wrap_angle};
use crate::map::{LaneGraph, LaneId, Route, SignalLink, StopSignId};

/// A junction entry on the route.
#[derive(Clone, Debug)]
pub(crate) struct Entry {
    /// Route arc position of the entry (the approach lane's end, where its stop line lies) [m].
    pub s: f32,
    /// Route arc position where the run of connectors ends [m].
    pub s_exit: f32,
    /// The connectors of the run, in driving order.
    pub chain: Vec<LaneId>,
    /// The signal of the first connector, if the junction is signalled.
    pub signal: Option<SignalLink>,
    /// The stop sign ending the approach lane, if any.
    pub stop_sign: Option<StopSignId>,
}

/// The route, prepared for planning.
#[derive(Clone, Debug)]
pub(crate) struct RoutePlan {
    /// Identifies the route the plan was built for.
    pub key: [u32; 5],
    /// Waypoints (the route polyline's vertices).
    pub pts: Vec<Vec2>,
    /// Cumulative arc length at each waypoint [m].
    pub cum: Vec<f32>,
    /// Unsigned curvature around each waypoint [1/m].
    pub kappa: Vec<f32>,
    /// Signed curvature around each waypoint, positive turning left [1/m].
    pub kappa_signed: Vec<f32>,
    /// Speed limit at each waypoint [m/s].
    pub limit: Vec<f32>,
    /// Junction entries in route order.
    pub entries: Vec<Entry>,
    /// Walker crossings over the route: (walk path, route arc position of the crossing point,
    /// the point).
    pub crossings: Vec<(u32, f32, Vec2)>,
}

/// Half the arc window over which curvature is measured [m]: wide enough that the straight
/// blend of a lane change does not read as a sharp turn, narrow enough for junction turns.
const KAPPA_HALF_WINDOW: usize = 5;

/// A fingerprint of a route: waypoint count and the bits of its first and last points.
pub(crate) fn route_key(route: &Route) -> [u32; 5] {
    let p = route.line.points();
    let (a, b) = (p[0], p[p.len() - 1]);
    [
        p.len() as u32,
        a.x.to_bits(),
        a.y.to_bits(),
        b.x.to_bits(),
        b.y.to_bits(),
    ]
}

impl RoutePlan {
    /// Prepares `route` on `map`.
    pub fn new(map: &LaneGraph, route: &Route) -> Self {
        let pts: Vec<Vec2> = route.line.points().to_vec();
        let n = pts.len();
        let mut cum = Vec::with_capacity(n);
        let mut acc = 0.0;
        cum.push(0.0);
        for w in pts.windows(2) {
            acc += w[0].distance(w[1]);
            cum.push(acc);
        }
        let heading = |i: usize| {
            let (a, b) = if i + 1 < n {
                (pts[i], pts[i + 1])
            } else {
                (pts[i - 1], pts[i])
            };
            let d = b - a;
            d.y.atan2(d.x)
        };
        let mut kappa_signed = vec![0.0; n];
        if n >= 3 {
            for (i, k) in kappa_signed.iter_mut().enumerate() {
                let i0 = i.saturating_sub(KAPPA_HALF_WINDOW);
                let i1 = (i + KAPPA_HALF_WINDOW).min(n - 2);
                if i1 <= i0 {
                    continue;
                }
                let dh = wrap_angle(heading(i1) - heading(i0));
                let ds = (cum[i1] - cum[i0]).max(0.5);
                *k = dh / ds;
            }
        }
        let kappa: Vec<f32> = kappa_signed.iter().map(|k| k.abs()).collect();
        // Where each step starts on the route: its entry point projected forward of the
        // previous step's start.
        let mut step_s = Vec::with_capacity(route.steps.len());
        let mut from = 0usize;
        for (k, st) in route.steps.iter().enumerate() {
            if k == 0 {
                step_s.push(0.0);
                continue;
            }
            let lane = map.lane(st.lane);
            let p = lane.centre.point_at(st.s0);
            let prev = &route.steps[k - 1];
            let span = ((prev.s1 - prev.s0).max(0.0) + 30.0) as usize;
            let (s, i) = project_window(&pts, &cum, p, from, from + span);
            step_s.push(s);
            from = i;
        }
        let mut limit = vec![0.0; n];
        let mut k = 0usize;
        for i in 0..n {
            while k + 1 < step_s.len() && cum[i] >= step_s[k + 1] - 1e-3 {
                k += 1;
            }
            limit[i] = map.lane(route.steps[k].lane).speed_limit;
        }
        let mut entries = Vec::new();
        let steps = &route.steps;
        let mut k = 0;
        while k < steps.len() {
            let lane = map.lane(steps[k].lane);
            if lane.junction.is_none() || (k > 0 && map.lane(steps[k - 1].lane).junction.is_some())
            {
                k += 1;
                continue;
            }
            let mut j = k;
            let mut chain = Vec::new();
            while j < steps.len() && map.lane(steps[j].lane).junction.is_some() {
                chain.push(steps[j].lane);
                j += 1;
            }
            let s_exit = if j < steps.len() {
                step_s[j]
            } else {
                *cum.last().unwrap_or(&0.0)
            };
            let stop_sign = if k > 0 {
                map.lane(steps[k - 1].lane).stop_sign
            } else {
                None
            };
            entries.push(Entry {
                s: step_s[k],
                s_exit,
                chain,
                signal: lane.signal,
                stop_sign,
            });
            k = j;
        }
        let mut crossings = Vec::new();
        for (i, w) in map.walk_paths.iter().enumerate() {
            if !w.crossing {
                continue;
            }
            if let Some(s) = first_crossing_on(w.line.points(), &pts) {
                crossings.push((i as u32, s, Vec2::ZERO));
            }
        }
        crossings.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut plan = Self {
            key: route_key(route),
            pts,
            cum,
            kappa,
            kappa_signed,
            limit,
            entries,
            crossings,
        };
        for c in plan.crossings.iter_mut() {
            c.2 = {
                let s = c.1;
                let i = plan
                    .cum
                    .partition_point(|x| *x <= s)
                    .saturating_sub(1)
                    .min(plan.pts.len() - 2);
                let seg = (plan.cum[i + 1] - plan.cum[i]).max(1e-6);
                plan.pts[i].lerp(plan.pts[i + 1], ((s - plan.cum[i]) / seg).clamp(0.0, 1.0))
            };
        }
        plan
    }

    /// Route length [m].
    pub fn length(&self) -> f32 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// The waypoint index at or just before arc position `s`.
    pub fn index_at(&self, s: f32) -> usize {
        self.cum
            .partition_point(|c| *c <= s)
            .saturating_sub(1)
            .min(self.pts.len() - 1)
    }

    /// The point at arc position `s` (clamped).
    pub fn point_at(&self, s: f32) -> Vec2 {
        let s = s.clamp(0.0, self.length());
        let i = self.index_at(s).min(self.pts.len().saturating_sub(2));
        let seg = (self.cum[i + 1] - self.cum[i]).max(1e-6);
        self.pts[i].lerp(self.pts[i + 1], ((s - self.cum[i]) / seg).clamp(0.0, 1.0))
    }

    /// The signed curvature at arc position `s` [1/m].
    pub fn kappa_at(&self, s: f32) -> f32 {
        self.kappa_signed[self.index_at(s.clamp(0.0, self.length()))]
    }

    /// The route heading at arc position `s` [rad].
    pub fn heading_at(&self, s: f32) -> f32 {
        let i = self.index_at(s).min(self.pts.len().saturating_sub(2));
        let d = self.pts[i + 1] - self.pts[i];
        d.y.atan2(d.x)
    }

    /// Projects `p` on segments `from..to` of the route: (arc position, distance, segment).
    pub fn project(&self, p: Vec2, from: usize, to: usize) -> (f32, f32, usize) {
        let last = self.pts.len().saturating_sub(2);
        let (from, to) = (from.min(last), to.min(last));
        let mut best = (0.0, f32::INFINITY, from);
        for i in from..=to {
            let (q, t) = closest_on_segment(p, self.pts[i], self.pts[i + 1]);
            let d = q.distance_squared(p);
            if d < best.1 {
                best = (self.cum[i] + t * (self.cum[i + 1] - self.cum[i]), d, i);
            }
        }
        (best.0, best.1.sqrt(), best.2)
    }
}

/// Projects `p` on the polyline `pts` between segments `from` and `to`: (arc position,
/// segment index).
fn project_window(pts: &[Vec2], cum: &[f32], p: Vec2, from: usize, to: usize) -> (f32, usize) {
    let last = pts.len().saturating_sub(2);
    let (from, to) = (from.min(last), to.min(last));
    let mut best = (0.0, f32::INFINITY, from);
    for i in from..=to {
        let (q, t) = closest_on_segment(p, pts[i], pts[i + 1]);
        let d = q.distance_squared(p);
        if d < best.1 {
            best = (cum[i] + t * (cum[i + 1] - cum[i]), d, i);
        }
    }
    (best.0, best.2)
}

/// Where polyline `b` first crosses polyline `a`: the arc position on `b` [m], if they cross.
pub(crate) fn first_crossing_on(a: &[Vec2], b: &[Vec2]) -> Option<f32> {
    let mut sb = 0.0;
    for wb in b.windows(2) {
        let mut best: Option<f32> = None;
        for wa in a.windows(2) {
            if let Some(t) = segment_param(wb[0], wb[1], wa[0], wa[1]) {
                best = Some(best.map_or(t, |x: f32| x.min(t)));
            }
        }
        let len = wb[0].distance(wb[1]);
        if let Some(t) = best {
            return Some(sb + t * len);
        }
        sb += len;
    }
    None
}

/// The parameter along `p1`–`p2` where it meets `q1`–`q2`, if the segments intersect.
fn segment_param(p1: Vec2, p2: Vec2, q1: Vec2, q2: Vec2) -> Option<f32> {
    let r = p2 - p1;
    let s = q2 - q1;
    let den = r.perp_dot(s);
    if den.abs() < 1e-9 {
        return None;
    }
    let qp = q1 - p1;
    let t = qp.perp_dot(s) / den;
    let u = qp.perp_dot(r) / den;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then_some(t)
}
