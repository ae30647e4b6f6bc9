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
    let mut xs: Vec<f32> = Vec::with_capacity(8);
    for row in r0..=r1 {
        let yc = row as f32 + 0.5;
        xs.clear();
        let mut j = poly.len() - 1;
        for i in 0..poly.len() {
            let (a, b) = (poly[j], poly[i]);
            if (a.y <= yc) != (b.y <= yc) {
                xs.push(a.x + (yc - a.y) * (b.x - a.x) / (b.y - a.y));
            }
            j = i;
        }
        xs.sort_by(f32::total_cmp);
        for pair in xs.chunks_exact(2) {
            let c0 = (pair[0] - 0.5).ceil().max(0.0);
            let c1 = ((pair[1] - 0.5).floor() + 1.0).min(width as f32);
            if c1 > c0 {
                span(row, c0 as usize, c1 as usize);
            }
        }
    }
}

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
