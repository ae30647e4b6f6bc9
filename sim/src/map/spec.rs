//! The town-spec builder: our own TOML format of nodes and roads, turned into [`MapParts`].
//!
//! # Why nodes and roads
//!
//! A town author should describe a town the way a street map shows it: places (nodes) and the
//! roads between them, with a lane count each way. Everything a driving simulator needs beyond
//! that (lane centre lines, markings, junction connectors, signals, stop signs, sidewalks and
//! crossings) follows from a few fixed rules, so the builder derives it. The format is
//! documented with an example in `maps/README.md`; in short:
//!
//! ```toml
//! name = "hamlet"
//! [defaults]                 # optional
//! lane_width = 3.5
//! speed_limit_kmh = 30.0
//! [[node]]
//! id = "a"
//! x = 0.0
//! y = 0.0
//! control = "traffic_light"  # priority (default) | traffic_light | stop | all_way_stop | roundabout
//! [[road]]
//! id = "main1"
//! from = "a"
//! to = "b"
//! lanes_forward = 2          # to the right of the from→to reference line
//! lanes_backward = 2         # to its left, driven to→from; 0 makes a one-way road
//! via = [[50.0, 0.0]]        # interior shape points, corners rounded with `corner_radius`
//! ```
//!
//! # Nodes
//!
//! Coordinates (nodes, `via` points, arc centres) must lie within ±[`MAX_COORDINATE`] of the
//! origin, and a point is exactly `[x, y]` (a longer array is an error, not silently cut).
//!
//! A node used by exactly one road end is a dead end: lanes stop there. A node joining exactly
//! two road ends whose lane counts match and that names no `control` is a plain continuation:
//! the lanes are joined end to end with no junction (the lane offsets at the node use the
//! miter of both roads, so the centre lines meet exactly). Every other node is a junction.
//!
//! # Lanes
//!
//! The reference line (from-node, `via` points with rounded corners or an `arc_center`
//! arc, to-node) is the road's centre: lane `f<i>` lies at `-(n_f - i - 0.5) w` (to the right),
//! lane `b<i>` at `+(n_b - i - 0.5) w`, reversed; index 0 is the rightmost lane in its own
//! direction. At a junction node the road is trimmed back by the node's setback,
//! `max half road width at the node / sin(smallest crossing angle, at least 30°) + 4 m`,
//! so the connectors have room to turn. Markings: broken between same-direction lanes (lane
//! changes allowed, neighbours set), solid at the centre line and the outer edges, none on
//! connectors.
//!
//! # Junction connectors and turning rules
//!
//! At a junction, for every road end with incoming lanes and every other road end with
//! outgoing lanes, the turn angle between the arrival and departure directions classifies the
//! movement: the departure closest to straight ahead (within 45°) is *straight*, others are
//! *left* (counter-clockwise) or *right*; turns sharper than 150° are U-turns and not built.
//! Lanes map as on real roads: a right turn goes from the rightmost incoming lane into the
//! rightmost outgoing lane, a left turn from the leftmost into the leftmost, straight from lane
//! `i` to lane `min(i, m - 1)` (and the leftmost incoming lane also feeds any extra outgoing
//! lanes). An incoming lane left without any movement (the middle lane at a T-junction) takes
//! the first of straight, left, right that exists, aligned to the side of the turn; an
//! outgoing lane left without any (the inner lanes behind a right-turn-only exit) is fed from
//! the source lane of its nearest fed neighbour. Each
//! connector is a cubic Bézier from the incoming end pose to the outgoing start pose, sampled
//! every metre; turns get the speed limit `min(25 km/h, sqrt(2.5 m/s² · R))` with `R` the
//! turn's radius from chord and angle. The junction polygon is the convex hull of the connector
//! strips and the road ends.
//!
//! # Control
//!
//! * `priority`: roads with a lower `priority` than the highest at the node yield; left turns
//!   from the major road yield to oncoming traffic.
//! * `stop`: like `priority`, and the minor approaches also get stop signs (a rectangle over the
//!   last 4 m of each incoming lane); when all roads have the same priority, every approach.
//! * `all_way_stop`: every approach has stop signs and yields.
//! * `roundabout`: the node is one of the nodes of a ring of one-way roads (roads whose both
//!   ends are roundabout nodes and that have no backward lanes); entries yield to the ring.
//! * `traffic_light`: one light group per junction, one link per approach. The approaches
//!   split into two axes (parallel or opposite arrival directions share an axis); the
//!   fixed-time two-phase programme is axis 0 green 25 s, yellow 3 s, all-red 2 s, then axis 1
//!   the same (60 s cycle). Left turns that face oncoming traffic in their phase are permissive
//!   (`yields = true`). Offsets are staggered by the light's order in the file: `7 s · k mod 60`.
//!
//! # Sidewalks
//!
//! Roads with `sidewalk = true` (the default) get a 2 m wide walk path on each side, 1.5 m
//! outside the outer lane edge, a crossing across each road end at a junction, and corner
//! paths between the sidewalks of angularly adjacent roads at a junction, so the walker
//! network is connected.

use std::collections::HashMap;

use glam::Vec2;
use serde::Deserialize;

use super::{
    BoundaryKind, Junction, JunctionControl, Lane, LaneGraph, LaneId, LightGroup, LightState,
    MapError, MapParts, Phase, SignalLink, StopSign, WalkPath, MAX_COORDINATE,
};
use crate::geom::{wrap_angle, Polyline};

/// Extra setback beyond the widest crossing half road width [m].
pub const SETBACK_MARGIN: f32 = 4.0;
/// Spacing of connector and arc samples [m].
const SAMPLE_STEP: f32 = 1.0;
/// Longest lane segment the builder leaves (keeps the spatial index's cells tight) [m].
const MAX_SEGMENT: f32 = 5.0;
/// Shortest road length left between two setbacks [m].
const MIN_TRIMMED_LENGTH: f32 = 4.0;
/// Green time of a traffic-light phase [s].
pub const GREEN_S: f32 = 25.0;
/// Yellow time [s].
pub const YELLOW_S: f32 = 3.0;
/// All-red clearance time [s].
pub const ALL_RED_S: f32 = 2.0;
/// Offset stagger between successive traffic lights [s].
pub const LIGHT_STAGGER_S: f32 = 7.0;
/// Length of a stop sign's trigger zone [m].
pub const STOP_ZONE_LENGTH: f32 = 4.0;
/// Highest speed limit on a turning connector [km/h].
pub const TURN_SPEED_KMH: f32 = 25.0;
/// Lateral acceleration that sets turning speed limits [m/s²].
const TURN_LATERAL_ACCEL: f32 = 2.5;
/// Sidewalk width [m].
pub const SIDEWALK_WIDTH: f32 = 2.0;
/// Gap between the outer lane edge and the sidewalk centre [m].
pub const SIDEWALK_GAP: f32 = 1.5;

/// A town spec as written in its TOML file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TownSpec {
    /// Town name.
    pub name: String,
    /// Defaults for roads that do not set a value.
    #[serde(default)]
    pub defaults: Defaults,
    /// The nodes.
    #[serde(default)]
    pub node: Vec<NodeSpec>,
    /// The roads.
    #[serde(default)]
    pub road: Vec<RoadSpec>,
}

/// Town-wide defaults.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Defaults {
    /// Lane width [m].
    #[serde(default = "default_lane_width")]
    pub lane_width: f32,
    /// Speed limit [km/h].
    #[serde(default = "default_speed")]
    pub speed_limit_kmh: f32,
    /// Radius that rounds the corners at `via` points [m].
    #[serde(default = "default_corner_radius")]
    pub corner_radius: f32,
}

impl Default for Defaults {
    fn default() -> Self {
        Self {
            lane_width: default_lane_width(),
            speed_limit_kmh: default_speed(),
            corner_radius: default_corner_radius(),
        }
    }
}

fn default_lane_width() -> f32 {
    3.5
}
fn default_speed() -> f32 {
    30.0
}
fn default_corner_radius() -> f32 {
    15.0
}
fn default_one() -> u32 {
    1
}
fn default_true() -> bool {
    true
}

/// How a node is controlled, as written in the spec.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeControl {
    /// Minor roads yield.
    Priority,
    /// Traffic lights.
    TrafficLight,
    /// Stop signs on the minor roads.
    Stop,
    /// Stop signs on every approach.
    AllWayStop,
    /// One node of a roundabout ring.
    Roundabout,
}

/// A node: a junction, a continuation point or a dead end.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    /// Unique id.
    pub id: String,
    /// East [m].
    pub x: f32,
    /// North [m].
    pub y: f32,
    /// Control; `None` means priority, and lets a two-road node be a plain continuation.
    #[serde(default)]
    pub control: Option<NodeControl>,
}

/// A road between two nodes.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadSpec {
    /// Unique id.
    pub id: String,
    /// Start node id.
    pub from: String,
    /// End node id.
    pub to: String,
    /// Lanes driven from → to (at least one).
    #[serde(default = "default_one")]
    pub lanes_forward: u32,
    /// Lanes driven to → from (0 for a one-way road).
    #[serde(default = "default_one")]
    pub lanes_backward: u32,
    /// Interior shape points `[x, y]` [m]; corners are rounded with `corner_radius`.
    #[serde(default, deserialize_with = "exact::point_list")]
    pub via: Vec<[f32; 2]>,
    /// Radius of the rounded corners at `via` points [m] (default from `[defaults]`).
    #[serde(default)]
    pub corner_radius: Option<f32>,
    /// Centre `[x, y]` of a circular arc from `from` to `to` (the shorter way round); excludes
    /// `via`.
    #[serde(default, deserialize_with = "exact::option_point")]
    pub arc_center: Option<[f32; 2]>,
    /// Speed limit [km/h].
    #[serde(default)]
    pub speed_limit_kmh: Option<f32>,
    /// Lane width [m].
    #[serde(default)]
    pub lane_width: Option<f32>,
    /// Priority at priority and stop junctions: higher is the major road.
    #[serde(default)]
    pub priority: i32,
    /// Whether the road has sidewalks on both sides.
    #[serde(default = "default_true")]
    pub sidewalk: bool,
}

/// Serde helpers for `[x, y]` points that refuse arrays of another length: the `toml` crate
/// fills a fixed-size array or a tuple from the first elements of a longer array and drops
/// the rest without a word, so `start = [1.0, 2.0, 3.0]` would silently read as `[1, 2]`.
pub mod exact {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer};

    fn check<E: Error>(v: Vec<f32>) -> Result<[f32; 2], E> {
        <[f32; 2]>::try_from(v.as_slice())
            .map_err(|_| E::invalid_length(v.len(), &"a point [x, y] of 2 numbers"))
    }

    /// A point `[x, y]`.
    pub fn point<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; 2], D::Error> {
        check(Vec::<f32>::deserialize(d)?)
    }

    /// An optional point `[x, y]` (use with `#[serde(default)]`).
    pub fn option_point<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f32; 2]>, D::Error> {
        point(d).map(Some)
    }

    /// A list of points `[[x, y], ...]`.
    pub fn point_list<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[f32; 2]>, D::Error> {
        Vec::<Vec<f32>>::deserialize(d)?
            .into_iter()
            .map(check)
            .collect()
    }

    /// A pair `[a, b]` as a tuple.
    pub fn pair<'de, D: Deserializer<'de>>(d: D) -> Result<(f32, f32), D::Error> {
        point(d).map(|[a, b]| (a, b))
    }
}

/// Whether `p` is finite and within [`MAX_COORDINATE`] of the origin on both axes.
pub fn in_range(p: Vec2) -> bool {
    p.is_finite() && p.abs().max_element() <= MAX_COORDINATE
}

/// A fault in a town spec or a routes file.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SpecError {
    /// The TOML does not parse or does not match the format (unknown key, wrong type).
    #[error("{file}:{line}:{column}: {message}")]
    Toml {
        /// Source file name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Column (1-based).
        column: usize,
        /// The parser's message.
        message: String,
    },
    /// An item of the spec is invalid.
    #[error("{file}: {item}: {problem}")]
    Invalid {
        /// Source file name.
        file: String,
        /// The item, e.g. `road 'main1'`.
        item: String,
        /// What is wrong.
        problem: String,
    },
    /// The built parts failed the lane graph's validation.
    #[error("{file}: {source}")]
    Map {
        /// Source file name.
        file: String,
        /// The lane-graph error.
        source: MapError,
    },
}

/// Converts a TOML error into a [`SpecError::Toml`] with line and column.
/// The message ends with the offending line (up to 80 characters), which names the key:
/// serde's own messages ("invalid length 3, expected ...") do not.
pub fn toml_error(e: toml::de::Error, src: &str, file: &str) -> SpecError {
    let (line, column) = match e.span() {
        Some(span) => line_col(src, span.start),
        None => (0, 0),
    };
    let mut message = e.message().trim().to_string();
    if let Some(text) = line.checked_sub(1).and_then(|l| src.lines().nth(l)) {
        let text = text.trim();
        if !text.is_empty() {
            let short: String = text.chars().take(80).collect();
            let more = if short.len() < text.len() { "…" } else { "" };
            message = format!("{message} (in `{short}{more}`)");
        }
    }
    SpecError::Toml {
        file: file.to_string(),
        line,
        column,
        message,
    }
}

fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(src.len());
    let before = &src.as_bytes()[..offset];
    let line = before.iter().filter(|&&b| b == b'\n').count() + 1;
    let col = before.iter().rev().take_while(|&&b| b != b'\n').count() + 1;
    (line, col)
}

/// Parses a town spec (no geometry checks yet).
pub fn parse(spec_toml: &str, source_name: &str) -> Result<TownSpec, SpecError> {
    toml::from_str(spec_toml).map_err(|e| toml_error(e, spec_toml, source_name))
}

/// Parses and builds a town spec into a lane graph.
pub fn build_town(spec_toml: &str, source_name: &str) -> Result<LaneGraph, SpecError> {
    let spec = parse(spec_toml, source_name)?;
    build(&spec, source_name)
}

/// Builds a parsed spec into a lane graph.
pub fn build(spec: &TownSpec, source_name: &str) -> Result<LaneGraph, SpecError> {
    let parts = build_parts(spec, source_name)?;
    LaneGraph::build(parts).map_err(|source| SpecError::Map {
        file: source_name.to_string(),
        source,
    })
}

/// One end of a road at a node.
#[derive(Clone, Copy, Debug)]
struct End {
    road: usize,
    /// Whether this is the road's `to` end.
    at_to: bool,
}

/// A road after validation, with its reference line.
struct Road<'a> {
    spec: &'a RoadSpec,
    from: usize,
    to: usize,
    line: Polyline,
    width: f32,
    speed: f32,
    nf: usize,
    nb: usize,
}

impl Road<'_> {
    fn half_width(&self) -> f32 {
        (self.nf + self.nb) as f32 * self.width / 2.0
    }
    fn incoming(&self, at_to: bool) -> usize {
        if at_to {
            self.nf
        } else {
            self.nb
        }
    }
    fn outgoing(&self, at_to: bool) -> usize {
        if at_to {
            self.nb
        } else {
            self.nf
        }
    }
    /// Unit direction leaving the node along the road at arc distance `d` from the node.
    fn outward(&self, at_to: bool, node: Vec2, d: f32) -> Vec2 {
        let len = self.line.length();
        let p = if at_to {
            self.line.point_at(len - d.min(len * 0.5))
        } else {
            self.line.point_at(d.min(len * 0.5))
        };
        (p - node).normalize_or_zero()
    }
}

/// What kind of node a node is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum NodeKind {
    DeadEnd,
    Continuation,
    Junction,
}

/// Lane ids of one road: forward lanes then backward lanes, each rightmost first.
struct RoadLanes {
    fwd: Vec<LaneId>,
    bwd: Vec<LaneId>,
}

impl RoadLanes {
    fn incoming(&self, at_to: bool) -> &[LaneId] {
        if at_to {
            &self.fwd
        } else {
            &self.bwd
        }
    }
    fn outgoing(&self, at_to: bool) -> &[LaneId] {
        if at_to {
            &self.bwd
        } else {
            &self.fwd
        }
    }
}

fn invalid(file: &str, item: String, problem: impl Into<String>) -> SpecError {
    SpecError::Invalid {
        file: file.to_string(),
        item,
        problem: problem.into(),
    }
}

/// Builds the map parts of a parsed spec.
pub fn build_parts(spec: &TownSpec, file: &str) -> Result<MapParts, SpecError> {
    let d = &spec.defaults;
    if !(d.lane_width.is_finite() && d.lane_width > 0.5 && d.lane_width < 20.0) {
        return Err(invalid(
            file,
            "defaults".into(),
            "lane_width must be in (0.5, 20) m",
        ));
    }
    if !(d.speed_limit_kmh.is_finite() && d.speed_limit_kmh > 0.0) {
        return Err(invalid(
            file,
            "defaults".into(),
            "speed_limit_kmh must be positive",
        ));
    }
    if spec.road.is_empty() {
        return Err(invalid(
            file,
            format!("town '{}'", spec.name),
            "has no roads",
        ));
    }
    // Nodes.
    let mut node_index: HashMap<&str, usize> = HashMap::new();
    for (i, n) in spec.node.iter().enumerate() {
        let item = format!("node '{}'", n.id);
        if node_index.insert(n.id.as_str(), i).is_some() {
            return Err(invalid(file, item, "duplicate node id"));
        }
        if !(n.x.is_finite() && n.y.is_finite()) {
            return Err(invalid(file, item, "coordinates are not finite"));
        }
        if !in_range(Vec2::new(n.x, n.y)) {
            return Err(invalid(
                file,
                item,
                format!(
                    "coordinates ({}, {}) are not within ±{MAX_COORDINATE} m",
                    n.x, n.y
                ),
            ));
        }
    }
    let node_pos: Vec<Vec2> = spec.node.iter().map(|n| Vec2::new(n.x, n.y)).collect();
    // Roads.
    let mut road_ids: HashMap<&str, usize> = HashMap::new();
    let mut roads: Vec<Road> = Vec::with_capacity(spec.road.len());
    for (i, r) in spec.road.iter().enumerate() {
        let item = format!("road '{}'", r.id);
        if road_ids.insert(r.id.as_str(), i).is_some() {
            return Err(invalid(file, item, "duplicate road id"));
        }
        let find = |id: &str, which: &str| {
            node_index.get(id).copied().ok_or_else(|| {
                invalid(
                    file,
                    item.clone(),
                    format!("{which} node '{id}' does not exist"),
                )
            })
        };
        let from = find(&r.from, "from")?;
        let to = find(&r.to, "to")?;
        if r.lanes_forward == 0 {
            return Err(invalid(
                file,
                item,
                "has zero forward lanes (a one-way road needs lanes_forward >= 1)",
            ));
        }
        if r.lanes_forward > 8 || r.lanes_backward > 8 {
            return Err(invalid(
                file,
                item,
                "has more than 8 lanes in one direction",
            ));
        }
        let width = r.lane_width.unwrap_or(d.lane_width);
        if !(width.is_finite() && width > 0.5 && width < 20.0) {
            return Err(invalid(
                file,
                item,
                format!("lane_width {width} is outside (0.5, 20) m"),
            ));
        }
        let kmh = r.speed_limit_kmh.unwrap_or(d.speed_limit_kmh);
        if !(kmh.is_finite() && kmh > 0.0 && kmh < 300.0) {
            return Err(invalid(
                file,
                item,
                format!("speed_limit_kmh {kmh} is not in (0, 300)"),
            ));
        }
        let radius = r.corner_radius.unwrap_or(d.corner_radius);
        if !(radius.is_finite() && radius >= 0.0) {
            return Err(invalid(file, item, "corner_radius must be >= 0"));
        }
        let line = reference_line(r, node_pos[from], node_pos[to], radius)
            .map_err(|p| invalid(file, item.clone(), p))?;
        roads.push(Road {
            spec: r,
            from,
            to,
            line,
            width,
            speed: kmh / 3.6,
            nf: r.lanes_forward as usize,
            nb: r.lanes_backward as usize,
        });
    }
    // Road ends per node.
    let mut ends: Vec<Vec<End>> = vec![Vec::new(); spec.node.len()];
    for (i, r) in roads.iter().enumerate() {
        ends[r.from].push(End {
            road: i,
            at_to: false,
        });
        ends[r.to].push(End {
            road: i,
            at_to: true,
        });
    }
    let mut kinds = Vec::with_capacity(spec.node.len());
    for (ni, n) in spec.node.iter().enumerate() {
        let e = &ends[ni];
        let kind = match e.len() {
            0 => {
                return Err(invalid(
                    file,
                    format!("node '{}'", n.id),
                    "is not used by any road",
                ))
            }
            1 if n.control.is_none() => NodeKind::DeadEnd,
            1 => {
                return Err(invalid(
                    file,
                    format!("node '{}'", n.id),
                    "is a dead end and cannot have a control",
                ))
            }
            2 if n.control.is_none() => {
                let (a, b) = (e[0], e[1]);
                let (ra, rb) = (&roads[a.road], &roads[b.road]);
                if ra.incoming(a.at_to) == rb.outgoing(b.at_to)
                    && ra.outgoing(a.at_to) == rb.incoming(b.at_to)
                    && ra.width == rb.width
                {
                    NodeKind::Continuation
                } else {
                    NodeKind::Junction
                }
            }
            _ => NodeKind::Junction,
        };
        kinds.push(kind);
    }
    // Setbacks at junction nodes.
    let mut setback = vec![0.0f32; spec.node.len()];
    for ni in 0..spec.node.len() {
        if kinds[ni] != NodeKind::Junction {
            continue;
        }
        let p = node_pos[ni];
        let dirs: Vec<Vec2> = ends[ni]
            .iter()
            .map(|e| roads[e.road].outward(e.at_to, p, 10.0))
            .collect();
        let mut min_sin = 1.0f32;
        for a in 0..dirs.len() {
            for b in (a + 1)..dirs.len() {
                let s = dirs[a].perp_dot(dirs[b]).abs();
                if dirs[a].dot(dirs[b]) > -0.8 {
                    min_sin = min_sin.min(s);
                }
            }
        }
        let max_half = ends[ni]
            .iter()
            .map(|e| roads[e.road].half_width())
            .fold(0.0, f32::max);
        setback[ni] = max_half / min_sin.max(0.5) + SETBACK_MARGIN;
    }
    // Lanes along roads.
    let mut parts = MapParts {
        name: spec.name.clone(),
        ..Default::default()
    };
    let mut road_lanes: Vec<RoadLanes> = Vec::with_capacity(roads.len());
    let mut trimmed_refs: Vec<Polyline> = Vec::with_capacity(roads.len());
    for (ri, r) in roads.iter().enumerate() {
        let item = format!("road '{}'", r.spec.id);
        let len = r.line.length();
        let s0 = setback[r.from];
        let s1 = len - setback[r.to];
        if s1 - s0 < MIN_TRIMMED_LENGTH {
            return Err(invalid(
                file,
                item,
                format!(
                    "is {len:.1} m long, too short for its junction setbacks ({:.1} m + {:.1} m)",
                    setback[r.from], setback[r.to]
                ),
            ));
        }
        let trimmed = r
            .line
            .slice(s0, s1)
            .ok_or_else(|| invalid(file, item.clone(), "degenerate geometry after trimming"))?;
        // Phantom points from the continuing road make the offsets at a continuation node use
        // the miter of both roads, so the lanes of both meet exactly.
        let phantom = |node: usize, at_to: bool| -> Option<Vec2> {
            if kinds[node] != NodeKind::Continuation {
                return None;
            }
            let other = ends[node]
                .iter()
                .find(|e| !(e.road == ri && e.at_to == at_to))?;
            let ro = &roads[other.road];
            let d = 2.0f32.min(ro.line.length() * 0.5);
            Some(if other.at_to {
                ro.line.point_at(ro.line.length() - d)
            } else {
                ro.line.point_at(d)
            })
        };
        let pre = phantom(r.from, false);
        let post = phantom(r.to, true);
        let mut pts = Vec::new();
        pts.extend(pre);
        pts.extend_from_slice(trimmed.points());
        pts.extend(post);
        let ext = Polyline::new(pts)
            .ok_or_else(|| invalid(file, item.clone(), "degenerate reference line"))?;
        let lane_line = |offset: f32| -> Result<Polyline, SpecError> {
            let off = ext
                .offset(offset)
                .ok_or_else(|| invalid(file, item.clone(), "lane offset degenerates"))?;
            let mut p = off.points().to_vec();
            if post.is_some() {
                p.pop();
            }
            if pre.is_some() {
                p.remove(0);
            }
            // Reject folded offsets (a curve too tight for the lane's offset).
            let base = trimmed.points();
            if p.len() != base.len() {
                return Err(invalid(file, item.clone(), "lane offset degenerates"));
            }
            for k in 0..p.len() - 1 {
                let (a, b) = (base[k + 1] - base[k], p[k + 1] - p[k]);
                if a.dot(b) <= 0.0 {
                    return Err(invalid(
                        file,
                        item.clone(),
                        format!("curve too tight for a lane {offset:.2} m off the reference line"),
                    ));
                }
            }
            Polyline::new(densify(&p, MAX_SEGMENT))
                .ok_or_else(|| invalid(file, item.clone(), "lane has fewer than two points"))
        };
        let mut rl = RoadLanes {
            fwd: Vec::new(),
            bwd: Vec::new(),
        };
        let base = parts.lanes.len() as LaneId;
        for i in 0..r.nf {
            let off = -((r.nf - i) as f32 - 0.5) * r.width;
            let centre = lane_line(off)?;
            parts.lanes.push(road_lane(
                format!("{}:f{i}", r.spec.id),
                centre,
                r,
                i,
                r.nf,
                base,
            ));
            rl.fwd.push(base + i as LaneId);
        }
        let base_b = parts.lanes.len() as LaneId;
        for i in 0..r.nb {
            let off = ((r.nb - i) as f32 - 0.5) * r.width;
            let centre = lane_line(off)?.reversed();
            parts.lanes.push(road_lane(
                format!("{}:b{i}", r.spec.id),
                centre,
                r,
                i,
                r.nb,
                base_b,
            ));
            rl.bwd.push(base_b + i as LaneId);
        }
        road_lanes.push(rl);
        trimmed_refs.push(trimmed);
    }
    // Continuations: join lanes end to end.
    for ni in 0..spec.node.len() {
        if kinds[ni] != NodeKind::Continuation {
            continue;
        }
        let (a, b) = (ends[ni][0], ends[ni][1]);
        for (x, y) in [(a, b), (b, a)] {
            let inc = road_lanes[x.road].incoming(x.at_to).to_vec();
            let out = road_lanes[y.road].outgoing(y.at_to).to_vec();
            for (i, o) in inc.iter().zip(out.iter()) {
                parts.lanes[*i as usize].successors.push(*o);
            }
        }
    }
    // Junctions.
    let mut light_count = 0usize;
    for ni in 0..spec.node.len() {
        if kinds[ni] != NodeKind::Junction {
            continue;
        }
        build_junction(
            spec,
            ni,
            &ends[ni],
            &roads,
            &road_lanes,
            &mut parts,
            &mut light_count,
        );
    }
    // Sidewalks.
    build_walks(
        spec,
        &roads,
        &trimmed_refs,
        &ends,
        &kinds,
        &node_pos,
        &mut parts,
    );
    Ok(parts)
}

fn road_lane(name: String, centre: Polyline, r: &Road, i: usize, n: usize, base: LaneId) -> Lane {
    Lane {
        name,
        centre,
        width: r.width,
        left_boundary: if i + 1 == n {
            BoundaryKind::Solid
        } else {
            BoundaryKind::Broken
        },
        right_boundary: if i == 0 {
            BoundaryKind::Solid
        } else {
            BoundaryKind::Broken
        },
        speed_limit: r.speed,
        successors: Vec::new(),
        predecessors: Vec::new(),
        left_neighbour: (i + 1 < n).then(|| base + i as LaneId + 1),
        right_neighbour: (i > 0).then(|| base + i as LaneId - 1),
        junction: None,
        signal: None,
        yields: false,
        stop_sign: None,
        conflicts: Vec::new(),
    }
}

/// Splits segments longer than `max` into equal pieces.
fn densify(p: &[Vec2], max: f32) -> Vec<Vec2> {
    let mut out = Vec::with_capacity(p.len());
    for w in p.windows(2) {
        let n = (w[0].distance(w[1]) / max).ceil().max(1.0) as usize;
        for k in 0..n {
            out.push(w[0].lerp(w[1], k as f32 / n as f32));
        }
    }
    out.extend(p.last());
    out
}

/// The road's reference line: from-node, rounded `via` corners or an arc, to-node.
fn reference_line(r: &RoadSpec, a: Vec2, b: Vec2, radius: f32) -> Result<Polyline, String> {
    if let Some(c) = r.arc_center {
        if !r.via.is_empty() {
            return Err("cannot have both `via` and `arc_center`".into());
        }
        let c = Vec2::from(c);
        if !in_range(c) {
            return Err(format!(
                "arc_center ({}, {}) is not within ±{MAX_COORDINATE} m",
                c.x, c.y
            ));
        }
        let (ra, rb) = (a.distance(c), b.distance(c));
        if ra < 1.0 || (ra - rb).abs() > 1.0 {
            return Err(format!(
                "arc_center is {ra:.1} m from the from-node and {rb:.1} m from the to-node; \
                 both must be equal (within 1 m) and at least 1 m"
            ));
        }
        let t0 = (a - c).to_angle();
        let sweep = wrap_angle((b - c).to_angle() - t0);
        if sweep.abs() < 1e-3 {
            return Err("arc from and to nodes coincide".into());
        }
        let n = ((sweep.abs() * ra) / SAMPLE_STEP).ceil().max(2.0) as usize;
        let mut pts = Vec::with_capacity(n + 1);
        pts.push(a);
        for k in 1..n {
            let t = t0 + sweep * k as f32 / n as f32;
            let rr = ra + (rb - ra) * k as f32 / n as f32;
            pts.push(c + Vec2::from_angle(t) * rr);
        }
        pts.push(b);
        return Polyline::new(pts).ok_or_else(|| "degenerate arc".into());
    }
    let mut raw = vec![a];
    for v in &r.via {
        let p = Vec2::from(*v);
        if !p.is_finite() {
            return Err("a via point is not finite".into());
        }
        if !in_range(p) {
            return Err(format!(
                "via point ({}, {}) is not within ±{MAX_COORDINATE} m",
                p.x, p.y
            ));
        }
        raw.push(p);
    }
    raw.push(b);
    let line = Polyline::new(raw.clone())
        .ok_or_else(|| "has fewer than two distinct points (degenerate geometry)".to_string())?;
    if line.length() < 1.0 {
        return Err("is shorter than 1 m (degenerate geometry)".into());
    }
    if radius <= 0.0 || line.points().len() < 3 {
        return Ok(line);
    }
    Polyline::new(round_corners(line.points(), radius))
        .ok_or_else(|| "degenerate geometry after rounding corners".into())
}

/// Replaces each interior corner by a circular arc of radius `radius` (smaller where the
/// segments are too short), sampled every metre.
fn round_corners(p: &[Vec2], radius: f32) -> Vec<Vec2> {
    let mut out = vec![p[0]];
    let n = p.len();
    for i in 1..n - 1 {
        let (prev, cur, next) = (p[i - 1], p[i], p[i + 1]);
        let d0 = (cur - prev).normalize_or_zero();
        let d1 = (next - cur).normalize_or_zero();
        let turn = d0.perp_dot(d1).atan2(d0.dot(d1));
        if turn.abs() < 1e-3 || turn.abs() > 3.0 {
            out.push(cur);
            continue;
        }
        // Tangent length, limited to half of each adjacent segment.
        let max_t = 0.5 * cur.distance(prev).min(cur.distance(next));
        let t = (radius * (turn.abs() / 2.0).tan()).min(max_t);
        let r = t / (turn.abs() / 2.0).tan();
        let start = cur - d0 * t;
        let left = Vec2::new(-d0.y, d0.x) * turn.signum();
        let centre = start + left * r;
        let a0 = (start - centre).to_angle();
        let steps = ((turn.abs() * r) / SAMPLE_STEP).ceil().max(2.0) as usize;
        for k in 0..=steps {
            out.push(centre + Vec2::from_angle(a0 + turn * k as f32 / steps as f32) * r);
        }
    }
    out.push(p[n - 1]);
    out
}

/// Movement class of a connector.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Turn {
    Straight,
    Left,
    Right,
}

/// A planned connector before it becomes a lane.
struct Conn {
    from_end: usize,
    from_lane: LaneId,
    to_lane: LaneId,
    turn: Turn,
}

#[allow(clippy::too_many_arguments)]
fn build_junction(
    spec: &TownSpec,
    ni: usize,
    ends: &[End],
    roads: &[Road],
    road_lanes: &[RoadLanes],
    parts: &mut MapParts,
    light_count: &mut usize,
) {
    let node = &spec.node[ni];
    let p = Vec2::new(node.x, node.y);
    let control = node.control.unwrap_or(NodeControl::Priority);
    let jid = parts.junctions.len() as u32;
    // Outward direction of each end, measured at the trimmed road end.
    let outward: Vec<Vec2> = ends
        .iter()
        .map(|e| roads[e.road].outward(e.at_to, p, 15.0))
        .collect();
    // Movements.
    let mut conns: Vec<Conn> = Vec::new();
    for (ai, a) in ends.iter().enumerate() {
        let inc = road_lanes[a.road].incoming(a.at_to);
        if inc.is_empty() {
            continue;
        }
        let arrive = -outward[ai];
        let mut moves: Vec<(usize, f32)> = Vec::new();
        for (bi, b) in ends.iter().enumerate() {
            if bi == ai || road_lanes[b.road].outgoing(b.at_to).is_empty() {
                continue;
            }
            let ang = wrap_angle(outward[bi].to_angle() - arrive.to_angle());
            if ang.abs() > 150f32.to_radians() {
                continue;
            }
            moves.push((bi, ang));
        }
        let straight = moves
            .iter()
            .filter(|m| m.1.abs() < 45f32.to_radians())
            .min_by(|x, y| x.1.abs().total_cmp(&y.1.abs()))
            .map(|m| m.0);
        let n = inc.len();
        let mut used = vec![false; n];
        let mut fallback: Vec<(usize, Turn)> = Vec::new();
        for &(bi, ang) in &moves {
            let out = road_lanes[ends[bi].road].outgoing(ends[bi].at_to);
            let m = out.len();
            let turn = if Some(bi) == straight {
                Turn::Straight
            } else if ang > 0.0 {
                Turn::Left
            } else {
                Turn::Right
            };
            fallback.push((bi, turn));
            match turn {
                Turn::Right => {
                    conns.push(Conn {
                        from_end: ai,
                        from_lane: inc[0],
                        to_lane: out[0],
                        turn,
                    });
                    used[0] = true;
                }
                Turn::Left => {
                    conns.push(Conn {
                        from_end: ai,
                        from_lane: inc[n - 1],
                        to_lane: out[m - 1],
                        turn,
                    });
                    used[n - 1] = true;
                }
                Turn::Straight => {
                    for (i, &l) in inc.iter().enumerate() {
                        conns.push(Conn {
                            from_end: ai,
                            from_lane: l,
                            to_lane: out[i.min(m - 1)],
                            turn,
                        });
                        used[i] = true;
                    }
                    for &o in out.iter().skip(n) {
                        conns.push(Conn {
                            from_end: ai,
                            from_lane: inc[n - 1],
                            to_lane: o,
                            turn,
                        });
                    }
                }
            }
        }
        // Lanes with no movement take the first of straight, left, right.
        fallback.sort_by_key(|f| match f.1 {
            Turn::Straight => 0,
            Turn::Left => 1,
            Turn::Right => 2,
        });
        if let Some(&(bi, turn)) = fallback.first() {
            let out = road_lanes[ends[bi].road].outgoing(ends[bi].at_to);
            let m = out.len();
            for i in 0..n {
                if used[i] {
                    continue;
                }
                let o = match turn {
                    Turn::Left => (m as isize - 1 - (n - 1 - i) as isize).max(0) as usize,
                    _ => i.min(m - 1),
                };
                conns.push(Conn {
                    from_end: ai,
                    from_lane: inc[i],
                    to_lane: out[o],
                    turn,
                });
            }
        }
    }
    // Outgoing lanes no movement reaches (the inner lanes after a right-turn-only exit) are
    // fed by the connector source of the nearest fed lane of the same road.
    for b in ends {
        let out = road_lanes[b.road].outgoing(b.at_to);
        let fed: Vec<bool> = out
            .iter()
            .map(|o| conns.iter().any(|c| c.to_lane == *o))
            .collect();
        for j in 0..out.len() {
            if fed[j] {
                continue;
            }
            let nearest = (0..out.len())
                .filter(|&k| fed[k])
                .min_by_key(|&k| (k as isize - j as isize).unsigned_abs());
            let Some(k) = nearest else { continue };
            let src = conns
                .iter()
                .find(|c| c.to_lane == out[k])
                .map(|c| (c.from_end, c.from_lane, c.turn));
            if let Some((from_end, from_lane, turn)) = src {
                conns.push(Conn {
                    from_end,
                    from_lane,
                    to_lane: out[j],
                    turn,
                });
            }
        }
    }
    // Priorities and ring roads.
    let max_prio = ends
        .iter()
        .map(|e| roads[e.road].spec.priority)
        .max()
        .unwrap_or(0);
    let all_equal = ends.iter().all(|e| roads[e.road].spec.priority == max_prio);
    let is_ring = |e: &End| {
        let r = &roads[e.road];
        r.nb == 0
            && spec.node[r.from].control == Some(NodeControl::Roundabout)
            && spec.node[r.to].control == Some(NodeControl::Roundabout)
    };
    let minor = |e: &End| roads[e.road].spec.priority < max_prio;
    // Approaches (ends with incoming lanes) and traffic-light axes.
    let approaches: Vec<usize> = (0..ends.len())
        .filter(|&i| !road_lanes[ends[i].road].incoming(ends[i].at_to).is_empty())
        .collect();
    let axis: Vec<usize> = (0..ends.len())
        .map(|i| {
            let d0 = outward[approaches.first().copied().unwrap_or(0)];
            usize::from(outward[i].perp_dot(d0).abs() > std::f32::consts::FRAC_1_SQRT_2)
        })
        .collect();
    let has_oncoming_peer = |ai: usize, same_class: &dyn Fn(usize) -> bool| {
        approaches
            .iter()
            .any(|&o| o != ai && same_class(o) && outward[o].dot(outward[ai]) < -0.5)
    };
    let group = if control == NodeControl::TrafficLight {
        let gid = parts.light_groups.len() as u32;
        let links = approaches.len();
        let state_for = |ax: usize, s: LightState| -> Vec<LightState> {
            approaches
                .iter()
                .map(|&a| if axis[a] == ax { s } else { LightState::Red })
                .collect()
        };
        let mut phases = Vec::new();
        for ax in 0..2 {
            phases.push(Phase {
                duration: GREEN_S,
                states: state_for(ax, LightState::Green),
            });
            phases.push(Phase {
                duration: YELLOW_S,
                states: state_for(ax, LightState::Yellow),
            });
            phases.push(Phase {
                duration: ALL_RED_S,
                states: vec![LightState::Red; links],
            });
        }
        let cycle: f32 = phases.iter().map(|p| p.duration).sum();
        parts.light_groups.push(LightGroup {
            name: node.id.clone(),
            phases,
            offset: (LIGHT_STAGGER_S * *light_count as f32) % cycle,
        });
        *light_count += 1;
        Some(gid)
    } else {
        None
    };
    // Stop signs.
    let wants_sign = |e: &End| match control {
        NodeControl::AllWayStop => true,
        NodeControl::Stop => all_equal || minor(e),
        _ => false,
    };
    for e in ends {
        if !wants_sign(e) {
            continue;
        }
        for &l in road_lanes[e.road].incoming(e.at_to) {
            let lane = &parts.lanes[l as usize];
            let len = lane.length();
            let s0 = (len - STOP_ZONE_LENGTH).max(0.0);
            let a = lane.centre.pose_at(s0);
            let b = lane.centre.pose_at(len);
            let h = lane.width / 2.0;
            let zone = [
                a.pos - a.left() * h,
                b.pos - b.left() * h,
                b.pos + b.left() * h,
                a.pos + a.left() * h,
            ];
            let sid = parts.stop_signs.len() as u32;
            parts.stop_signs.push(StopSign { lane: l, zone });
            parts.lanes[l as usize].stop_sign = Some(sid);
        }
    }
    // Connector lanes.
    let mut hull_pts: Vec<Vec2> = Vec::new();
    let mut connectors = Vec::new();
    for c in &conns {
        let a = &parts.lanes[c.from_lane as usize];
        let b = &parts.lanes[c.to_lane as usize];
        let pa = a.centre.pose_at(a.length());
        let pb = b.centre.pose_at(0.0);
        let line = bezier(pa.pos, pa.forward(), pb.pos, pb.forward());
        let turn_angle = wrap_angle(pb.yaw - pa.yaw).abs();
        let base_speed = a.speed_limit.min(b.speed_limit);
        let speed = if c.turn == Turn::Straight && turn_angle < 0.5 {
            base_speed
        } else {
            let chord = pa.pos.distance(pb.pos);
            let r = chord / (2.0 * (turn_angle / 2.0).sin().max(1e-3));
            base_speed
                .min(TURN_SPEED_KMH / 3.6)
                .min((TURN_LATERAL_ACCEL * r).sqrt().max(3.0))
        };
        let e = &ends[c.from_end];
        let yields = match control {
            NodeControl::TrafficLight => {
                c.turn == Turn::Left
                    && has_oncoming_peer(c.from_end, &|o| axis[o] == axis[c.from_end])
            }
            NodeControl::Roundabout => !is_ring(e),
            NodeControl::AllWayStop => true,
            NodeControl::Priority | NodeControl::Stop => {
                minor(e)
                    || (c.turn == Turn::Left
                        && has_oncoming_peer(c.from_end, &|o| !minor(&ends[o])))
            }
        };
        let signal = group.map(|g| SignalLink {
            group: g,
            link: approaches
                .iter()
                .position(|&x| x == c.from_end)
                .unwrap_or(0),
        });
        let width = a.width;
        for k in 0..line.points().len() {
            let pose =
                line.pose_at(line.length() * k as f32 / (line.points().len() - 1).max(1) as f32);
            hull_pts.push(pose.pos + pose.left() * width / 2.0);
            hull_pts.push(pose.pos - pose.left() * width / 2.0);
        }
        let name = format!("{}:{}>{}", node.id, a.name, b.name);
        let id = parts.lanes.len() as LaneId;
        parts.lanes[c.from_lane as usize].successors.push(id);
        parts.lanes.push(Lane {
            name,
            centre: line,
            width,
            left_boundary: BoundaryKind::None,
            right_boundary: BoundaryKind::None,
            speed_limit: speed,
            successors: vec![c.to_lane],
            predecessors: Vec::new(),
            left_neighbour: None,
            right_neighbour: None,
            junction: Some(jid),
            signal,
            yields,
            stop_sign: None,
            conflicts: Vec::new(),
        });
        connectors.push(id);
    }
    // Road ends in the hull.
    for e in ends {
        let rl = &road_lanes[e.road];
        for &l in rl.incoming(e.at_to) {
            let lane = &parts.lanes[l as usize];
            let pose = lane.centre.pose_at(lane.length());
            hull_pts.push(pose.pos + pose.left() * lane.width / 2.0);
            hull_pts.push(pose.pos - pose.left() * lane.width / 2.0);
        }
        for &l in rl.outgoing(e.at_to) {
            let lane = &parts.lanes[l as usize];
            let pose = lane.centre.pose_at(0.0);
            hull_pts.push(pose.pos + pose.left() * lane.width / 2.0);
            hull_pts.push(pose.pos - pose.left() * lane.width / 2.0);
        }
    }
    parts.junctions.push(Junction {
        name: node.id.clone(),
        polygon: convex_hull(hull_pts),
        connectors,
        control: match control {
            NodeControl::Priority => JunctionControl::Priority,
            NodeControl::TrafficLight => JunctionControl::TrafficLight,
            NodeControl::Stop => JunctionControl::Stop,
            NodeControl::AllWayStop => JunctionControl::AllWayStop,
            NodeControl::Roundabout => JunctionControl::Roundabout,
        },
    });
}

/// A cubic Bézier from `p0` heading `d0` to `p3` heading `d3`, sampled about every metre.
fn bezier(p0: Vec2, d0: Vec2, p3: Vec2, d3: Vec2) -> Polyline {
    let chord = p0.distance(p3);
    let theta = d0.perp_dot(d3).atan2(d0.dot(d3)).abs();
    let k = if theta < 0.05 {
        chord / 3.0
    } else {
        let r = chord / (2.0 * (theta / 2.0).sin());
        (4.0 / 3.0 * (theta / 4.0).tan() * r).min(chord)
    };
    let (p1, p2) = (p0 + d0 * k, p3 - d3 * k);
    let approx = chord + 0.5 * theta * chord;
    let n = (approx / SAMPLE_STEP).ceil().max(2.0) as usize;
    let pts: Vec<Vec2> = (0..=n)
        .map(|i| {
            let t = i as f32 / n as f32;
            let u = 1.0 - t;
            p0 * (u * u * u) + p1 * (3.0 * u * u * t) + p2 * (3.0 * u * t * t) + p3 * (t * t * t)
        })
        .collect();
    Polyline::new(pts).unwrap_or_else(|| {
        Polyline::new(vec![p0, p0 + d0 * 0.5]).expect("a half-metre stub is a valid polyline")
    })
}

/// Andrew's monotone chain; counter-clockwise, no repeated first point.
fn convex_hull(mut pts: Vec<Vec2>) -> Vec<Vec2> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: Vec2, a: Vec2, b: Vec2| (a - o).perp_dot(b - o);
    let mut lower: Vec<Vec2> = Vec::new();
    for &p in &pts {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], p) <= 0.0 {
            lower.pop();
        }
        lower.push(p);
    }
    let mut upper: Vec<Vec2> = Vec::new();
    for &p in pts.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], p) <= 0.0 {
            upper.pop();
        }
        upper.push(p);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Sidewalks along roads, crossings at junction road ends and corner links between them.
fn build_walks(
    spec: &TownSpec,
    roads: &[Road],
    trimmed: &[Polyline],
    ends: &[Vec<End>],
    kinds: &[NodeKind],
    node_pos: &[Vec2],
    parts: &mut MapParts,
) {
    let push = |parts: &mut MapParts, pts: Vec<Vec2>, crossing: bool| {
        if let Some(line) = Polyline::new(pts) {
            parts.walk_paths.push(WalkPath {
                line,
                width: SIDEWALK_WIDTH,
                crossing,
                links: Vec::new(),
            });
        }
    };
    // Sidewalk end points per (road, at_to): (right side, left side) facing away from the node.
    let mut side_ends: HashMap<(usize, bool), (Vec2, Vec2)> = HashMap::new();
    for (ri, r) in roads.iter().enumerate() {
        if !r.spec.sidewalk {
            continue;
        }
        // Forward lanes lie right of the reference line, backward lanes left of it, so a
        // one-way road's sidewalks sit at different distances on its two sides.
        let off_right = r.nf as f32 * r.width + SIDEWALK_GAP;
        let off_left = r.nb as f32 * r.width + SIDEWALK_GAP;
        let (Some(right), Some(left)) =
            (trimmed[ri].offset(-off_right), trimmed[ri].offset(off_left))
        else {
            continue;
        };
        let (rp, lp) = (right.points(), left.points());
        // At the from end, facing away from the node is the from→to direction.
        side_ends.insert((ri, false), (rp[0], lp[0]));
        side_ends.insert(
            (ri, true),
            (*lp.last().unwrap_or(&lp[0]), *rp.last().unwrap_or(&rp[0])),
        );
        push(parts, right.points().to_vec(), false);
        push(parts, left.points().to_vec(), false);
    }
    for ni in 0..spec.node.len() {
        if kinds[ni] != NodeKind::Junction {
            continue;
        }
        let p = node_pos[ni];
        let mut around: Vec<(f32, End, (Vec2, Vec2))> = ends[ni]
            .iter()
            .filter_map(|e| {
                let se = *side_ends.get(&(e.road, e.at_to))?;
                let mid = (se.0 + se.1) * 0.5;
                Some(((mid - p).to_angle(), *e, se))
            })
            .collect();
        around.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, _, (r, l)) in &around {
            push(parts, vec![*r, *l], true);
        }
        if around.len() >= 2 {
            for k in 0..around.len() {
                let (_, _, (_, l)) = around[k];
                let (_, _, (r, _)) = around[(k + 1) % around.len()];
                push(parts, vec![l, r], false);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STRAIGHT: &str = r#"
name = "straight"
[[node]]
id = "a"
x = 0.0
y = 0.0
[[node]]
id = "b"
x = 100.0
y = 0.0
[[road]]
id = "r"
from = "a"
to = "b"
lanes_forward = 2
lanes_backward = 0
"#;

    #[test]
    fn straight_road_known_geometry() {
        let g = build_town(STRAIGHT, "straight.toml").unwrap();
        assert_eq!(g.lanes.len(), 2);
        let f0 = &g.lanes[0];
        let f1 = &g.lanes[1];
        assert_eq!(f0.name, "r:f0");
        for p in f0.centre.points() {
            assert!((p.y + 5.25).abs() < 1e-4, "{p}");
        }
        for p in f1.centre.points() {
            assert!((p.y + 1.75).abs() < 1e-4, "{p}");
        }
        assert_eq!(f0.left_boundary, BoundaryKind::Broken);
        assert_eq!(f1.right_boundary, BoundaryKind::Broken);
        assert_eq!(f0.right_boundary, BoundaryKind::Solid);
        assert_eq!(f1.left_boundary, BoundaryKind::Solid);
        assert_eq!(f0.left_neighbour, Some(1));
        assert_eq!(f1.right_neighbour, Some(0));
        assert!((f0.length() - 100.0).abs() < 1e-3);
    }

    #[test]
    fn continuation_joins_lanes_exactly() {
        let src = r#"
name = "bend"
[[node]]
id = "a"
x = 0.0
y = 0.0
[[node]]
id = "b"
x = 50.0
y = 0.0
[[node]]
id = "c"
x = 80.0
y = 40.0
[[road]]
id = "r1"
from = "a"
to = "b"
[[road]]
id = "r2"
from = "c"
to = "b"
"#;
        let g = build_town(src, "bend.toml").unwrap();
        assert!(g.junctions.is_empty());
        for l in &g.lanes {
            for &s in &l.successors {
                let end = *l.centre.points().last().unwrap();
                let start = g.lanes[s as usize].centre.points()[0];
                assert!(
                    end.distance(start) < 1e-3,
                    "{} -> {}",
                    l.name,
                    g.lanes[s as usize].name
                );
            }
        }
        // r1:f0 continues into r2:b0 (r2 runs c→b, so its backward lanes leave b).
        let f0 = g.lanes.iter().position(|l| l.name == "r1:f0").unwrap();
        assert_eq!(g.lanes[g.lanes[f0].successors[0] as usize].name, "r2:b0");
    }

    #[test]
    fn t_junction_turning_rules() {
        let src = r#"
name = "t"
[[node]]
id = "w"
x = -100.0
y = 0.0
[[node]]
id = "e"
x = 100.0
y = 0.0
[[node]]
id = "s"
x = 0.0
y = -100.0
[[node]]
id = "j"
x = 0.0
y = 0.0
control = "stop"
[[road]]
id = "main_w"
from = "w"
to = "j"
lanes_forward = 2
lanes_backward = 2
priority = 1
[[road]]
id = "main_e"
from = "j"
to = "e"
lanes_forward = 2
lanes_backward = 2
priority = 1
[[road]]
id = "side"
from = "s"
to = "j"
"#;
        let g = build_town(src, "t.toml").unwrap();
        assert_eq!(g.junctions.len(), 1);
        let name = |id: LaneId| g.lanes[id as usize].name.clone();
        let conns: Vec<String> = g.junctions[0].connectors.iter().map(|&c| name(c)).collect();
        // Straight on the main road lane by lane, right turn from the rightmost lane only.
        assert!(conns.contains(&"j:main_w:f0>main_e:f0".to_string()));
        assert!(conns.contains(&"j:main_w:f1>main_e:f1".to_string()));
        assert!(conns.contains(&"j:main_w:f0>side:b0".to_string()));
        assert!(!conns.contains(&"j:main_w:f1>side:b0".to_string()));
        // Left turn from the leftmost westbound lane into the side road.
        assert!(conns.contains(&"j:main_e:b1>side:b0".to_string()));
        // The side road: right into main_e:f0, left into main_w:b1, with a stop sign.
        assert!(conns.contains(&"j:side:f0>main_e:f0".to_string()));
        assert!(conns.contains(&"j:side:f0>main_w:b1".to_string()));
        let side = g.lanes.iter().find(|l| l.name == "side:f0").unwrap();
        assert!(side.stop_sign.is_some());
        assert_eq!(g.stop_signs.len(), 1);
        for &c in &g.junctions[0].connectors {
            let l = &g.lanes[c as usize];
            assert_eq!(
                l.yields,
                l.name.starts_with("j:side") || l.name.contains("main_e:b1>side")
            );
        }
        // No U-turns.
        assert!(!conns.iter().any(|c| c.contains("main_w:f0>main_w")));
    }

    #[test]
    fn bad_inputs_are_named_errors() {
        let e = build_town("name = \"x\"\n[[node]\n", "bad.toml").unwrap_err();
        assert!(matches!(e, SpecError::Toml { line: 2, .. }), "{e}");
        let e = build_town(
            &STRAIGHT.replace("lanes_backward = 0", "lanes_backward = 0\ncolour = 1"),
            "k.toml",
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("k.toml") && e.to_string().contains("colour"),
            "{e}"
        );
        let e = build_town(&STRAIGHT.replace("to = \"b\"", "to = \"zz\""), "u.toml").unwrap_err();
        assert!(
            e.to_string().contains("road 'r'") && e.to_string().contains("'zz'"),
            "{e}"
        );
        let e = build_town(
            &STRAIGHT.replace("lanes_forward = 2", "lanes_forward = 0"),
            "z.toml",
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("z.toml: road 'r'") && e.to_string().contains("zero"),
            "{e}"
        );
        let e = build_town(&STRAIGHT.replace("x = 100.0", "x = 0.0"), "d.toml").unwrap_err();
        assert!(
            e.to_string().contains("road 'r'") && e.to_string().contains("degenerate"),
            "{e}"
        );
        let dup = format!("{STRAIGHT}\n[[road]]\nid = \"r\"\nfrom = \"a\"\nto = \"b\"\n");
        let e = build_town(&dup, "dup.toml").unwrap_err();
        assert!(e.to_string().contains("duplicate road id"), "{e}");
    }

    #[test]
    fn rounded_corner_is_smooth() {
        let pts = round_corners(
            &[Vec2::ZERO, Vec2::new(100.0, 0.0), Vec2::new(100.0, 100.0)],
            20.0,
        );
        let pl = Polyline::new(pts).unwrap();
        // A quarter circle of radius 20 replaces 40 m of the corner.
        let expect = 200.0 - 40.0 + std::f32::consts::FRAC_PI_2 * 20.0;
        assert!((pl.length() - expect).abs() < 0.3, "{}", pl.length());
    }
}
