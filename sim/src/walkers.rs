//! Walkers: people on sidewalks and crossings, and a few who cross where they should not.
//!
//! A walker follows a walk path (sidewalk or crossing) at its own pace, keeps a lateral place
//! inside the path's width, and at a path's end turns onto a linked path chosen from its
//! seeded stream, or turns back where nothing links. A small share of walkers are jaywalkers:
//! now and then, on a sidewalk, they step off and cross the road straight across to the far
//! side (about [`JAYWALK_SPAN`] metres), then resume on the nearest sidewalk. Walkers do not
//! collide with each other (CARLA's do not either); they are kinematic bodies, so vehicles
//! that hit them register collisions.

use glam::Vec2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::geom::Pose;
use crate::map::LaneGraph;
use crate::rng::{stream, Digest, Purpose};
use crate::weather::WeatherEffects;

/// Walker half-extent (a 0.5 m × 0.5 m body) [m].
pub const WALKER_HALF_EXTENT: f32 = 0.25;
/// Share of walkers who jaywalk.
pub const JAYWALKER_SHARE: f32 = 0.1;
/// How far a jaywalker walks across before resuming [m].
pub const JAYWALK_SPAN: f32 = 14.0;

/// What a walker is doing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WalkerMode {
    /// Following walk path `path`, at arc position `s`, in direction `dir` (+1 or −1).
    OnPath {
        /// Walk path index.
        path: u32,
        /// Arc position [m].
        s: f32,
        /// +1 along the path, −1 against it.
        dir: f32,
    },
    /// Crossing the road from `from` to `to`, `progress` metres done.
    Jaywalking {
        /// Start point.
        from: Vec2,
        /// End point.
        to: Vec2,
        /// Distance walked [m].
        progress: f32,
    },
}

/// One walker.
#[derive(Clone, Debug)]
pub struct Walker {
    /// Stable id (also its physics body id).
    pub id: u32,
    /// What it is doing.
    pub mode: WalkerMode,
    /// Lateral offset inside the path [m], positive left.
    pub lateral: f32,
    /// Walking speed [m/s].
    pub speed: f32,
    /// Whether this walker sometimes crosses off crossings.
    pub jaywalker: bool,
    /// Current pose.
    pub pose: Pose,
    rng: ChaCha8Rng,
}

/// All walkers.
#[derive(Clone, Debug, Default)]
pub struct Walkers {
    /// The walkers, in id order.
    pub walkers: Vec<Walker>,
}

impl Walkers {
    /// Spawns `count` walkers on random walk paths.
    pub fn spawn(map: &LaneGraph, count: usize, seed: u64, weather: &WeatherEffects) -> Self {
        let mut out = Walkers::default();
        if map.walk_paths.is_empty() {
            return out;
        }
        let mut spawn_rng = stream(seed, Purpose::WalkerSpawn, 0);
        let sidewalks: Vec<u32> = (0..map.walk_paths.len() as u32)
            .filter(|&p| !map.walk_paths[p as usize].crossing)
            .collect();
        let pool = if sidewalks.is_empty() {
            (0..map.walk_paths.len() as u32).collect()
        } else {
            sidewalks
        };
        for id in 0..count as u32 {
            let path = pool[spawn_rng.random_range(0..pool.len())];
            let wp = &map.walk_paths[path as usize];
            let mut rng = stream(seed, Purpose::Walker, id as u64);
            let s = rng.random_range(0.0..wp.line.length());
            let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let lateral = rng.random_range(-0.3..0.3) * wp.width;
            let speed = rng.random_range(1.0..1.6) * weather.walker_speed_factor;
            let jaywalker = rng.random::<f32>() < JAYWALKER_SHARE;
            let mut w = Walker {
                id,
                mode: WalkerMode::OnPath { path, s, dir },
                lateral,
                speed,
                jaywalker,
                pose: Pose::default(),
                rng,
            };
            w.pose = pose_of(map, &w);
            out.walkers.push(w);
        }
        out
    }

    /// Advances every walker by `dt` [s].
    pub fn step(&mut self, map: &LaneGraph, dt: f32) {
        for w in &mut self.walkers {
            step_walker(map, w, dt);
            w.pose = pose_of(map, w);
        }
    }

    /// Positions of all walkers, in id order.
    pub fn positions(&self) -> Vec<Vec2> {
        self.walkers.iter().map(|w| w.pose.pos).collect()
    }

    /// Feeds the walker state into a digest.
    pub fn digest(&self, d: &mut Digest) {
        for w in &self.walkers {
            d.u64(w.id as u64);
            d.f32(w.pose.pos.x);
            d.f32(w.pose.pos.y);
            d.f32(w.pose.yaw);
        }
    }
}

fn pose_of(map: &LaneGraph, w: &Walker) -> Pose {
    match w.mode {
        WalkerMode::OnPath { path, s, dir } => {
            let line = &map.walk_paths[path as usize].line;
            let base = line.pose_at(s);
            let yaw = if dir > 0.0 {
                base.yaw
            } else {
                base.yaw + std::f32::consts::PI
            };
            Pose::new(base.pos + base.left() * w.lateral, yaw)
        }
        WalkerMode::Jaywalking { from, to, progress } => {
            let d = (to - from).normalize_or_zero();
            Pose::new(from + d * progress, d.y.atan2(d.x))
        }
    }
}

fn step_walker(map: &LaneGraph, w: &mut Walker, dt: f32) {
    let step = w.speed * dt;
    match w.mode {
        WalkerMode::OnPath { path, s, dir } => {
            let wp = &map.walk_paths[path as usize];
            // Jaywalkers sometimes step off a sidewalk: about once a minute on average.
            if w.jaywalker && !wp.crossing && w.rng.random::<f32>() < dt / 60.0 {
                let here = pose_of(map, w);
                let base = wp.line.pose_at(s);
                // Face the road: the side where the nearest lane lies.
                let left = base.left();
                let side = match map.nearest_lane(here.pos, 10.0) {
                    Some(h) => {
                        let lp = map.lane(h.lane).centre.point_at(h.s);
                        if (lp - here.pos).dot(left) >= 0.0 {
                            1.0
                        } else {
                            -1.0
                        }
                    }
                    None => 1.0,
                };
                let to = here.pos + left * side * JAYWALK_SPAN;
                w.mode = WalkerMode::Jaywalking {
                    from: here.pos,
                    to,
                    progress: 0.0,
                };
                return;
            }
            let mut ns = s + dir * step;
            let len = wp.line.length();
            if ns < 0.0 || ns > len {
                let at_end = if ns > len {
                    wp.line.points()[wp.line.points().len() - 1]
                } else {
                    wp.line.points()[0]
                };
                // Only paths with an end at the end reached: a path's links also hold those
                // at its other end, and taking one of them made the walker jump the path's
                // length (through whatever stood there).
                let near_end = |q: &u32| {
                    let l = &map.walk_paths[*q as usize].line;
                    let pts = l.points();
                    pts[0]
                        .distance(at_end)
                        .min(pts[pts.len() - 1].distance(at_end))
                        < 3.0
                };
                let links: Vec<u32> = wp.links.iter().copied().filter(near_end).collect();
                if links.is_empty() {
                    w.mode = WalkerMode::OnPath {
                        path,
                        s: ns.clamp(0.0, len),
                        dir: -dir,
                    };
                    return;
                }
                let next = links[w.rng.random_range(0..links.len())];
                let nl = &map.walk_paths[next as usize].line;
                let p0 = nl.points()[0];
                let p1 = nl.points()[nl.points().len() - 1];
                if p0.distance(at_end) <= p1.distance(at_end) {
                    ns = 0.0;
                    w.mode = WalkerMode::OnPath {
                        path: next,
                        s: ns,
                        dir: 1.0,
                    };
                } else {
                    ns = nl.length();
                    w.mode = WalkerMode::OnPath {
                        path: next,
                        s: ns,
                        dir: -1.0,
                    };
                }
                return;
            }
            w.mode = WalkerMode::OnPath { path, s: ns, dir };
        }
        WalkerMode::Jaywalking { from, to, progress } => {
            let total = from.distance(to);
            let np = progress + step;
            if np >= total {
                // Resume on the nearest walk path.
                let mut best = (f32::INFINITY, 0u32, 0.0f32);
                for (i, p) in map.walk_paths.iter().enumerate() {
                    let pr = p.line.project(to);
                    if pr.distance < best.0 {
                        best = (pr.distance, i as u32, pr.s);
                    }
                }
                w.mode = WalkerMode::OnPath {
                    path: best.1,
                    s: best.2,
                    dir: if w.rng.random_bool(0.5) { 1.0 } else { -1.0 },
                };
            } else {
                w.mode = WalkerMode::Jaywalking {
                    from,
                    to,
                    progress: np,
                };
            }
        }
    }
}
