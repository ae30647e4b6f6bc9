//! Planar geometry shared by the map, the actors and the observation code.
//!
//! Everything is `f32` metres in a right-handed world frame (x east, y north, yaw
//! counter-clockwise from +x), the same scalar type rapier2d uses, so no conversion happens on
//! the hot path. A [`Polyline`] keeps its cumulative arc length so that arc-position queries
//! (`s` along a lane) are a binary search, not a walk.

use glam::Vec2;

/// A position and heading in the world frame.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose {
    /// Position [m].
    pub pos: Vec2,
    /// Heading [rad], counter-clockwise from +x.
    pub yaw: f32,
}

impl Pose {
    /// A pose from a position and a heading [rad].
    pub fn new(pos: Vec2, yaw: f32) -> Self {
        Self { pos, yaw }
    }
    /// Unit vector pointing forward.
    pub fn forward(&self) -> Vec2 {
        Vec2::new(self.yaw.cos(), self.yaw.sin())
    }
    /// Unit vector pointing to the vehicle's left.
    pub fn left(&self) -> Vec2 {
        let f = self.forward();
        Vec2::new(-f.y, f.x)
    }
    /// A world point expressed in this pose's frame: (forward, left) [m].
    pub fn to_local(&self, p: Vec2) -> Vec2 {
        let d = p - self.pos;
        Vec2::new(d.dot(self.forward()), d.dot(self.left()))
    }
    /// A point given in this pose's frame (forward, left) [m] in world coordinates.
    pub fn to_world(&self, local: Vec2) -> Vec2 {
        self.pos + self.forward() * local.x + self.left() * local.y
    }
}

/// Wraps an angle to [−π, π).
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut x = (a + std::f32::consts::PI) % two_pi;
    if x < 0.0 {
        x += two_pi;
    }
    x - std::f32::consts::PI
}

/// The closest point to `p` on segment `a`–`b`, and its parameter t ∈ [0, 1].
pub fn closest_on_segment(p: Vec2, a: Vec2, b: Vec2) -> (Vec2, f32) {
    let ab = b - a;
    let len2 = ab.length_squared();
    if len2 <= f32::EPSILON {
        return (a, 0.0);
    }
    let t = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
    (a + ab * t, t)
}

/// Whether segments `a1`–`a2` and `b1`–`b2` intersect (touching counts).
pub fn segments_intersect(a1: Vec2, a2: Vec2, b1: Vec2, b2: Vec2) -> bool {
    let d1 = a2 - a1;
    let d2 = b2 - b1;
    let denom = d1.perp_dot(d2);
    if denom.abs() < 1e-9 {
        return false;
    }
    let t = (b1 - a1).perp_dot(d2) / denom;
    let u = (b1 - a1).perp_dot(d1) / denom;
    (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)
}

/// Whether `p` lies inside the simple polygon `poly` (even-odd rule).
pub fn point_in_polygon(p: Vec2, poly: &[Vec2]) -> bool {
    let mut inside = false;
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// The four corners of an oriented box, counter-clockwise from rear-right.
pub fn box_corners(pose: &Pose, half_length: f32, half_width: f32) -> [Vec2; 4] {
    let f = pose.forward() * half_length;
    let l = pose.left() * half_width;
    [
        pose.pos - f - l,
        pose.pos + f - l,
        pose.pos + f + l,
        pose.pos - f + l,
    ]
}

/// An open polyline with its cumulative arc length.
#[derive(Clone, Debug, PartialEq)]
pub struct Polyline {
    points: Vec<Vec2>,
    /// `cum[i]` is the arc length from the first point to point `i` [m].
    cum: Vec<f32>,
}

impl Polyline {
    /// Builds a polyline, dropping consecutive duplicate points. Needs at least two distinct
    /// points; returns `None` otherwise.
    pub fn new(points: Vec<Vec2>) -> Option<Self> {
        let mut pts: Vec<Vec2> = Vec::with_capacity(points.len());
        for p in points {
            if !p.is_finite() {
                return None;
            }
            if pts.last().is_none_or(|q| q.distance(p) > 1e-4) {
                pts.push(p);
            }
        }
        if pts.len() < 2 {
            return None;
        }
        let mut cum = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        cum.push(0.0);
        for w in pts.windows(2) {
            acc += w[0].distance(w[1]);
            cum.push(acc);
        }
        Some(Self { points: pts, cum })
    }

    /// The vertices.
    pub fn points(&self) -> &[Vec2] {
        &self.points
    }

    /// Total length [m].
    pub fn length(&self) -> f32 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Index of the segment that contains arc position `s` (clamped).
    fn segment_at(&self, s: f32) -> usize {
        let n = self.points.len() - 1;
        match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(n - 1),
            Err(i) => i.saturating_sub(1).min(n - 1),
        }
    }

    /// The point at arc position `s` [m] (clamped to the ends).
    pub fn point_at(&self, s: f32) -> Vec2 {
        let s = s.clamp(0.0, self.length());
        let i = self.segment_at(s);
        let seg = self.cum[i + 1] - self.cum[i];
        let t = if seg > 0.0 {
            (s - self.cum[i]) / seg
        } else {
            0.0
        };
        self.points[i].lerp(self.points[i + 1], t)
    }

    /// The heading [rad] of the segment at arc position `s`.
    pub fn heading_at(&self, s: f32) -> f32 {
        let i = self.segment_at(s.clamp(0.0, self.length()));
        let d = self.points[i + 1] - self.points[i];
        d.y.atan2(d.x)
    }

    /// The pose (point and heading) at arc position `s`.
    pub fn pose_at(&self, s: f32) -> Pose {
        Pose::new(self.point_at(s), self.heading_at(s))
    }

    /// Projects `p`: returns (arc position s, signed lateral offset, positive to the left,
    /// distance). Searches every segment; the map's spatial index narrows the candidates first.
    pub fn project(&self, p: Vec2) -> Projection {
        let mut best = Projection {
            s: 0.0,
            lateral: 0.0,
            distance: f32::INFINITY,
        };
        for i in 0..self.points.len() - 1 {
            let pr = self.project_on_segment(p, i);
            if pr.distance < best.distance {
                best = pr;
            }
        }
        best
    }

    /// Projects `p` on segment `i` only.
    pub fn project_on_segment(&self, p: Vec2, i: usize) -> Projection {
        let (a, b) = (self.points[i], self.points[i + 1]);
        let (q, t) = closest_on_segment(p, a, b);
        let s = self.cum[i] + t * (self.cum[i + 1] - self.cum[i]);
        let dir = (b - a).normalize_or_zero();
        let lateral = dir.perp_dot(p - q).signum() * p.distance(q);
        Projection {
            s,
            lateral,
            distance: p.distance(q),
        }
    }

    /// Number of segments.
    pub fn segment_count(&self) -> usize {
        self.points.len() - 1
    }

    /// The polyline shifted sideways by `offset` [m] (positive to the left), vertex by vertex
    /// along the averaged normals. Returns `None` if the result degenerates.
    pub fn offset(&self, offset: f32) -> Option<Polyline> {
        let n = self.points.len();
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let d_prev = if i > 0 {
                (self.points[i] - self.points[i - 1]).normalize_or_zero()
            } else {
                Vec2::ZERO
            };
            let d_next = if i + 1 < n {
                (self.points[i + 1] - self.points[i]).normalize_or_zero()
            } else {
                Vec2::ZERO
            };
            let d = (d_prev + d_next).normalize_or_zero();
            let normal = Vec2::new(-d.y, d.x);
            // Keep the offset distance constant at corners (miter), bounded for sharp turns.
            let cos_half = if i > 0 && i + 1 < n {
                normal.dot(Vec2::new(-d_next.y, d_next.x)).max(0.5)
            } else {
                1.0
            };
            out.push(self.points[i] + normal * (offset / cos_half));
        }
        Polyline::new(out)
    }

    /// Points resampled every `step` metres, both ends included.
    pub fn resample(&self, step: f32) -> Vec<Vec2> {
        let len = self.length();
        let n = (len / step).ceil().max(1.0) as usize;
        (0..=n)
            .map(|k| self.point_at(len * k as f32 / n as f32))
            .collect()
    }

    /// The reversed polyline.
    pub fn reversed(&self) -> Polyline {
        let mut p = self.points.clone();
        p.reverse();
        Polyline::new(p).expect("a valid polyline stays valid when reversed")
    }

    /// The part between arc positions `s0` < `s1`.
    pub fn slice(&self, s0: f32, s1: f32) -> Option<Polyline> {
        let (s0, s1) = (s0.clamp(0.0, self.length()), s1.clamp(0.0, self.length()));
        let mut pts = vec![self.point_at(s0)];
        for (i, c) in self.cum.iter().enumerate() {
            if *c > s0 && *c < s1 {
                pts.push(self.points[i]);
            }
        }
        pts.push(self.point_at(s1));
        Polyline::new(pts)
    }
}

/// The result of projecting a point on a polyline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc position of the closest point [m].
    pub s: f32,
    /// Signed lateral offset [m], positive to the left of the direction of travel.
    pub lateral: f32,
    /// Unsigned distance to the closest point [m].
    pub distance: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_arc_length_and_projection() {
        let pl = Polyline::new(vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 10.0),
        ])
        .unwrap();
        assert_eq!(pl.length(), 20.0);
        assert_eq!(pl.point_at(15.0), Vec2::new(10.0, 5.0));
        let pr = pl.project(Vec2::new(5.0, 2.0));
        assert!((pr.s - 5.0).abs() < 1e-6 && (pr.lateral - 2.0).abs() < 1e-6);
        let pr = pl.project(Vec2::new(12.0, 5.0));
        assert!((pr.s - 15.0).abs() < 1e-6 && (pr.lateral + 2.0).abs() < 1e-6);
        assert!(Polyline::new(vec![Vec2::ZERO, Vec2::ZERO]).is_none());
    }

    #[test]
    fn offset_keeps_distance() {
        let pl = Polyline::new(vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(10.0, 10.0),
        ])
        .unwrap();
        let left = pl.offset(1.0).unwrap();
        assert!((left.points()[1] - Vec2::new(9.0, 1.0)).length() < 1e-5);
    }

    #[test]
    fn angles_wrap() {
        assert!((wrap_angle(3.0 * std::f32::consts::PI) + std::f32::consts::PI).abs() < 1e-5);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-6);
    }

    #[test]
    fn pose_frames_round_trip() {
        let pose = Pose::new(Vec2::new(3.0, 4.0), 0.7);
        let w = Vec2::new(-2.0, 9.0);
        assert!((pose.to_world(pose.to_local(w)) - w).length() < 1e-5);
        assert!(point_in_polygon(
            Vec2::new(0.5, 0.5),
            &[Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y]
        ));
    }
}
