//! A sampled distance field over a map: how far each grid node lies outside the area that a
//! building line encloses (negative inside), built by painting capsules and polygons.
//!
//! Every shape paints only the nodes of its own bounding box, so the cost follows the road
//! area, not the map's extent; each node keeps the minimum of the values painted on it, so
//! the result does not depend on the painting order.

use glam::Vec2;

use crate::geom::closest_on_segment;

/// The most nodes a field may have; a larger map gets a coarser spacing (about 32 MB).
const MAX_NODES: usize = 1 << 23;

/// Nodes on a regular grid with a value each.
pub(crate) struct Field {
    origin: Vec2,
    /// Node spacing [m].
    pub(crate) step: f32,
    /// Nodes per row.
    pub(crate) cols: usize,
    /// Rows.
    pub(crate) rows: usize,
    /// Row-major node values; `far` where nothing was painted.
    pub(crate) values: Vec<f32>,
}

impl Field {
    /// A field over `lo`–`hi` (padded by two nodes), with node spacing `step` or a coarser
    /// one that keeps it under [`MAX_NODES`], every node at `far`.
    pub(crate) fn new(lo: Vec2, hi: Vec2, step: f32, far: f32) -> Self {
        let mut step = step;
        let dims = |step: f32| {
            let n = |extent: f32| (extent / step).ceil().min(1e9) as usize + 5;
            (n(hi.x - lo.x), n(hi.y - lo.y))
        };
        let (mut cols, mut rows) = dims(step);
        while cols.saturating_mul(rows) > MAX_NODES {
            step *= 2.0;
            (cols, rows) = dims(step);
        }
        Self {
            origin: lo - Vec2::splat(2.0 * step),
            step,
            cols,
            rows,
            values: vec![far; cols * rows],
        }
    }

    /// The world position of node (`i`, `j`).
    pub(crate) fn node(&self, i: usize, j: usize) -> Vec2 {
        self.origin + Vec2::new(i as f32, j as f32) * self.step
    }

    /// Node index ranges covering the box `lo`–`hi`, clamped to the grid.
    fn span(
        &self,
        lo: Vec2,
        hi: Vec2,
    ) -> (std::ops::RangeInclusive<usize>, std::ops::Range<usize>) {
        let a = ((lo - self.origin) / self.step).floor().max(Vec2::ZERO);
        let b = ((hi - self.origin) / self.step).ceil();
        let i0 = (a.x as usize).min(self.cols - 1);
        let i1 = (b.x.max(0.0) as usize).min(self.cols - 1);
        let j0 = (a.y as usize).min(self.rows - 1);
        let j1 = (b.y.max(0.0) as usize).min(self.rows - 1);
        (i0..=i1, j0..j1 + 1)
    }

    /// Paints the capsule of radius `r` around segment `a`–`b`: distance to it minus `r`.
    pub(crate) fn capsule(&mut self, a: Vec2, b: Vec2, r: f32) {
        let pad = Vec2::splat(r + self.step);
        let (is, js) = self.span(a.min(b) - pad, a.max(b) + pad);
        for j in js {
            for i in is.clone() {
                let p = self.node(i, j);
                let (q, _) = closest_on_segment(p, a, b);
                let v = &mut self.values[j * self.cols + i];
                *v = v.min(p.distance(q) - r);
            }
        }
    }

    /// Paints the polygon `poly` dilated by `r`: its edges as capsules and its inside (by
    /// even–odd scanlines) at `-r`.
    pub(crate) fn polygon(&mut self, poly: &[Vec2], r: f32) {
        if poly.len() < 3 {
            return;
        }
        for k in 0..poly.len() {
            self.capsule(poly[k], poly[(k + 1) % poly.len()], r);
        }
        let lo = poly
            .iter()
            .fold(Vec2::splat(f32::INFINITY), |m, p| m.min(*p));
        let hi = poly
            .iter()
            .fold(Vec2::splat(f32::NEG_INFINITY), |m, p| m.max(*p));
        let (_, js) = self.span(lo, hi);
        let mut xs = Vec::new();
        for j in js {
            let y = self.node(0, j).y;
            xs.clear();
            for k in 0..poly.len() {
                let (p, q) = (poly[k], poly[(k + 1) % poly.len()]);
                if (p.y > y) != (q.y > y) {
                    xs.push(p.x + (y - p.y) / (q.y - p.y) * (q.x - p.x));
                }
            }
            xs.sort_by(f32::total_cmp);
            for pair in xs.chunks_exact(2) {
                let (is, _) = self.span(Vec2::new(pair[0], y), Vec2::new(pair[1], y));
                for i in is {
                    let x = self.node(i, j).x;
                    if x >= pair[0] && x <= pair[1] {
                        let v = &mut self.values[j * self.cols + i];
                        *v = v.min(-r);
                    }
                }
            }
        }
    }
}
