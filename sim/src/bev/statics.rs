//! The static layers (drivable area, lane boundaries): rasterised once per town, sampled per
//! frame.
//!
//! Roach draws each town once into world-aligned rasters at 5 px/m and warps them into the ego
//! frame with OpenCV's bilinear `warpAffine`, then keeps every pixel whose interpolated value is
//! above zero (`bev_and_metrics.md` §1.2–1.3). We do the same at the BEV's own resolution
//! from 4 px/m up (the paper's 5 px/m BEV is Roach's pipeline exactly), and at twice it below
//! (see [`oversample`]: the 64 px BEV's lines would otherwise come out 1.2 m thick):
//!
//! * **Drivable area**: every lane (connectors included) as its strip widened by 0.5 m on each
//!   side, Roach's 5 px (1 m) outline, plus the junction polygons with the same outline.
//! * **Lane boundaries**: both edges of every lane outside junctions, 1 raster cell wide, of
//!   any kind (Roach's `lane_marking_all` keeps unmarked road edges too); broken ones are
//!   flagged so that they read 120 where they overlap a solid one, as Roach's overwrite does.
//!
//! One byte per cell holds the three bits (drivable, line, broken). Bilinear interpolation
//! followed by "> 0" sets a sample exactly when one of the 2×2 cells around it is set, so the
//! raster is stored pre-dilated (each cell the OR of itself and its three neighbours towards
//! +x/+y) and a frame needs a single nearest lookup per pixel: the cell at
//! `floor(g − 0.5)`, `g` being the sample's continuous raster coordinate. Along a BEV row
//! the sample positions form an affine sequence, so a pixel costs a multiply-add per axis, two
//! float-to-int conversions, a bounds test and a table lookup.
//!
//! Memory is one byte per cell: a 1 km² town costs 25 MB at 5 px/m and 11 MB for the 64 px BEV
//! (3.3 cells/m).
//! Rasters are shared through a process-wide cache keyed by the lane graph (by `Arc`
//! identity) and the BEV size, so every environment on one town reuses one raster.

use std::sync::{Arc, Mutex, Weak};

use glam::Vec2;

use crate::geom::Pose;
use crate::map::{BoundaryKind, LaneGraph};
use crate::raster::{fill_polygon, fill_polyline, fill_polyline_butt};

use super::{channel, value, Bev, BevConfig};

const DRIVABLE: u8 = 1;
const LINE: u8 = 2;
const BROKEN: u8 = 4;
/// Margin around the lanes' bounding box [m].
const MARGIN: f32 = 10.0;
/// Widening of each side of a lane strip and junction outline [m] (Roach's 5 px outline / 2).
const ROAD_OUTLINE: f32 = 0.5;
/// Keeps float-to-int truncation a floor for samples up to this far left of the raster [cells].
const FLOOR_BIAS: f32 = 4096.0;

/// Channel 0 and 2 values for each cell code.
const LUT_DRIVABLE: [u8; 8] = {
    let mut t = [0u8; 8];
    let mut c = 0;
    while c < 8 {
        t[c] = if c as u8 & DRIVABLE != 0 {
            value::ON
        } else {
            0
        };
        c += 1;
    }
    t
};
const LUT_LANES: [u8; 8] = {
    let mut t = [0u8; 8];
    let mut c = 0;
    while c < 8 {
        t[c] = if c as u8 & BROKEN != 0 {
            value::BROKEN
        } else if c as u8 & LINE != 0 {
            value::ON
        } else {
            0
        };
        c += 1;
    }
    t
};

/// A town's static layers as a world-aligned raster, ready to be sampled into BEVs of one size.
#[derive(Clone, Debug)]
pub struct StaticLayers {
    config: BevConfig,
    /// World position of the raster's corner (cell (0, 0)'s lower-left) [m].
    origin: Vec2,
    /// Resolution [cells/m]: the BEV's times [`oversample`].
    res: f32,
    width: usize,
    height: usize,
    /// Pre-dilated cell codes, row = world y.
    cells: Vec<u8>,
}

/// Raster cells per BEV pixel: 1 from 4 px/m up (Roach's own construction, lines ≈ 2 px),
/// 2 below, so that a low-resolution BEV gets ≈ 1 px lines instead of ≈ 2 px ones (the 2×2
/// bilinear dilation then spans one BEV pixel, and a row of samples two cells apart always
/// hits a two-cell band).
pub fn oversample(config: BevConfig) -> usize {
    if config.px_per_m() >= 4.0 {
        1
    } else {
        2
    }
}

/// A span writer that ORs `bits` into a row-major raster of `width` cells.
fn or_into(raw: &mut [u8], width: usize, bits: u8) -> impl FnMut(usize, usize, usize) + '_ {
    move |r, c0, c1| {
        for v in &mut raw[r * width + c0..r * width + c1] {
            *v |= bits;
        }
    }
}

type CacheEntry = (Weak<LaneGraph>, BevConfig, Arc<StaticLayers>);
static CACHE: Mutex<Vec<CacheEntry>> = Mutex::new(Vec::new());

impl StaticLayers {
    /// Rasterises the static layers of `map` for BEVs of size `config`.
    pub fn build(map: &LaneGraph, config: BevConfig) -> Self {
        let res = config.px_per_m() * oversample(config) as f32;
        let (mut lo, mut hi) = map.bounds;
        for j in &map.junctions {
            for p in &j.polygon {
                lo = lo.min(*p);
                hi = hi.max(*p);
            }
        }
        let origin = lo - Vec2::splat(MARGIN);
        let extent = (hi + Vec2::splat(MARGIN) - origin) * res;
        let (width, height) = (
            extent.x.ceil().max(1.0) as usize,
            extent.y.ceil().max(1.0) as usize,
        );
        let mut raw = vec![0u8; width * height];
        let to_px = |p: Vec2| (p - origin) * res;
        let mut pts: Vec<Vec2> = Vec::new();
        for lane in &map.lanes {
            pts.clear();
            pts.extend(lane.centre.points().iter().map(|&p| to_px(p)));
            let thick = (lane.width + 2.0 * ROAD_OUTLINE) * res;
            fill_polyline_butt(
                &pts,
                thick,
                width,
                height,
                or_into(&mut raw, width, DRIVABLE),
            );
        }
        for j in &map.junctions {
            pts.clear();
            pts.extend(j.polygon.iter().map(|&p| to_px(p)));
            fill_polygon(&pts, width, height, or_into(&mut raw, width, DRIVABLE));
            if let Some(&first) = pts.first() {
                pts.push(first);
                fill_polyline(
                    &pts,
                    2.0 * ROAD_OUTLINE * res,
                    width,
                    height,
                    or_into(&mut raw, width, DRIVABLE),
                );
            }
        }
        for lane in map.lanes.iter().filter(|l| l.junction.is_none()) {
            for (side, kind) in [(1.0, lane.left_boundary), (-1.0, lane.right_boundary)] {
                let Some(edge) = lane.centre.offset(side * lane.width / 2.0) else {
                    continue;
                };
                pts.clear();
                pts.extend(edge.points().iter().map(|&p| to_px(p)));
                let bits = if kind == BoundaryKind::Broken {
                    LINE | BROKEN
                } else {
                    LINE
                };
                fill_polyline_butt(&pts, 1.0, width, height, or_into(&mut raw, width, bits));
            }
        }
        // Pre-dilate: cell (r, c) becomes the OR of (r, c), (r, c+1), (r+1, c), (r+1, c+1).
        let mut cells = vec![0u8; width * height];
        for r in 0..height {
            for c in 0..width {
                let mut v = raw[r * width + c];
                if c + 1 < width {
                    v |= raw[r * width + c + 1];
                }
                if r + 1 < height {
                    v |= raw[(r + 1) * width + c];
                    if c + 1 < width {
                        v |= raw[(r + 1) * width + c + 1];
                    }
                }
                cells[r * width + c] = v;
            }
        }
        Self {
            config,
            origin,
            res,
            width,
            height,
            cells,
        }
    }

    /// The raster of `map` for BEVs of size `config`, built on first use and shared by every
    /// caller holding the same `Arc` of the map.
    pub fn shared(map: &Arc<LaneGraph>, config: BevConfig) -> Arc<StaticLayers> {
        let mut cache = CACHE.lock().unwrap_or_else(|e| e.into_inner());
        cache.retain(|(w, _, _)| w.strong_count() > 0);
        for (w, c, layers) in cache.iter() {
            if *c == config && w.upgrade().is_some_and(|m| Arc::ptr_eq(&m, map)) {
                return layers.clone();
            }
        }
        let layers = Arc::new(Self::build(map, config));
        cache.push((Arc::downgrade(map), config, layers.clone()));
        layers
    }

    /// The BEV size this raster serves.
    pub fn config(&self) -> BevConfig {
        self.config
    }

    /// Raster size (width, height) [cells].
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Writes channels 0 (drivable) and 2 (lane boundaries) of `out` for an ego at `ego`.
    pub fn sample(&self, ego: Pose, out: &mut Bev) {
        let cfg = out.config();
        assert_eq!(cfg, self.config, "static layers built for another BEV size");
        let n = cfg.size;
        let s = cfg.px_per_m();
        let fwd = ego.forward();
        let right = Vec2::new(fwd.y, -fwd.x);
        // Pixel (col j, row i) has its centre at r = (j + ½ − n/2)/s right, f = (n − bottom −
        // i − ½)/s forward; its bilinear cell pair starts at floor(g − ½).
        let r0 = (0.5 - n as f32 / 2.0) / s;
        let f0 = cfg.row_forward(0);
        let g0 = (ego.pos + fwd * f0 + right * r0 - self.origin) * self.res
            - Vec2::splat(0.5 - FLOOR_BIAS);
        let dc = right * (self.res / s);
        let dr = -fwd * (self.res / s);
        let (w, h) = (self.width as u32, self.height as u32);
        let bias = FLOOR_BIAS as i32;
        let (drivable, rest) = out.data_mut().split_at_mut(cfg.pixels() * channel::LANES);
        let drivable = &mut drivable[..cfg.pixels()];
        let lanes = &mut rest[..cfg.pixels()];
        for i in 0..n {
            let row = g0 + dr * i as f32;
            let d_row = &mut drivable[i * n..(i + 1) * n];
            let l_row = &mut lanes[i * n..(i + 1) * n];
            for j in 0..n {
                let jf = j as f32;
                let ix = ((row.x + dc.x * jf) as i32 - bias) as u32;
                let iy = ((row.y + dc.y * jf) as i32 - bias) as u32;
                let code = if ix < w && iy < h {
                    self.cells[(iy * w + ix) as usize]
                } else {
                    0
                };
                d_row[j] = LUT_DRIVABLE[code as usize & 7];
                l_row[j] = LUT_LANES[code as usize & 7];
            }
        }
    }
}
