//! The static layout: the building line as fixed geometry in the physics world.
//!
//! # Why
//!
//! CARLA leaderboard 1.0 scores a layout collision from its collision sensor only
//! (`CollisionTest` in scenario_runner's `atomic_criteria.py`, leaderboard-1.0 branch): a
//! contact whose other actor's type is `static.*` or `traffic.*`, explicitly *not*
//! `static.sidewalk`. Kerbs, lane lines and the sidewalk itself are never collisions; leaving
//! the lanes is scored by `OutsideRouteLanesTest` alone. What the sensor does hit in CARLA's
//! towns is the built environment beyond the sidewalk: walls, fences, poles, buildings.
//!
//! Our maps have no buildings, so the layout is their boundary: the **building line**, the
//! outer edge of the sidewalk. Everything within [`SIDEWALK_REACH`] of the drivable area
//! (lane strips and junction polygons) or on a walk path's strip is open ground; the building
//! line is the boundary of that union. For the embedded towns this is exactly the outer edge
//! of their sidewalks (1.5 m gap + half of 2 m, `map::spec`); where a source has no
//! sidewalks (many SUMO networks) it is the road edge plus the same derived sidewalk width
//! (`LaneGraph::build` puts its derived walk paths there too); where a SUMO sidewalk is wider
//! than that, its own outer edge.
//!
//! # How
//!
//! The union is sampled as a distance field on a 0.25 m grid ([`field`], coarser only for
//! very large maps) and its zero contour traced by marching squares into closed loops
//! ([`contour`]), simplified to 5 cm. That gives one rule for every map source, with corners
//! rounded by the dilation instead of gaps where two roads' edges meet. The loops become
//! `parry2d` polylines ([`BuildingLine::shapes`], one per loop, through rapier's re-export so
//! there is one copy of parry), which the physics world holds as the colliders of one fixed
//! body that only the ego hits:
//! a layout contact is a rapier contact event like a vehicle or walker contact, the ego is
//! stopped by the wall as CARLA's would be, and the monitor scores it as LB1 does.

mod contour;
mod field;

use std::fmt;
use std::sync::Arc;

use glam::Vec2;
use rapier2d::parry::query::{Ray, RayCast};
use rapier2d::parry::shape::{Polyline, SharedShape};

use crate::map::spec::{SIDEWALK_GAP, SIDEWALK_WIDTH};
use crate::map::LaneGraph;

/// How far the open ground reaches beyond the drivable area [m]: a sidewalk's gap plus its
/// width (the embedded towns' sidewalks and the derived ones end there).
pub const SIDEWALK_REACH: f32 = SIDEWALK_GAP + SIDEWALK_WIDTH / 2.0;

/// Node spacing of the sampled field [m].
const FIELD_STEP: f32 = 0.25;
/// How far a simplified loop may stray from the traced contour [m].
const SIMPLIFY_TOLERANCE: f32 = 0.05;

/// The building line of a map: closed loops around the open ground, and their parry shape.
#[derive(Clone)]
pub struct BuildingLine {
    loops: Vec<Vec<Vec2>>,
    /// The loops as concrete polylines (a `SharedShape` holds a `dyn Shape`, which would
    /// make every `LaneGraph` lose `RefUnwindSafe`).
    pieces: Vec<Arc<Polyline>>,
}

impl fmt::Debug for BuildingLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("BuildingLine")
            .field("loops", &self.loops.len())
            .field("points", &self.loops.iter().map(Vec::len).sum::<usize>())
            .finish()
    }
}

impl BuildingLine {
    /// Traces the building line of `map` (tens of milliseconds for a town; the lane graph
    /// keeps it, see [`LaneGraph::building_line`]).
    pub fn of(map: &LaneGraph) -> Self {
        let max_width = map.lanes.iter().map(|l| l.width).fold(0.0, f32::max);
        let mut lo = map.bounds.0;
        let mut hi = map.bounds.1;
        let mut grow = |p: Vec2| {
            lo = lo.min(p);
            hi = hi.max(p);
        };
        for j in &map.junctions {
            j.polygon.iter().for_each(|p| grow(*p));
        }
        for w in &map.walk_paths {
            w.line.points().iter().for_each(|p| grow(*p));
        }
        let walk_width = map.walk_paths.iter().map(|w| w.width).fold(0.0, f32::max);
        let pad = Vec2::splat((max_width / 2.0 + SIDEWALK_REACH).max(walk_width / 2.0) + 1.0);
        let far = 1.0e3;
        let mut f = field::Field::new(lo - pad, hi + pad, FIELD_STEP, far);
        for l in &map.lanes {
            let r = l.width / 2.0 + SIDEWALK_REACH;
            for w in l.centre.points().windows(2) {
                f.capsule(w[0], w[1], r);
            }
        }
        for j in &map.junctions {
            f.polygon(&j.polygon, SIDEWALK_REACH);
        }
        for w in &map.walk_paths {
            for s in w.line.points().windows(2) {
                f.capsule(s[0], s[1], w.width / 2.0);
            }
        }
        Self::from_loops(contour::zero_contour(&f, SIMPLIFY_TOLERANCE))
    }

    /// A building line made of the given closed loops (each ending on its first point).
    pub fn from_loops(loops: Vec<Vec<Vec2>>) -> Self {
        let pieces = loops
            .iter()
            .filter(|l| l.len() >= 2)
            .map(|l| Arc::new(Polyline::new(l.clone(), None)))
            .collect();
        Self { loops, pieces }
    }

    /// The closed loops, each ending on its first point.
    pub fn loops(&self) -> &[Vec<Vec2>] {
        &self.loops
    }

    /// The loops as parry polylines in world coordinates, one per loop (shared, not copied).
    /// One per loop, not shorter pieces: pieces of 16 segments cost about 10 % more CPU a
    /// step in `perf sim` than one polyline, whose own BVH already finds the wall near the
    /// ego.
    pub fn shapes(&self) -> impl Iterator<Item = SharedShape> + '_ {
        self.pieces.iter().map(|p| {
            let p: Arc<Polyline> = p.clone();
            SharedShape(p)
        })
    }

    /// The distance from `origin` along the unit vector `dir` to the first point of the
    /// building line within `max` [m] (a parry ray cast).
    pub fn cast(&self, origin: Vec2, dir: Vec2, max: f32) -> Option<f32> {
        let ray = Ray::new(origin, dir);
        self.pieces
            .iter()
            .filter_map(|p| p.cast_local_ray(&ray, max, false))
            .min_by(f32::total_cmp)
    }
}
