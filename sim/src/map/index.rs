//! A uniform grid over lane segments for the map's spatial queries.
//!
//! Towns are a few square kilometres with a few thousand segments; a fixed grid of 10 m cells
//! answers "nearest lane", "lanes within r" and "on the drivable area" by looking at a handful
//! of cells, with no allocation on the hot path, and its results do not depend on insertion
//! order beyond the fixed lane order (ties break on the lower lane id).

use glam::Vec2;

use super::{Lane, LaneId};
use crate::geom::{wrap_angle, Projection};

/// Cell size [m].
const CELL: f32 = 10.0;
/// The most cells the grid may have: a map wider than 10 km × 10 km gets larger cells (the
/// queries' results do not depend on the cell size, only their cost does), so a map's extent
/// can never size the grid beyond about 25 MB.
const MAX_CELLS: usize = 1 << 20;

/// A lane found by a spatial query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaneHit {
    /// The lane.
    pub lane: LaneId,
    /// Arc position of the closest point on its centre line [m].
    pub s: f32,
    /// Signed lateral offset from the centre line [m], positive to the left.
    pub lateral: f32,
    /// Distance to the centre line [m].
    pub distance: f32,
}

/// The grid: for each cell, the (lane, segment) pairs whose padded bounding box touches it.
#[derive(Clone, Debug)]
pub struct SpatialIndex {
    origin: Vec2,
    /// Cell size [m]: [`CELL`], or a power-of-two multiple of it for very large maps.
    cell: f32,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<(LaneId, u32)>>,
}

impl SpatialIndex {
    /// Builds the grid over all lane segments, each padded by half its lane's width.
    pub fn new(lanes: &[Lane]) -> Self {
        let mut lo = Vec2::splat(f32::INFINITY);
        let mut hi = Vec2::splat(f32::NEG_INFINITY);
        for l in lanes {
            for p in l.centre.points() {
                lo = lo.min(*p);
                hi = hi.max(*p);
            }
        }
        let origin = lo - Vec2::splat(2.0 * CELL);
        let dims = |cell: f32| {
            let n = |extent: f32| ((extent / cell).ceil().min(1e9) as usize + 2).max(1);
            (n(hi.x - origin.x), n(hi.y - origin.y))
        };
        let mut cell = CELL;
        let (mut cols, mut rows) = dims(cell);
        while cols.saturating_mul(rows) > MAX_CELLS {
            cell *= 2.0;
            (cols, rows) = dims(cell);
        }
        let mut cells = vec![Vec::new(); cols * rows];
        for (li, l) in lanes.iter().enumerate() {
            let pad = l.width / 2.0;
            for (si, w) in l.centre.points().windows(2).enumerate() {
                let a = w[0].min(w[1]) - Vec2::splat(pad);
                let b = w[0].max(w[1]) + Vec2::splat(pad);
                let (c0, r0) = Self::cell_of(origin, cell, a);
                let (c1, r1) = Self::cell_of(origin, cell, b);
                for r in r0..=r1.min(rows - 1) {
                    for c in c0..=c1.min(cols - 1) {
                        cells[r * cols + c].push((li as LaneId, si as u32));
                    }
                }
            }
        }
        Self {
            origin,
            cell,
            cols,
            rows,
            cells,
        }
    }

    fn cell_of(origin: Vec2, cell: f32, p: Vec2) -> (usize, usize) {
        let d = (p - origin) / cell;
        (d.x.max(0.0) as usize, d.y.max(0.0) as usize)
    }

    /// Calls `f` for every (lane, segment) registered in the cells overlapping the square of
    /// half-side `r` around `p`. A segment may be visited more than once.
    fn visit(&self, p: Vec2, r: f32, mut f: impl FnMut(LaneId, u32)) {
        let (c0, r0) = Self::cell_of(self.origin, self.cell, p - Vec2::splat(r));
        let (c1, r1) = Self::cell_of(self.origin, self.cell, p + Vec2::splat(r));
        if c0 >= self.cols || r0 >= self.rows {
            return;
        }
        for row in r0..=r1.min(self.rows - 1) {
            for col in c0..=c1.min(self.cols - 1) {
                for &(l, s) in &self.cells[row * self.cols + col] {
                    f(l, s);
                }
            }
        }
    }

    /// The nearest lane centre line within `max_dist` [m] of `p`. With `heading = Some((yaw,
    /// tol))` only lanes whose direction at the closest point is within `tol` [rad] of `yaw`
    /// count. Ties go to the lower lane id.
    pub fn nearest(
        &self,
        lanes: &[Lane],
        p: Vec2,
        max_dist: f32,
        heading: Option<(f32, f32)>,
    ) -> Option<LaneHit> {
        let mut radius = CELL.min(max_dist);
        loop {
            let mut best: Option<LaneHit> = None;
            self.visit(p, radius, |l, s| {
                let lane = &lanes[l as usize];
                let pr = lane.centre.project_on_segment(p, s as usize);
                if pr.distance > max_dist {
                    return;
                }
                if let Some((yaw, tol)) = heading {
                    if wrap_angle(lane.centre.heading_at(pr.s) - yaw).abs() > tol {
                        return;
                    }
                }
                let better = match &best {
                    None => true,
                    Some(b) => {
                        pr.distance < b.distance || (pr.distance == b.distance && l < b.lane)
                    }
                };
                if better {
                    best = Some(hit(l, pr));
                }
            });
            // A hit closer than the searched radius cannot be beaten by a farther cell.
            if let Some(b) = best {
                if b.distance <= radius || radius >= max_dist {
                    return Some(b);
                }
            } else if radius >= max_dist {
                return None;
            }
            radius = (radius * 2.0).min(max_dist);
        }
    }

    /// Every lane with a centre-line point within `radius` [m] of `p`, with its closest hit,
    /// sorted by lane id.
    pub fn within(&self, lanes: &[Lane], p: Vec2, radius: f32) -> Vec<LaneHit> {
        let mut out: Vec<LaneHit> = Vec::new();
        self.visit(p, radius, |l, s| {
            let pr = lanes[l as usize].centre.project_on_segment(p, s as usize);
            if pr.distance > radius {
                return;
            }
            match out.iter_mut().find(|h| h.lane == l) {
                Some(h) if pr.distance < h.distance => *h = hit(l, pr),
                Some(_) => {}
                None => out.push(hit(l, pr)),
            }
        });
        out.sort_by_key(|h| h.lane);
        out
    }

    /// Whether `p` is within half a lane width of some lane's centre line.
    pub fn on_lane_strip(&self, lanes: &[Lane], p: Vec2) -> bool {
        let mut found = false;
        let (col, row) = Self::cell_of(self.origin, self.cell, p);
        if col >= self.cols || row >= self.rows {
            return false;
        }
        for &(l, s) in &self.cells[row * self.cols + col] {
            let lane = &lanes[l as usize];
            if lane.centre.project_on_segment(p, s as usize).distance <= lane.width / 2.0 {
                found = true;
                break;
            }
        }
        found
    }
}

fn hit(lane: LaneId, pr: Projection) -> LaneHit {
    LaneHit {
        lane,
        s: pr.s,
        lateral: pr.lateral,
        distance: pr.distance,
    }
}
