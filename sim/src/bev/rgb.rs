//! An RGB picture of a BEV for people, in Roach's debug palette.
//!
//! Painted in Roach's order (`bev_and_metrics.md` §1.8), later layers over earlier ones:
//! road, route, lane lines (solid, then white broken), lights, vehicles, walkers, and last the
//! ego box in white. History frame i (0 = oldest) is tinted towards white by (3 − i)·0.2, so the
//! current frame is the saturated one and older ones fade. The light channels carry 255 for
//! both a red light and the stop sign; to paint the stop sign in its own colour (160, 160, 0), as
//! Roach's render does from its separate stop mask, [`Bev`] keeps each frame's stop-sign box
//! beside the channels, and its 255 pixels are painted olive over the lights.
//! The file writing lives in the benchmark crate; this is a pure function of the BEV.

use glam::Vec2;

use super::{channel, value, Bev};
use crate::raster::fill_polygon;

/// Roach's debug colours.
pub mod colour {
    /// Background.
    pub const BACKGROUND: [u8; 3] = [0, 0, 0];
    /// Drivable area.
    pub const ROAD: [u8; 3] = [46, 52, 54];
    /// Route.
    pub const ROUTE: [u8; 3] = [136, 138, 133];
    /// Lane boundary.
    pub const LANE: [u8; 3] = [255, 0, 255];
    /// White broken lane boundary.
    pub const BROKEN: [u8; 3] = [255, 140, 255];
    /// Stop sign.
    pub const STOP: [u8; 3] = [160, 160, 0];
    /// Green light.
    pub const GREEN: [u8; 3] = [0, 255, 0];
    /// Yellow light.
    pub const YELLOW: [u8; 3] = [255, 255, 0];
    /// Red light.
    pub const RED: [u8; 3] = [255, 0, 0];
    /// Vehicle.
    pub const VEHICLE: [u8; 3] = [0, 0, 255];
    /// Walker.
    pub const WALKER: [u8; 3] = [0, 255, 255];
    /// Ego.
    pub const EGO: [u8; 3] = [255, 255, 255];
}

/// The palette as (name, colour) pairs, for legends.
pub const PALETTE: [(&str, [u8; 3]); 11] = [
    ("road", colour::ROAD),
    ("route", colour::ROUTE),
    ("lane", colour::LANE),
    ("broken lane", colour::BROKEN),
    ("stop sign", colour::STOP),
    ("green", colour::GREEN),
    ("yellow", colour::YELLOW),
    ("red", colour::RED),
    ("vehicle", colour::VEHICLE),
    ("walker", colour::WALKER),
    ("ego", colour::EGO),
];

/// `c` moved towards white by `factor` (0: unchanged, 1: white).
pub fn tint(c: [u8; 3], factor: f32) -> [u8; 3] {
    c.map(|x| {
        (x as f32 + (255.0 - x as f32) * factor)
            .round()
            .clamp(0.0, 255.0) as u8
    })
}

/// Paints `c` on every pixel `k` of the RGB image `img` where `mask(k)`.
fn paint(img: &mut [u8], mask: impl Fn(usize) -> bool, c: [u8; 3]) {
    for (k, px) in img.chunks_exact_mut(3).enumerate() {
        if mask(k) {
            px.copy_from_slice(&c);
        }
    }
}

/// The BEV as a row-major RGB image (size × size × 3), with the ego box of half-length
/// `ego_half.x` and half-width `ego_half.y` [m] drawn in white unless `None`.
pub fn to_rgb(bev: &Bev, ego_half: Option<Vec2>) -> Vec<u8> {
    let cfg = bev.config();
    let n = cfg.size;
    let mut img = vec![0u8; n * n * 3];
    let ch = |c: usize| bev.channel(c);
    paint(&mut img, |k| ch(channel::DRIVABLE)[k] != 0, colour::ROAD);
    paint(&mut img, |k| ch(channel::ROUTE)[k] != 0, colour::ROUTE);
    paint(&mut img, |k| ch(channel::LANES)[k] != 0, colour::LANE);
    paint(
        &mut img,
        |k| ch(channel::LANES)[k] == value::BROKEN,
        colour::BROKEN,
    );
    for i in 0..4 {
        let f = (3 - i) as f32 * 0.2;
        let l = ch(channel::LIGHTS + i);
        paint(&mut img, |k| l[k] == value::GREEN, tint(colour::GREEN, f));
        paint(&mut img, |k| l[k] == value::YELLOW, tint(colour::YELLOW, f));
        paint(&mut img, |k| l[k] == value::RED, tint(colour::RED, f));
        if let Some(zone) = bev.stop_sign(i) {
            let stop = tint(colour::STOP, f);
            fill_polygon(&zone, n, n, |r, c0, c1| {
                for k in r * n + c0..r * n + c1 {
                    if l[k] == value::STOP {
                        img[k * 3..k * 3 + 3].copy_from_slice(&stop);
                    }
                }
            });
        }
    }
    for i in 0..4 {
        let f = (3 - i) as f32 * 0.2;
        let v = ch(channel::VEHICLES + i);
        paint(&mut img, |k| v[k] != 0, tint(colour::VEHICLE, f));
    }
    for i in 0..4 {
        let f = (3 - i) as f32 * 0.2;
        let w = ch(channel::WALKERS + i);
        paint(&mut img, |k| w[k] != 0, tint(colour::WALKER, f));
    }
    if let Some(h) = ego_half {
        let (cx, cy) = cfg.ego_to_pixel(0.0, 0.0);
        let s = cfg.px_per_m();
        let (dx, dy) = (h.y * s, h.x * s);
        let poly = [
            Vec2::new(cx - dx, cy - dy),
            Vec2::new(cx + dx, cy - dy),
            Vec2::new(cx + dx, cy + dy),
            Vec2::new(cx - dx, cy + dy),
        ];
        fill_polygon(&poly, n, n, |r, c0, c1| {
            for px in img[(r * n + c0) * 3..(r * n + c1) * 3].chunks_exact_mut(3) {
                px.copy_from_slice(&colour::EGO);
            }
        });
    }
    img
}
