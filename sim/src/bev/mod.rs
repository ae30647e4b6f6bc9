//! The observation: Roach's 15-channel bird's-eye view (BEV) and its 6-value measurement
//! vector.
//!
//! The policy in the paper (and Roach, whose expert produced the data) sees the world as a stack
//! of 15 `u8` masks around the ego, heading up (`../shared/reference/bev_and_metrics.md`
//! §1.2–1.9 is the specification):
//!
//! | channel | content | values |
//! |---|---|---|
//! | 0 | drivable area | 0 / 255 |
//! | 1 | route: the next 80 m, 3.2 m thick | 0 / 255 |
//! | 2 | lane boundaries, none inside junctions | 0 / 255 / 120 (white broken) |
//! | 3–6 | vehicles at t−15, t−10, t−5, t steps | 0 / 255 |
//! | 7–10 | walkers at the same times | 0 / 255 |
//! | 11–14 | stop lines of lights within 50 m, and the stop sign to obey, same times | 0 / 80 green / 170 yellow / 255 red or stop |
//!
//! # Geometry
//! The view is a square of [`FIELD_OF_VIEW`] = 38.4 m whatever its size in pixels, so a
//! 64 px BEV (1.67 px/m, the CPU default) sees what the paper's 192 px one (5 px/m) sees. The
//! ego centre sits [`BevConfig::bottom_px`] above the bottom edge (40 px at 192 px, scaled with
//! the size) and is laterally centred; its heading points to row 0 and its right-hand side to
//! growing columns. In continuous pixel coordinates (pixel centres at +0.5, the convention of
//! [`crate::raster`]) a point `f` metres ahead and `r` metres to the right of the ego lies at
//!
//! `x = W/2 + r·ppm`, `y = H − bottom − f·ppm`, i.e. pixel column `floor(x)`, row `floor(y)`.
//!
//! This is the reference's warp without its 191/192 factor: in OpenCV's integer-centre pixel
//! indices it reads `u = 95.5 + 5r`, `v = 151.5 − 5f` against the reference's
//! `u = (96 + 5r)·191/192`, `v = 191 − (40 + 5f)·191/192`, so the two agree to 0.3 px at the ego
//! and to at most 1 px at the edges of the view.
//!
//! # How it is drawn
//! The static layers (0 and 2) are rasterised once per town and BEV resolution into a
//! world-aligned [`StaticLayers`] raster and sampled per frame along the rotated pixel grid
//! (an affine walk, no trigonometry per pixel); the sampling reproduces Roach's
//! "bilinear warp, then > 0" exactly by looking up a raster pre-dilated over 2×2 cells
//! (see [`statics`]). The dynamic layers are drawn per frame with the shared scan-line filler of
//! [`crate::raster`]: actors as boxes, stop lines as 1.2 m thick segments, the route as a
//! 3.2 m thick polyline. History is a 20-deep ring of world-frame [`Snapshot`]s; the frames
//! at positions −16, −11, −6 and −1 are re-projected with the *current* ego pose, and early in
//! an episode the oldest snapshot stands in for the missing ones.

pub mod hazards;
pub mod history;
pub mod measure;
pub mod render;
pub mod rgb;
pub mod statics;

#[cfg(test)]
mod tests;

pub use hazards::{route_hazards, HAZARD_KINDS, HAZARD_NAMES};
pub use history::{ActorBox, History, LightMark, Snapshot, HISTORY_DEPTH, HISTORY_INDICES};
pub use measure::{gear_for_speed, Measurements, GEAR_UPSHIFT_SPEEDS};
pub use render::{route_ahead, BevRenderer, ROUTE_AHEAD, ROUTE_THICKNESS, STOP_LINE_THICKNESS};
pub use rgb::{to_rgb, PALETTE};
pub use statics::StaticLayers;

use serde::{Deserialize, Serialize};

use crate::rng::Digest;

/// Number of channels of the BEV.
pub const CHANNELS: usize = 15;
/// Side of the square field of view [m], whatever the size in pixels (Roach: 192 px at 5 px/m).
pub const FIELD_OF_VIEW: f32 = 38.4;
/// The paper's BEV side [px].
pub const PAPER_SIZE: usize = 192;
/// Distance from the bottom edge to the ego centre at [`PAPER_SIZE`] [px] (8 m).
pub const PAPER_BOTTOM_PX: f32 = 40.0;

/// Channel indices.
pub mod channel {
    /// Drivable area.
    pub const DRIVABLE: usize = 0;
    /// The route ahead.
    pub const ROUTE: usize = 1;
    /// Lane boundaries.
    pub const LANES: usize = 2;
    /// First of the four vehicle channels (oldest first).
    pub const VEHICLES: usize = 3;
    /// First of the four walker channels (oldest first).
    pub const WALKERS: usize = 7;
    /// First of the four light / stop-sign channels (oldest first).
    pub const LIGHTS: usize = 11;
}

/// Mask values.
pub mod value {
    /// Any set mask pixel; also a solid lane boundary, a red light and a stop sign.
    pub const ON: u8 = 255;
    /// A white broken lane boundary.
    pub const BROKEN: u8 = 120;
    /// A green light's stop line.
    pub const GREEN: u8 = 80;
    /// A yellow light's stop line.
    pub const YELLOW: u8 = 170;
    /// A red light's stop line.
    pub const RED: u8 = 255;
    /// The stop sign the ego must still obey.
    pub const STOP: u8 = 255;
}

/// The size of a BEV. The field of view stays [`FIELD_OF_VIEW`], so the resolution follows
/// from the size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct BevConfig {
    /// Side of the square image [px]; at least 16.
    pub size: usize,
}

impl BevConfig {
    /// The paper's (Roach's) BEV: 192 px at 5 px/m.
    pub const PAPER: BevConfig = BevConfig { size: 192 };
    /// The CPU default: 64 px at 5/3 px/m.
    pub const CPU: BevConfig = BevConfig { size: 64 };

    /// A BEV of `size` px; panics below 16 px.
    pub fn new(size: usize) -> Self {
        assert!(size >= 16, "a BEV needs at least 16 px, got {size}");
        Self { size }
    }

    /// Resolution [px/m].
    pub fn px_per_m(&self) -> f32 {
        self.size as f32 / FIELD_OF_VIEW
    }

    /// Distance from the bottom edge to the ego centre [px] (40 at 192 px).
    pub fn bottom_px(&self) -> f32 {
        PAPER_BOTTOM_PX * self.size as f32 / PAPER_SIZE as f32
    }

    /// Pixels in one channel.
    pub fn pixels(&self) -> usize {
        self.size * self.size
    }

    /// Continuous pixel coordinates (column, row; pixel centres at +0.5) of a point `forward`
    /// metres ahead of and `right` metres to the right of the ego.
    pub fn ego_to_pixel(&self, forward: f32, right: f32) -> (f32, f32) {
        let s = self.px_per_m();
        let n = self.size as f32;
        (n / 2.0 + right * s, n - self.bottom_px() - forward * s)
    }

    /// How far ahead of the ego the centre of pixel row `row` lies [m] (negative behind it):
    /// the inverse of [`BevConfig::ego_to_pixel`]'s row.
    pub fn row_forward(&self, row: usize) -> f32 {
        (self.size as f32 - self.bottom_px() - (row as f32 + 0.5)) / self.px_per_m()
    }

    /// The pixel (column, row) that contains the point `forward` / `right` metres from the
    /// ego, if it is inside the view.
    pub fn pixel_of(&self, forward: f32, right: f32) -> Option<(usize, usize)> {
        let (x, y) = self.ego_to_pixel(forward, right);
        let n = self.size as f32;
        (x >= 0.0 && y >= 0.0 && x < n && y < n).then_some((x as usize, y as usize))
    }
}

impl Default for BevConfig {
    /// The CPU default, [`BevConfig::CPU`].
    fn default() -> Self {
        Self::CPU
    }
}

/// A rendered BEV: [`CHANNELS`] × size × size `u8`, channel-major (CHW), row-major inside
/// a channel, row 0 at the top (ahead of the ego).
#[derive(Clone, Debug, PartialEq)]
pub struct Bev {
    config: BevConfig,
    data: Vec<u8>,
    /// The stop-sign box of each history frame in pixel coordinates, kept beside the channels
    /// only so that the RGB picture can tell a stop sign from a red light (both read 255).
    stop_signs: [Option<[glam::Vec2; 4]>; 4],
}

impl Bev {
    /// An all-zero BEV.
    pub fn new(config: BevConfig) -> Self {
        Self {
            config,
            data: vec![0; CHANNELS * config.pixels()],
            stop_signs: [None; 4],
        }
    }

    /// The size this BEV was made for.
    pub fn config(&self) -> BevConfig {
        self.config
    }

    /// Shape (channels, height, width).
    pub fn shape(&self) -> [usize; 3] {
        [CHANNELS, self.config.size, self.config.size]
    }

    /// All pixels, CHW.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// All pixels, CHW, mutable (the renderer writes here).
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// The stop-sign box drawn in history frame `frame` (0 oldest … 3 now), in continuous pixel
    /// coordinates, if any (for pictures: the channels cannot tell it from a red light).
    pub fn stop_sign(&self, frame: usize) -> Option<[glam::Vec2; 4]> {
        self.stop_signs[frame]
    }

    /// Records the stop-sign box of history frame `frame` (the renderer does).
    pub fn set_stop_sign(&mut self, frame: usize, zone: Option<[glam::Vec2; 4]>) {
        self.stop_signs[frame] = zone;
    }

    /// One channel, row-major.
    pub fn channel(&self, c: usize) -> &[u8] {
        let n = self.config.pixels();
        &self.data[c * n..(c + 1) * n]
    }

    /// The value of channel `c` at (`col`, `row`).
    pub fn get(&self, c: usize, col: usize, row: usize) -> u8 {
        self.data[c * self.config.pixels() + row * self.config.size + col]
    }

    /// The value of channel `c` at the pixel of the ego-frame point (`forward`, `right`) [m],
    /// or `None` outside the view.
    pub fn at(&self, c: usize, forward: f32, right: f32) -> Option<u8> {
        self.config
            .pixel_of(forward, right)
            .map(|(col, row)| self.get(c, col, row))
    }

    /// An FNV-1a digest of each channel, to pin renders in tests and find the culprit channel
    /// when one changes.
    pub fn channel_digests(&self) -> [u64; CHANNELS] {
        let mut out = [0u64; CHANNELS];
        for (c, o) in out.iter_mut().enumerate() {
            let mut d = Digest::default();
            d.bytes(self.channel(c));
            *o = d.0;
        }
        out
    }
}

/// What the agent observes after a reset or a step: the BEV and the measurement vector.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// The bird's-eye view.
    pub bev: Bev,
    /// The measurement vector.
    pub measurements: Measurements,
}

/// Everything an environment needs to produce observations: the renderer with its history and
/// the observation buffer it renders into (reused every step).
#[derive(Clone, Debug)]
pub struct Observer {
    renderer: BevRenderer,
    current: Observation,
}

impl Observer {
    /// An observer of `map` producing BEVs of size `config`.
    pub fn new(map: &std::sync::Arc<crate::map::LaneGraph>, config: BevConfig) -> Self {
        Self {
            renderer: BevRenderer::new(map, config),
            current: Observation {
                bev: Bev::new(config),
                measurements: Measurements::default(),
            },
        }
    }

    /// Forgets the history (episode start).
    pub fn reset(&mut self) {
        self.renderer.reset();
    }

    /// The renderer.
    pub fn renderer(&self) -> &BevRenderer {
        &self.renderer
    }

    /// The last observation made.
    pub fn current(&self) -> &Observation {
        &self.current
    }

    /// Pushes a snapshot of the world at time `t` [s] and renders the observation of the ego
    /// at `ego` with world velocity `velocity` [m/s] after physics control `control`, following
    /// `route` past waypoint `route_index`, with the stop sign `stop_sign` still to obey.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        map: &crate::map::LaneGraph,
        t: f32,
        ego: crate::geom::Pose,
        velocity: glam::Vec2,
        control: crate::physics::Control,
        traffic: &crate::traffic::Traffic,
        walkers: &crate::walkers::Walkers,
        route: &crate::map::Route,
        route_index: usize,
        stop_sign: Option<crate::map::StopSignId>,
    ) -> &Observation {
        self.renderer
            .capture(map, t, ego, traffic, walkers, stop_sign);
        self.renderer
            .render(ego, &route.line, route_index, &mut self.current.bev);
        self.current.measurements = Measurements::new(control, ego, velocity);
        &self.current
    }
}
