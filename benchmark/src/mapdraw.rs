//! Pictures of whole maps: lanes, boundaries, junctions, signals, stop signs, walk paths, the
//! building line (the static layout the ego can collide with) and routes, drawn top-down (north up) to an RGB image.
//!
//! The drawing reuses the simulator's scan-line rasteriser (`sim::raster`), so a map picture
//! and the bird's-eye view agree on what is inside a shape.

use glam::Vec2;
use image::{Rgb, RgbImage};
use sim::map::{BoundaryKind, LaneGraph, LightState, Route};
use sim::raster::{fill_polygon, fill_polyline, thick_segment};

/// Colours of the map picture.
mod palette {
    pub const BACKGROUND: [u8; 3] = [24, 26, 27];
    pub const WALK: [u8; 3] = [70, 70, 62];
    pub const CROSSING: [u8; 3] = [110, 110, 96];
    pub const ROAD: [u8; 3] = [72, 78, 80];
    pub const JUNCTION: [u8; 3] = [84, 90, 92];
    pub const SOLID: [u8; 3] = [235, 235, 235];
    pub const BROKEN: [u8; 3] = [150, 150, 150];
    pub const BUILDING_LINE: [u8; 3] = [200, 120, 40];
    pub const STOP_SIGN: [u8; 3] = [200, 40, 160];
    pub const GREEN: [u8; 3] = [0, 220, 0];
    pub const YELLOW: [u8; 3] = [240, 220, 0];
    pub const RED: [u8; 3] = [230, 0, 0];
    pub const ROUTES: [[u8; 3]; 6] = [
        [60, 140, 255],
        [255, 150, 40],
        [80, 220, 200],
        [230, 90, 230],
        [250, 250, 120],
        [140, 255, 120],
    ];
}

/// Options of a map picture.
#[derive(Clone, Copy, Debug)]
pub struct DrawOptions {
    /// Resolution [px/m].
    pub px_per_m: f32,
    /// Margin around the map [m].
    pub margin: f32,
    /// Time at which light states are shown [s].
    pub time: f32,
}

impl Default for DrawOptions {
    fn default() -> Self {
        Self {
            px_per_m: 2.0,
            margin: 10.0,
            time: 0.0,
        }
    }
}

/// Resolution that keeps the longer image side at most `max_px` pixels.
pub fn fit_resolution(map: &LaneGraph, wanted_px_per_m: f32, max_px: u32) -> f32 {
    let size = map.bounds.1 - map.bounds.0 + Vec2::splat(20.0);
    wanted_px_per_m.min(max_px as f32 / size.max_element().max(1.0))
}

struct Canvas {
    img: RgbImage,
    origin: Vec2,
    scale: f32,
}

impl Canvas {
    fn to_px(&self, p: Vec2) -> Vec2 {
        let h = self.img.height() as f32;
        Vec2::new(
            (p.x - self.origin.x) * self.scale,
            h - (p.y - self.origin.y) * self.scale,
        )
    }
    fn fill(&mut self, world: &[Vec2], c: [u8; 3]) {
        let px: Vec<Vec2> = world.iter().map(|p| self.to_px(*p)).collect();
        let (w, h) = (self.img.width() as usize, self.img.height() as usize);
        let img = &mut self.img;
        fill_polygon(&px, w, h, |r, c0, c1| {
            (c0..c1).for_each(|x| img.put_pixel(x as u32, r as u32, Rgb(c)))
        });
    }
    fn line(&mut self, world: &[Vec2], thickness_px: f32, c: [u8; 3]) {
        let px: Vec<Vec2> = world.iter().map(|p| self.to_px(*p)).collect();
        let (w, h) = (self.img.width() as usize, self.img.height() as usize);
        let img = &mut self.img;
        fill_polyline(&px, thickness_px, w, h, |r, c0, c1| {
            (c0..c1).for_each(|x| img.put_pixel(x as u32, r as u32, Rgb(c)))
        });
    }
}

/// Draws `map` and `routes` into an image.
pub fn draw_map(map: &LaneGraph, routes: &[Route], opt: &DrawOptions) -> RgbImage {
    let origin = map.bounds.0 - Vec2::splat(opt.margin);
    let size = map.bounds.1 - map.bounds.0 + Vec2::splat(2.0 * opt.margin);
    let w = ((size.x * opt.px_per_m).ceil() as u32).max(1);
    let h = ((size.y * opt.px_per_m).ceil() as u32).max(1);
    let mut cv = Canvas {
        img: RgbImage::from_pixel(w, h, Rgb(palette::BACKGROUND)),
        origin,
        scale: opt.px_per_m,
    };
    let line_px = (0.25 * opt.px_per_m).max(1.0);

    for wp in &map.walk_paths {
        let c = if wp.crossing {
            palette::CROSSING
        } else {
            palette::WALK
        };
        cv.line(wp.line.points(), wp.width * opt.px_per_m, c);
    }
    for j in &map.junctions {
        cv.fill(&j.polygon, palette::JUNCTION);
    }
    for lane in &map.lanes {
        let c = if lane.junction.is_some() {
            palette::JUNCTION
        } else {
            palette::ROAD
        };
        for seg in lane.centre.points().windows(2) {
            cv.fill(&thick_segment(seg[0], seg[1], lane.width), c);
        }
    }
    for lane in map.lanes.iter().filter(|l| l.junction.is_none()) {
        for (kind, side) in [(lane.left_boundary, 1.0f32), (lane.right_boundary, -1.0)] {
            let Some(edge) = lane.centre.offset(side * lane.width / 2.0) else {
                continue;
            };
            match kind {
                BoundaryKind::Solid => cv.line(edge.points(), line_px, palette::SOLID),
                BoundaryKind::Broken => {
                    // 3 m dashes, 3 m gaps.
                    let mut s = 0.0;
                    while s < edge.length() {
                        let dash = [
                            edge.point_at(s),
                            edge.point_at((s + 3.0).min(edge.length())),
                        ];
                        cv.line(&dash, line_px, palette::BROKEN);
                        s += 6.0;
                    }
                }
                BoundaryKind::None => {}
            }
        }
    }
    for l in map.building_line().loops() {
        cv.line(l, line_px, palette::BUILDING_LINE);
    }
    for (k, r) in routes.iter().enumerate() {
        cv.line(
            r.line.points(),
            (1.0 * opt.px_per_m).max(2.0),
            palette::ROUTES[k % palette::ROUTES.len()],
        );
    }
    for s in &map.stop_signs {
        cv.fill(&s.zone, palette::STOP_SIGN);
    }
    for sl in &map.stop_lines {
        let c = match map.signal_state(sl.signal, opt.time) {
            LightState::Green | LightState::Off => palette::GREEN,
            LightState::Yellow => palette::YELLOW,
            LightState::Red => palette::RED,
        };
        cv.line(&[sl.a, sl.b], (1.2 * opt.px_per_m).max(2.0), c);
    }
    cv.img
}
