//! Drawing one BEV frame: the static layers sampled from the town raster, the route, and the
//! four history frames of actors and lights re-projected into the current ego frame.
//!
//! Everything dynamic goes through [`crate::raster`]'s scan-line filler in pixel coordinates.
//! Shapes are culled against the view's bounding circle before any transform, and the
//! renderer keeps its scratch buffers and the history ring between frames, so rendering
//! allocates nothing once warm.

use std::sync::Arc;

use glam::Vec2;

use crate::geom::{box_corners, Polyline, Pose};
use crate::map::{LaneGraph, StopSignId};
use crate::raster::{fill_polygon, fill_polyline_butt, thick_segment};
use crate::traffic::Traffic;
use crate::walkers::Walkers;

use super::history::{ActorBox, History, Snapshot, HISTORY_INDICES};
use super::{channel, value, Bev, BevConfig, StaticLayers};

/// Length of route drawn ahead of the ego [m] (Roach: 80 waypoints at 1 m).
pub const ROUTE_AHEAD: f32 = 80.0;
/// Thickness of the route polyline [m] (Roach: 16 px at 5 px/m).
pub const ROUTE_THICKNESS: f32 = 3.2;
/// Thickness of a stop line [m] (Roach: 6 px at 5 px/m).
pub const STOP_LINE_THICKNESS: f32 = 1.2;

/// The part of `route` ahead of the ego: from the ego's projection on the route (searched
/// around waypoint `route_index`, the furthest passed one) for `length` metres, appended to
/// `out` (cleared first).
pub fn route_ahead(
    route: &Polyline,
    route_index: usize,
    ego: Vec2,
    length: f32,
    out: &mut Vec<Vec2>,
) {
    out.clear();
    let pts = route.points();
    let segs = route.segment_count();
    let lo = route_index.saturating_sub(1).min(segs - 1);
    let hi = (route_index + 3).min(segs);
    let mut best = route.project_on_segment(ego, lo);
    let mut best_seg = lo;
    for i in lo + 1..hi {
        let p = route.project_on_segment(ego, i);
        if p.distance < best.distance {
            best = p;
            best_seg = i;
        }
    }
    let end = (best.s + length).min(route.length());
    let start = route.point_at(best.s);
    out.push(start);
    let mut s = best.s;
    let mut prev = start;
    for &p in &pts[best_seg + 1..] {
        let seg = prev.distance(p);
        if s + seg >= end {
            break;
        }
        s += seg;
        out.push(p);
        prev = p;
    }
    let last = route.point_at(end);
    if last.distance(prev) > 1e-3 {
        out.push(last);
    }
}

/// Renders BEVs of one size for one town, keeping the history ring of an episode.
#[derive(Clone, Debug)]
pub struct BevRenderer {
    config: BevConfig,
    statics: Arc<StaticLayers>,
    history: History,
    route_pts: Vec<Vec2>,
    poly: Vec<Vec2>,
}

/// The ego-frame pixel transform of one frame.
#[derive(Clone, Copy)]
struct View {
    pos: Vec2,
    fwd: Vec2,
    right: Vec2,
    cx: f32,
    cy: f32,
    s: f32,
    /// World centre and radius of the view's bounding circle [m].
    centre: Vec2,
    radius: f32,
}

impl View {
    fn new(cfg: BevConfig, ego: Pose) -> Self {
        let n = cfg.size as f32;
        let s = cfg.px_per_m();
        let fwd = ego.forward();
        let ahead = (n - 2.0 * cfg.bottom_px()) / (2.0 * s);
        Self {
            pos: ego.pos,
            fwd,
            right: Vec2::new(fwd.y, -fwd.x),
            cx: n / 2.0,
            cy: n - cfg.bottom_px(),
            s,
            centre: ego.pos + fwd * ahead,
            radius: n / s * std::f32::consts::FRAC_1_SQRT_2,
        }
    }
    fn px(&self, p: Vec2) -> Vec2 {
        let d = p - self.pos;
        Vec2::new(
            self.cx + self.s * d.dot(self.right),
            self.cy - self.s * d.dot(self.fwd),
        )
    }
    fn visible(&self, p: Vec2, extent: f32) -> bool {
        let r = self.radius + extent;
        p.distance_squared(self.centre) <= r * r
    }
}

fn fill(ch: &mut [u8], n: usize, poly: &[Vec2], v: u8) {
    fill_polygon(poly, n, n, |r, c0, c1| ch[r * n + c0..r * n + c1].fill(v));
}

fn draw_boxes(ch: &mut [u8], n: usize, view: &View, boxes: &[ActorBox]) {
    for b in boxes {
        let extent = b.half_length.hypot(b.half_width);
        if !view.visible(b.pose.pos, extent) {
            continue;
        }
        let c = box_corners(&b.pose, b.half_length, b.half_width).map(|p| view.px(p));
        fill(ch, n, &c, value::ON);
    }
}

/// Draws the stop lines and the stop sign; returns the stop sign's pixel polygon.
fn draw_lights(ch: &mut [u8], n: usize, view: &View, snap: &Snapshot) -> Option<[Vec2; 4]> {
    let t = STOP_LINE_THICKNESS * view.s;
    for m in &snap.lights {
        let mid = (m.a + m.b) / 2.0;
        if !view.visible(mid, m.a.distance(mid) + STOP_LINE_THICKNESS) {
            continue;
        }
        fill(
            ch,
            n,
            &thick_segment(view.px(m.a), view.px(m.b), t),
            m.value,
        );
    }
    let zone = snap.stop_sign.map(|z| z.map(|p| view.px(p)));
    if let Some(z) = &zone {
        fill(ch, n, z, value::STOP);
    }
    zone
}

impl BevRenderer {
    /// A renderer for `map` at `config`, sharing the town raster with every other renderer of
    /// the same map `Arc` and size (built on first use).
    pub fn new(map: &Arc<LaneGraph>, config: BevConfig) -> Self {
        Self::with_static(StaticLayers::shared(map, config))
    }

    /// A renderer on an already built town raster.
    pub fn with_static(statics: Arc<StaticLayers>) -> Self {
        Self {
            config: statics.config(),
            statics,
            history: History::default(),
            route_pts: Vec::new(),
            poly: Vec::new(),
        }
    }

    /// The BEV size.
    pub fn config(&self) -> BevConfig {
        self.config
    }

    /// The town raster.
    pub fn static_layers(&self) -> &Arc<StaticLayers> {
        &self.statics
    }

    /// The history ring.
    pub fn history(&self) -> &History {
        &self.history
    }

    /// Forgets the history (episode start).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Pushes an empty snapshot for the caller to fill (see [`Snapshot`]'s `add_*` methods).
    pub fn push(&mut self) -> &mut Snapshot {
        self.history.push()
    }

    /// Pushes a snapshot of the simulator state at time `t` [s] (see [`Snapshot::capture`]).
    pub fn capture(
        &mut self,
        map: &LaneGraph,
        t: f32,
        ego: Pose,
        traffic: &Traffic,
        walkers: &Walkers,
        stop_sign: Option<StopSignId>,
    ) {
        self.history
            .push()
            .capture(map, t, ego, traffic, walkers, stop_sign);
    }

    /// Renders the frame for an ego at `ego` following `route` (`route_index` being the
    /// furthest passed waypoint) from the history pushed so far, into `out`. With an empty
    /// history the actor and light channels stay empty.
    pub fn render(&mut self, ego: Pose, route: &Polyline, route_index: usize, out: &mut Bev) {
        route_ahead(
            route,
            route_index,
            ego.pos,
            ROUTE_AHEAD,
            &mut self.route_pts,
        );
        let pts = std::mem::take(&mut self.route_pts);
        self.render_with_route(ego, &pts, out);
        self.route_pts = pts;
    }

    /// Renders like [`BevRenderer::render`] with the route given as the world points still
    /// ahead (drawn as they are, first point at the ego).
    pub fn render_with_route(&mut self, ego: Pose, route_ahead: &[Vec2], out: &mut Bev) {
        let cfg = self.config;
        assert_eq!(out.config(), cfg, "BEV buffer of another size");
        let n = cfg.size;
        let np = cfg.pixels();
        self.statics.sample(ego, out);
        let data = out.data_mut();
        data[channel::ROUTE * np..(channel::ROUTE + 1) * np].fill(0);
        data[channel::VEHICLES * np..].fill(0);
        let view = View::new(cfg, ego);

        self.poly.clear();
        self.poly.extend(route_ahead.iter().map(|&p| view.px(p)));
        let route_ch = &mut data[channel::ROUTE * np..(channel::ROUTE + 1) * np];
        fill_polyline_butt(&self.poly, ROUTE_THICKNESS * view.s, n, n, |r, c0, c1| {
            route_ch[r * n + c0..r * n + c1].fill(value::ON)
        });

        let mut stops = [None; 4];
        for (k, &pos) in HISTORY_INDICES.iter().enumerate() {
            let Some(snap) = self.history.at(pos) else {
                break;
            };
            let (v, w, l) = (
                channel::VEHICLES + k,
                channel::WALKERS + k,
                channel::LIGHTS + k,
            );
            draw_boxes(&mut data[v * np..(v + 1) * np], n, &view, &snap.vehicles);
            draw_boxes(&mut data[w * np..(w + 1) * np], n, &view, &snap.walkers);
            stops[k] = draw_lights(&mut data[l * np..(l + 1) * np], n, &view, snap);
        }
        for (k, z) in stops.into_iter().enumerate() {
            out.set_stop_sign(k, z);
        }
    }
}
