//! The lane graph: the one map representation every other part of the simulator reads.
//!
//! Two front ends fill a [`MapParts`]: the town-spec builder ([`spec`], our own TOML format
//! for the embedded towns) and the SUMO importer ([`sumo`], CARLA's towns and any network that
//! netconvert makes). [`LaneGraph::build`] then validates the parts, derives what both front
//! ends would otherwise repeat (predecessors, stop lines, junction conflicts, walker links) and
//! builds the spatial index. Everything is stored in `Vec`s indexed by small integer ids, so
//! iteration order is fixed and the simulation stays deterministic.

pub mod index;
pub mod route;
pub mod signals;
pub mod spec;
pub mod sumo;
pub mod town;

use std::sync::{Arc, OnceLock};

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::geom::{point_in_polygon, segments_intersect, Polyline};
use crate::layout::BuildingLine;
pub use index::{LaneHit, SpatialIndex};
pub use route::{Route, RouteError, RouteStep};
pub use signals::LightState;
pub use spec::{build_town, SpecError};
pub use town::{load_embedded, RouteSpec, Town, TownError, EMBEDDED_TOWNS};

/// The largest coordinate a map may have on either axis [m]: 100 km from the origin, where an
/// `f32` still resolves 8 mm. Beyond it positions lose the precision the physics needs, and
/// everything sized by the map's extent (the spatial index, lane samples) grows without bound.
pub const MAX_COORDINATE: f32 = 1.0e5;

/// The highest speed limit a lane may have [m/s] (360 km/h).
pub const MAX_SPEED_LIMIT: f32 = 100.0;

/// Index of a lane in [`LaneGraph::lanes`].
pub type LaneId = u32;
/// Index of a junction in [`LaneGraph::junctions`].
pub type JunctionId = u32;
/// Index of a traffic-light group in [`LaneGraph::light_groups`].
pub type LightGroupId = u32;
/// Index of a stop sign in [`LaneGraph::stop_signs`].
pub type StopSignId = u32;

/// The painted boundary on one side of a lane, as the BEV draws it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoundaryKind {
    /// A solid line: no lane change across it (also road edges).
    Solid,
    /// A broken (dashed) white line: lane change allowed.
    Broken,
    /// No marking (junction interiors).
    None,
}

/// A signal that controls a junction connector lane: link `link` of light group `group`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SignalLink {
    /// The light group.
    pub group: LightGroupId,
    /// The link index inside the group's phase states.
    pub link: usize,
}

/// One driving lane: a centre line driven from its first point to its last.
#[derive(Clone, Debug)]
pub struct Lane {
    /// The lane's name in its source (spec road and lane, or SUMO lane id).
    pub name: String,
    /// Centre line in the direction of travel.
    pub centre: Polyline,
    /// Width [m].
    pub width: f32,
    /// Marking on the left edge.
    pub left_boundary: BoundaryKind,
    /// Marking on the right edge.
    pub right_boundary: BoundaryKind,
    /// Speed limit [m/s].
    pub speed_limit: f32,
    /// Lanes that continue this one.
    pub successors: Vec<LaneId>,
    /// Lanes this one continues (derived by [`LaneGraph::build`]).
    pub predecessors: Vec<LaneId>,
    /// The adjacent same-direction lane on the left, if a lane change there is allowed.
    pub left_neighbour: Option<LaneId>,
    /// The adjacent same-direction lane on the right, if a lane change there is allowed.
    pub right_neighbour: Option<LaneId>,
    /// The junction this lane is a connector of, if any.
    pub junction: Option<JunctionId>,
    /// For junction connectors under a traffic light: the controlling signal.
    pub signal: Option<SignalLink>,
    /// For junction connectors: whether traffic on it must yield to conflicting connectors
    /// without this flag (minor road, roundabout entry).
    pub yields: bool,
    /// For lanes that end at a stop sign: the sign.
    pub stop_sign: Option<StopSignId>,
    /// Junction connectors whose paths cross or merge with this one (derived).
    pub conflicts: Vec<LaneId>,
}

impl Lane {
    /// Length of the centre line [m].
    pub fn length(&self) -> f32 {
        self.centre.length()
    }
}

/// How a junction is controlled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JunctionControl {
    /// A major road through a minor road: the minor road yields.
    Priority,
    /// Traffic lights.
    TrafficLight,
    /// Stop signs on the minor approaches.
    Stop,
    /// All-way stop.
    AllWayStop,
    /// A roundabout: entries yield to the circulating lanes.
    Roundabout,
}

/// A junction: the area where connector lanes join incoming to outgoing lanes.
#[derive(Clone, Debug)]
pub struct Junction {
    /// The junction's name in its source.
    pub name: String,
    /// Outline polygon (drivable).
    pub polygon: Vec<Vec2>,
    /// Connector lanes inside it.
    pub connectors: Vec<LaneId>,
    /// Control type.
    pub control: JunctionControl,
}

/// One phase of a traffic-light programme.
#[derive(Clone, Debug, PartialEq)]
pub struct Phase {
    /// Duration [s].
    pub duration: f32,
    /// One state per link index.
    pub states: Vec<LightState>,
}

/// A traffic-light group: a fixed-time programme shared by the links of one junction.
#[derive(Clone, Debug)]
pub struct LightGroup {
    /// Name in the source.
    pub name: String,
    /// The phases, cycled in order.
    pub phases: Vec<Phase>,
    /// Programme offset [s]: the state at time t is the programme's state at t + offset.
    pub offset: f32,
}

/// Where a lane meets a traffic light: derived from the signalled connectors.
#[derive(Clone, Debug)]
pub struct StopLine {
    /// The incoming lane that ends at this line.
    pub lane: LaneId,
    /// The signal (the first connector's, when several connectors share a lane and link).
    pub signal: SignalLink,
    /// The connectors leaving `lane` that this line controls.
    pub connectors: Vec<LaneId>,
    /// The line's ends: across the lane at its end, ±0.4 lane width (as Roach draws it).
    pub a: Vec2,
    /// Second end.
    pub b: Vec2,
}

/// A stop sign at the end of an approach lane.
#[derive(Clone, Debug)]
pub struct StopSign {
    /// The lane whose end the sign controls.
    pub lane: LaneId,
    /// The trigger zone (a rectangle over the last metres of the lane), counter-clockwise.
    pub zone: [Vec2; 4],
}

/// A sidewalk or crossing path walkers follow.
#[derive(Clone, Debug)]
pub struct WalkPath {
    /// Centre line.
    pub line: Polyline,
    /// Width [m].
    pub width: f32,
    /// Whether this path crosses a road (a crossing or a road-edge fallback link).
    pub crossing: bool,
    /// Paths with an end within 3 m of one of this path's ends (derived).
    pub links: Vec<u32>,
}

/// What a front end hands to [`LaneGraph::build`].
#[derive(Clone, Debug, Default)]
pub struct MapParts {
    /// Town name.
    pub name: String,
    /// Lanes; `predecessors` and `conflicts` are filled by the build.
    pub lanes: Vec<Lane>,
    /// Junctions.
    pub junctions: Vec<Junction>,
    /// Light groups.
    pub light_groups: Vec<LightGroup>,
    /// Stop signs.
    pub stop_signs: Vec<StopSign>,
    /// Sidewalks and crossings; empty to let the build derive road-edge paths.
    pub walk_paths: Vec<WalkPath>,
}

/// A map fault found while building the lane graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MapError {
    /// A reference to a lane, junction, group or sign that does not exist.
    #[error("{what} refers to {kind} {id}, but the map has only {count}")]
    BadReference {
        /// The referring item.
        what: String,
        /// The kind of thing referred to.
        kind: &'static str,
        /// The id.
        id: u32,
        /// How many there are.
        count: usize,
    },
    /// A value out of its valid range.
    #[error("{what}: {problem}")]
    Invalid {
        /// The item.
        what: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A map with nothing to drive on.
    #[error("map '{0}' has no lanes")]
    Empty(String),
}

/// The lane graph with its derived data and spatial index.
#[derive(Clone, Debug)]
pub struct LaneGraph {
    /// Town name.
    pub name: String,
    /// All driving lanes.
    pub lanes: Vec<Lane>,
    /// All junctions.
    pub junctions: Vec<Junction>,
    /// All traffic-light groups.
    pub light_groups: Vec<LightGroup>,
    /// Stop lines (derived from signalled connectors).
    pub stop_lines: Vec<StopLine>,
    /// Stop signs.
    pub stop_signs: Vec<StopSign>,
    /// Sidewalks and crossings for walkers.
    pub walk_paths: Vec<WalkPath>,
    /// Spatial index over lane segments.
    pub index: SpatialIndex,
    /// Bounding box of all lanes: (min, max) [m].
    pub bounds: (Vec2, Vec2),
    /// The building line, traced on first use (see [`LaneGraph::building_line`]).
    building_line: OnceLock<Arc<BuildingLine>>,
}

/// Width of a sidewalk derived from road edges when the source has none [m].
const EDGE_WALK_WIDTH: f32 = spec::SIDEWALK_WIDTH;
/// Distance beyond the outer lane edge at which derived sidewalks run [m].
const EDGE_WALK_GAP: f32 = spec::SIDEWALK_GAP;

impl LaneGraph {
    /// Validates the parts and derives predecessors, stop lines, junction conflicts, walker
    /// links and the spatial index.
    pub fn build(parts: MapParts) -> Result<Self, MapError> {
        let MapParts {
            name,
            mut lanes,
            junctions,
            light_groups,
            stop_signs,
            mut walk_paths,
        } = parts;
        if lanes.is_empty() {
            return Err(MapError::Empty(name));
        }
        validate(&lanes, &junctions, &light_groups, &stop_signs, &walk_paths)?;
        let n = lanes.len();
        for l in lanes.iter_mut() {
            l.predecessors.clear();
            l.conflicts.clear();
            l.successors.sort_unstable();
            l.successors.dedup();
        }
        for i in 0..n {
            for k in 0..lanes[i].successors.len() {
                let s = lanes[i].successors[k] as usize;
                lanes[s].predecessors.push(i as LaneId);
            }
        }
        derive_conflicts(&mut lanes, &junctions);
        let stop_lines = derive_stop_lines(&lanes);
        if walk_paths.is_empty() {
            walk_paths = derive_edge_walks(&lanes);
        }
        link_walk_paths(&mut walk_paths);
        let index = SpatialIndex::new(&lanes);
        let mut lo = Vec2::splat(f32::INFINITY);
        let mut hi = Vec2::splat(f32::NEG_INFINITY);
        for l in &lanes {
            for p in l.centre.points() {
                lo = lo.min(*p);
                hi = hi.max(*p);
            }
        }
        Ok(Self {
            name,
            lanes,
            junctions,
            light_groups,
            stop_lines,
            stop_signs,
            walk_paths,
            index,
            bounds: (lo, hi),
            building_line: OnceLock::new(),
        })
    }

    /// The lane with id `id`.
    pub fn lane(&self, id: LaneId) -> &Lane {
        &self.lanes[id as usize]
    }

    /// The nearest lane to `p` within `max_dist` [m] (see [`SpatialIndex::nearest`]).
    pub fn nearest_lane(&self, p: Vec2, max_dist: f32) -> Option<LaneHit> {
        self.index.nearest(&self.lanes, p, max_dist, None)
    }

    /// The nearest lane to `p` whose direction at the closest point is within `max_angle` [rad]
    /// of `yaw`.
    pub fn nearest_lane_aligned(
        &self,
        p: Vec2,
        yaw: f32,
        max_angle: f32,
        max_dist: f32,
    ) -> Option<LaneHit> {
        self.index
            .nearest(&self.lanes, p, max_dist, Some((yaw, max_angle)))
    }

    /// Lanes with some part within `radius` [m] of `p`, each with its closest hit, sorted by id.
    pub fn lanes_within(&self, p: Vec2, radius: f32) -> Vec<LaneHit> {
        self.index.within(&self.lanes, p, radius)
    }

    /// Whether `p` lies on the drivable area: inside some lane's strip (centre ± width / 2)
    /// or inside a junction polygon.
    pub fn is_drivable(&self, p: Vec2) -> bool {
        if self.index.on_lane_strip(&self.lanes, p) {
            return true;
        }
        self.junctions
            .iter()
            .any(|j| point_in_polygon(p, &j.polygon))
    }

    /// The static layout's building line ([`crate::layout`]), traced on the first call and
    /// kept (clones share it). A graph whose public fields are edited after that keeps the
    /// line of the graph as it was.
    pub fn building_line(&self) -> &BuildingLine {
        self.building_line
            .get_or_init(|| Arc::new(BuildingLine::of(self)))
    }

    /// Total length of all lanes outside junctions [m].
    pub fn total_lane_length(&self) -> f32 {
        self.lanes
            .iter()
            .filter(|l| l.junction.is_none())
            .map(|l| l.length())
            .sum()
    }

    /// The state of a signal at simulation time `t` [s].
    pub fn signal_state(&self, link: SignalLink, t: f32) -> LightState {
        self.light_groups[link.group as usize].state(link.link, t)
    }
}

fn bad_ref(what: String, kind: &'static str, id: u32, count: usize) -> MapError {
    MapError::BadReference {
        what,
        kind,
        id,
        count,
    }
}

fn validate(
    lanes: &[Lane],
    junctions: &[Junction],
    groups: &[LightGroup],
    signs: &[StopSign],
    walks: &[WalkPath],
) -> Result<(), MapError> {
    let n = lanes.len();
    for l in lanes {
        let what = || format!("lane '{}'", l.name);
        if let Some(p) = first_out_of_range(l.centre.points()) {
            return Err(MapError::Invalid {
                what: what(),
                problem: out_of_range(p),
            });
        }
        if !(l.width.is_finite() && l.width > 0.5 && l.width < 20.0) {
            return Err(MapError::Invalid {
                what: what(),
                problem: format!("width {} m is outside (0.5, 20)", l.width),
            });
        }
        if !(l.speed_limit.is_finite() && l.speed_limit > 0.0) {
            return Err(MapError::Invalid {
                what: what(),
                problem: format!("speed limit {} m/s is not positive", l.speed_limit),
            });
        }
        if l.speed_limit > MAX_SPEED_LIMIT {
            return Err(MapError::Invalid {
                what: what(),
                problem: format!(
                    "speed limit {} m/s is above {MAX_SPEED_LIMIT} m/s",
                    l.speed_limit
                ),
            });
        }
        for &s in &l.successors {
            if s as usize >= n {
                return Err(bad_ref(what(), "lane", s, n));
            }
        }
        for nb in [l.left_neighbour, l.right_neighbour].into_iter().flatten() {
            if nb as usize >= n {
                return Err(bad_ref(what(), "lane", nb, n));
            }
        }
        if let Some(j) = l.junction {
            if j as usize >= junctions.len() {
                return Err(bad_ref(what(), "junction", j, junctions.len()));
            }
        }
        if let Some(sig) = l.signal {
            let g = groups
                .get(sig.group as usize)
                .ok_or_else(|| bad_ref(what(), "light group", sig.group, groups.len()))?;
            if g.phases.iter().any(|p| p.states.len() <= sig.link) {
                return Err(MapError::Invalid {
                    what: what(),
                    problem: format!(
                        "signal link {} is past the states of light group '{}'",
                        sig.link, g.name
                    ),
                });
            }
        }
        if let Some(s) = l.stop_sign {
            if s as usize >= signs.len() {
                return Err(bad_ref(what(), "stop sign", s, signs.len()));
            }
        }
    }
    for j in junctions {
        if let Some(p) = first_out_of_range(&j.polygon) {
            return Err(MapError::Invalid {
                what: format!("junction '{}'", j.name),
                problem: format!("polygon: {}", out_of_range(p)),
            });
        }
        for &c in &j.connectors {
            if c as usize >= n {
                return Err(bad_ref(format!("junction '{}'", j.name), "lane", c, n));
            }
        }
    }
    for g in groups {
        let what = || format!("light group '{}'", g.name);
        if g.phases.is_empty() {
            return Err(MapError::Invalid {
                what: what(),
                problem: "has no phases".into(),
            });
        }
        if g.phases
            .iter()
            .any(|p| !(p.duration.is_finite() && p.duration > 0.0))
        {
            return Err(MapError::Invalid {
                what: what(),
                problem: "has a phase whose duration is not positive".into(),
            });
        }
        if !(g.offset.is_finite() && g.cycle().is_finite()) {
            return Err(MapError::Invalid {
                what: what(),
                problem: format!(
                    "offset {} s or cycle {} s is not finite",
                    g.offset,
                    g.cycle()
                ),
            });
        }
    }
    for (i, s) in signs.iter().enumerate() {
        if s.lane as usize >= n {
            return Err(bad_ref(format!("stop sign {i}"), "lane", s.lane, n));
        }
        if let Some(p) = first_out_of_range(&s.zone) {
            return Err(MapError::Invalid {
                what: format!("stop sign {i}"),
                problem: format!("zone: {}", out_of_range(p)),
            });
        }
    }
    for (i, w) in walks.iter().enumerate() {
        let what = || format!("walk path {i}");
        if let Some(p) = first_out_of_range(w.line.points()) {
            return Err(MapError::Invalid {
                what: what(),
                problem: out_of_range(p),
            });
        }
        if !(w.width.is_finite() && w.width > 0.0 && w.width < 20.0) {
            return Err(MapError::Invalid {
                what: what(),
                problem: format!("width {} m is outside (0, 20)", w.width),
            });
        }
    }
    Ok(())
}

/// The first point that is not finite or lies beyond [`MAX_COORDINATE`] on an axis.
fn first_out_of_range(points: &[Vec2]) -> Option<Vec2> {
    points
        .iter()
        .copied()
        .find(|p| !(p.is_finite() && p.abs().max_element() <= MAX_COORDINATE))
}

fn out_of_range(p: Vec2) -> String {
    format!(
        "point ({}, {}) is not within ±{MAX_COORDINATE} m of the origin",
        p.x, p.y
    )
}

/// Two connectors of one junction conflict when their centre lines cross or they merge into
/// the same lane. Connectors that leave the same lane and diverge do not conflict.
fn derive_conflicts(lanes: &mut [Lane], junctions: &[Junction]) {
    for j in junctions {
        let c = &j.connectors;
        for a in 0..c.len() {
            for b in (a + 1)..c.len() {
                let (la, lb) = (&lanes[c[a] as usize], &lanes[c[b] as usize]);
                let same_start = la.predecessors.iter().any(|p| lb.predecessors.contains(p));
                if same_start {
                    continue;
                }
                let merge = la.successors.iter().any(|s| lb.successors.contains(s));
                if merge || polylines_cross(&la.centre, &lb.centre) {
                    let (ia, ib) = (c[a], c[b]);
                    lanes[ia as usize].conflicts.push(ib);
                    lanes[ib as usize].conflicts.push(ia);
                }
            }
        }
    }
    for l in lanes.iter_mut() {
        l.conflicts.sort_unstable();
        l.conflicts.dedup();
    }
}

fn polylines_cross(a: &Polyline, b: &Polyline) -> bool {
    let (pa, pb) = (a.points(), b.points());
    for wa in pa.windows(2) {
        for wb in pb.windows(2) {
            if segments_intersect(wa[0], wa[1], wb[0], wb[1]) {
                return true;
            }
        }
    }
    false
}

/// One stop line per (incoming lane, signal): across the incoming lane's end.
fn derive_stop_lines(lanes: &[Lane]) -> Vec<StopLine> {
    let mut lines: Vec<StopLine> = Vec::new();
    for (ci, c) in lanes.iter().enumerate() {
        let Some(sig) = c.signal else { continue };
        for &p in &c.predecessors {
            if let Some(existing) = lines.iter_mut().find(|l| l.lane == p && l.signal == sig) {
                existing.connectors.push(ci as LaneId);
                continue;
            }
            let lane = &lanes[p as usize];
            let end = lane.centre.pose_at(lane.length());
            let half = 0.4 * lane.width;
            lines.push(StopLine {
                lane: p,
                signal: sig,
                connectors: vec![ci as LaneId],
                a: end.pos + end.left() * half,
                b: end.pos - end.left() * half,
            });
        }
    }
    lines
}

/// Sidewalks along the outer edge of every lane that has no right neighbour, outside junctions,
/// for sources without sidewalks (SUMO networks converted from OpenDRIVE often have none).
fn derive_edge_walks(lanes: &[Lane]) -> Vec<WalkPath> {
    lanes
        .iter()
        .filter(|l| l.junction.is_none() && l.right_neighbour.is_none() && l.length() > 5.0)
        .filter_map(|l| {
            let line = l.centre.offset(-(l.width / 2.0 + EDGE_WALK_GAP))?;
            Some(WalkPath {
                line,
                width: EDGE_WALK_WIDTH,
                crossing: false,
                links: Vec::new(),
            })
        })
        .collect()
}

/// Links paths whose end points lie within 3 m of each other.
fn link_walk_paths(paths: &mut [WalkPath]) {
    const LINK_DIST: f32 = 3.0;
    let ends: Vec<[Vec2; 2]> = paths
        .iter()
        .map(|p| {
            [
                p.line.points()[0],
                *p.line.points().last().unwrap_or(&Vec2::ZERO),
            ]
        })
        .collect();
    for i in 0..paths.len() {
        let mut links = Vec::new();
        for (j, e) in ends.iter().enumerate() {
            if i != j
                && ends[i]
                    .iter()
                    .any(|a| e.iter().any(|b| a.distance(*b) < LINK_DIST))
            {
                links.push(j as u32);
            }
        }
        paths[i].links = links;
    }
}
