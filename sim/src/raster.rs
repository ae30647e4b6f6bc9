//! Scan-line rasterisation shared by the bird's-eye view and the map pictures.
//!
//! Shapes are given in pixel coordinates (x = column, y = row, pixel centres at +0.5). A
//! pixel is set when its centre is inside the shape, the rule that makes adjacent polygons
//! tile without gaps or double coverage. The caller receives spans (row, first column, end
//! column exclusive) and writes whatever pixel type it has, so one routine serves `u8` masks and
//! RGB images alike.

use glam::Vec2;

/// Calls `span(row, x0, x1)` for every run of pixels whose centres lie inside `poly`
/// (even-odd rule), clipped to a `width` × `height` grid.
pub fn fill_polygon(
    poly: &[Vec2],
    width: usize,
    height: usize,
    mut span: impl FnMut(usize, usize, usize),
) {
    if poly.len() < 3 || width == 0 || height == 0 {
        return;
    }
    let (mut y_min, mut y_max) = (f32::INFINITY, f32::NEG_INFINITY);
    for p in poly {
        y_min = y_min.min(p.y);
        y_max = y_max.max(p.y);
    }
    if !(y_min.is_finite() && y_max.is_finite()) {
        return;
    }
    let r0 = (y_min - 0.5).ceil().max(0.0) as usize;
    let r1 = ((y_max - 0.5).floor().min(height as f32 - 1.0)).max(-1.0);
    if r1 < 0.0 {
        return;
    }
    let r1 = r1 as usize;
    // A row crosses at most one edge per vertex. Small polygons (actor boxes, stop lines,
    // route segments: the per-frame BEV shapes) keep their crossings on the stack, so drawing
    // them allocates nothing.
    let mut stack = [0.0f32; SMALL_POLYGON];
    let mut heap: Vec<f32> = Vec::new();
    let buf: &mut [f32] = if poly.len() <= SMALL_POLYGON {
        &mut stack[..]
    } else {
        heap.resize(poly.len(), 0.0);
        &mut heap[..]
    };
    for row in r0..=r1 {
        let yc = row as f32 + 0.5;
        let mut n = 0;
        let mut j = poly.len() - 1;
        for i in 0..poly.len() {
            let (a, b) = (poly[j], poly[i]);
            if (a.y <= yc) != (b.y <= yc) {
                buf[n] = a.x + (yc - a.y) * (b.x - a.x) / (b.y - a.y);
                n += 1;
            }
            j = i;
        }
        let xs = &mut buf[..n];
        if n == 2 {
            if xs[0] > xs[1] {
                xs.swap(0, 1);
            }
        } else {
            xs.sort_unstable_by(f32::total_cmp);
        }
        for pair in xs.chunks_exact(2) {
            let c0 = (pair[0] - 0.5).ceil().max(0.0);
            let c1 = ((pair[1] - 0.5).floor() + 1.0).min(width as f32);
            if c1 > c0 {
                span(row, c0 as usize, c1 as usize);
            }
        }
    }
}

/// Polygons with at most this many vertices are filled without allocating.
const SMALL_POLYGON: usize = 16;

/// The rectangle around segment `a`–`b` with total thickness `thickness`, as a polygon.
pub fn thick_segment(a: Vec2, b: Vec2, thickness: f32) -> [Vec2; 4] {
    let d = (b - a).normalize_or(Vec2::X);
    let n = Vec2::new(-d.y, d.x) * (thickness / 2.0);
    [a + n, b + n, b - n, a - n]
}

/// Fills a polyline drawn with `thickness`, segment by segment, with round-ish joints (each
/// segment extended by half the thickness so that corners close).
pub fn fill_polyline(
    points: &[Vec2],
    thickness: f32,
    width: usize,
    height: usize,
    mut span: impl FnMut(usize, usize, usize),
) {
    for w in points.windows(2) {
        let d = (w[1] - w[0]).normalize_or(Vec2::X) * (thickness / 2.0);
        let quad = thick_segment(w[0] - d, w[1] + d, thickness);
        fill_polygon(&quad, width, height, &mut span);
    }
}

/// Fills a polyline drawn with `thickness` whose two ends are cut square at the end points
/// (butt caps). At an interior joint turning by θ both segments are extended by
/// (thickness / 2)·tan(θ / 2) (at most thickness / 2), which closes the outer corner up to the
/// miter point and adds nothing where the line runs straight, so a densely sampled line never
/// reaches back past its start. The BEV's route uses it so that the route starts exactly at the
/// ego and ends exactly where the look-ahead does.
pub fn fill_polyline_butt(
    points: &[Vec2],
    thickness: f32,
    width: usize,
    height: usize,
    mut span: impl FnMut(usize, usize, usize),
) {
    let n = points.len();
    let half = thickness / 2.0;
    let dir = |k: usize| (points[k + 1] - points[k]).normalize_or(Vec2::X);
    // Extension at interior vertex k (1 ≤ k ≤ n − 2): tan(θ/2) = |sin θ| / (1 + cos θ).
    let ext = |k: usize| {
        let (a, b) = (dir(k - 1), dir(k));
        let (sin, cos) = (a.perp_dot(b).abs(), a.dot(b));
        if 1.0 + cos < 1e-3 {
            half
        } else {
            (half * sin / (1.0 + cos)).min(half)
        }
    };
    for k in 0..n.saturating_sub(1) {
        let d = dir(k);
        let a = if k == 0 {
            points[0]
        } else {
            points[k] - d * ext(k)
        };
        let b = if k + 2 == n {
            points[k + 1]
        } else {
            points[k + 1] + d * ext(k + 1)
        };
        fill_polygon(&thick_segment(a, b, thickness), width, height, &mut span);
    }
}

/// A `u8` single-channel image with a helper to fill shapes in it.
#[derive(Clone, Debug, PartialEq)]
pub struct Mask {
    /// Width [px].
    pub width: usize,
    /// Height [px].
    pub height: usize,
    /// Row-major pixels.
    pub data: Vec<u8>,
}

impl Mask {
    /// An all-zero mask.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height],
        }
    }
    /// Sets the pixels inside `poly` to `value`.
    pub fn fill_polygon(&mut self, poly: &[Vec2], value: u8) {
        let w = self.width;
        let data = &mut self.data;
        fill_polygon(poly, w, self.height, |r, c0, c1| {
            data[r * w + c0..r * w + c1].fill(value)
        });
    }
    /// Sets the pixels under a thick polyline to `value`.
    pub fn fill_polyline(&mut self, points: &[Vec2], thickness: f32, value: u8) {
        let w = self.width;
        let data = &mut self.data;
        fill_polyline(points, thickness, w, self.height, |r, c0, c1| {
            data[r * w + c0..r * w + c1].fill(value)
        });
    }
    /// The pixel at (column, row).
    pub fn get(&self, col: usize, row: usize) -> u8 {
        self.data[row * self.width + col]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_covers_exact_pixels() {
        let mut m = Mask::new(10, 10);
        m.fill_polygon(
            &[
                Vec2::new(2.0, 2.0),
                Vec2::new(5.0, 2.0),
                Vec2::new(5.0, 4.0),
                Vec2::new(2.0, 4.0),
            ],
            9,
        );
        let count = m.data.iter().filter(|&&v| v == 9).count();
        assert_eq!(count, 6);
        assert_eq!(m.get(2, 2), 9);
        assert_eq!(m.get(5, 2), 0);
        assert_eq!(m.get(4, 3), 9);
    }

    #[test]
    fn butt_polyline_stops_at_its_ends_and_closes_joints() {
        let mut m = Mask::new(20, 20);
        let w = m.width;
        let pts = [
            Vec2::new(5.0, 10.0),
            Vec2::new(15.0, 10.0),
            Vec2::new(15.0, 2.0),
        ];
        fill_polyline_butt(&pts, 2.0, w, 20, |r, c0, c1| {
            m.data[r * w + c0..r * w + c1].fill(1)
        });
        // Nothing left of the first point: the end is cut square there.
        for r in 0..20 {
            assert_eq!(m.get(4, r), 0, "row {r} left of the start");
        }
        assert_eq!(m.get(5, 10), 1);
        assert_eq!(m.get(15, 1), 0, "past the last point");
        assert_eq!(m.get(15, 2), 1);
        // The outer corner of the joint is filled.
        assert_eq!(m.get(15, 10), 1);
        assert_eq!(m.get(15, 9), 1);
    }

    #[test]
    fn large_polygons_fill_like_small_ones() {
        // A 40-gon (heap path) approximating a circle of radius 8 fills about π·64 pixels.
        let poly: Vec<Vec2> = (0..40)
            .map(|k| {
                let a = k as f32 / 40.0 * std::f32::consts::TAU;
                Vec2::new(10.0 + 8.0 * a.cos(), 10.0 + 8.0 * a.sin())
            })
            .collect();
        let mut m = Mask::new(20, 20);
        m.fill_polygon(&poly, 1);
        let count = m.data.iter().filter(|&&v| v == 1).count() as f32;
        assert!(
            (count - std::f32::consts::PI * 64.0).abs() < 10.0,
            "{count}"
        );
    }

    #[test]
    fn shapes_outside_are_clipped() {
        let mut m = Mask::new(4, 4);
        m.fill_polygon(
            &[
                Vec2::new(-5.0, -5.0),
                Vec2::new(20.0, -5.0),
                Vec2::new(20.0, 20.0),
                Vec2::new(-5.0, 20.0),
            ],
            1,
        );
        assert!(m.data.iter().all(|&v| v == 1));
        let mut m = Mask::new(4, 4);
        m.fill_polyline(&[Vec2::new(-10.0, -10.0), Vec2::new(-5.0, -10.0)], 2.0, 1);
        assert!(m.data.iter().all(|&v| v == 0));
    }
}
