//! SUMO network import: `.net.xml` files (CARLA's towns, anything netconvert writes) into a
//! [`LaneGraph`].
//!
//! # Mapping
//!
//! SUMO's coordinates are already a right-handed metric frame (x east, y north) with the
//! `<location netOffset>` applied, so shapes are used as they are; a z coordinate is dropped.
//!
//! * **Lanes.** Every `<lane>` of a normal `<edge>` (no `function`, or `function="normal"`)
//!   that passenger cars may use becomes a [`Lane`]; its `shape` is the centre line. Width is
//!   the lane's `width`, else its edge `<type>`'s, else SUMO's default 3.2 m; the speed limit
//!   is the lane's `speed`, else the type's, else 13.89 m/s. Whether cars may use a lane is
//!   decided by `allow` (must name `passenger` or `all`) or else `disallow` (must not), on the
//!   lane or else on its type; sidewalks, bike lanes and shoulders (`allow="emergency
//!   authority"`) are therefore not driving lanes.
//! * **Lane changes.** SUMO allows lane changes between adjacent lanes of one edge, so lane
//!   `i` gets lane `i + 1` of the same edge as its left neighbour and lane `i − 1` as its right
//!   neighbour (index 0 is the rightmost), when both are driving lanes. A boundary with a
//!   neighbour is [`BoundaryKind::Broken`], one without (road edge, median, or a non-driving
//!   lane next to it) is [`BoundaryKind::Solid`]. SUMO's per-lane `changeLeft`/`changeRight`
//!   restrictions are not read.
//! * **Junction connectors.** Lanes of `function="internal"` edges are connectors:
//!   `junction` set, no boundaries, no neighbours (the planner does not change lanes inside
//!   junctions). The owning junction is the non-internal `<junction>` whose `intLanes` lists
//!   the lane; if none does, the id rule (`:103_4_0` → edge `:103_4` → junction `103`) is the
//!   fallback. `<junction type="internal">` elements (SUMO's waiting points inside big
//!   junctions) list the lanes they *conflict* with, not lanes they own, so they are skipped.
//! * **Successors.** Each `<connection>` links its from-lane to its `via` lane, or directly to
//!   the to-lane when it has no `via`. SUMO chains split internal lanes with connections of
//!   their own (`from=":110_1" via=":110_6_0"`), so a via lane is linked on to the to-lane only
//!   when no connection leaves it (hand-written nets often omit those).
//! * **Degenerate lanes.** netconvert writes internal (and some normal) lanes from OpenDRIVE
//!   with two identical points (`length="0.10"`). They are padded to a 0.1 m segment centred
//!   on the point, along the heading of a predecessor's end (else a successor's start, else
//!   +x), rather than spliced out: padding keeps the connector, its junction and its signal,
//!   so stop lines and red-light checks stay intact. A normal lane whose shape has fewer than
//!   two points is an error (there is no position to pad around in the source's intent).
//! * **Signals.** Each `<tlLogic>` becomes a [`LightGroup`] (phase states through
//!   [`LightState::from_sumo`], `offset` as is); only the first programme of an id is used
//!   (netconvert writes one). A connection with `tl` and `linkIndex` puts a [`SignalLink`] on
//!   its via lane, the connector it enters; a connection without `via` has no connector to
//!   carry the signal and its signal is dropped.
//! * **Right of way.** A connection `state` of `m` (minor), `s` (stop), `w` (all-way stop)
//!   or `o` (the minor links of a signalised junction, which yield when the lights are off
//!   and on permissive green) makes its via lane yield. `s` and `w` also put a [`StopSign`] on
//!   the from-lane, its zone covering the lane's last 4 m at lane width.
//! * **Junctions.** Each non-internal `<junction>` becomes a [`Junction`] (its `shape` is the
//!   polygon), except `dead_end`s without internal lanes. Control: `traffic_light*` →
//!   [`JunctionControl::TrafficLight`], `priority_stop` → `Stop`, `allway_stop` →
//!   `AllWayStop`, and `priority`, `right_before_left`, `left_before_right`, `zipper`,
//!   `unregulated` and anything else → `Priority` (the connection states already carry who
//!   yields). Junctions named in a `<roundabout nodes>` become `Roundabout` unless signalised.
//! * **Walkers.** Lanes of `function="crossing"` edges become [`WalkPath`]s with `crossing`,
//!   sidewalks (pedestrian lanes of normal edges) and `walkingarea` outlines become plain
//!   paths. A net with none (CARLA's) lets [`LaneGraph::build`] derive road-edge paths.
//! * **Ignored:** `<location>`, `<type>` beyond width/speed/permissions, `<request>`,
//!   `<neigh>`, `<param>`, `<stopOffset>`, `<prohibition>`, `<tlLogic>` programmes after the
//!   first, actuated timing parameters, and any unknown element.
//!
//! Errors name the file and the element (`lane ':103_4_0'`, `connection from '-0' to '-1'`)
//! and say what is wrong; a malformed, truncated or non-UTF-8 file reports the XML position.
//! Limits keep a corrupt file from sizing anything: lane indices up to [`MAX_LANE_INDEX`],
//! each index once per edge, coordinates within ±[`super::MAX_COORDINATE`], speeds up to
//! [`super::MAX_SPEED_LIMIT`], walk paths narrower than 20 m.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use glam::Vec2;
use roxmltree::Node;

use super::{
    BoundaryKind, Junction, JunctionControl, Lane, LaneGraph, LaneId, LightGroup, LightState,
    MapError, MapParts, Phase, SignalLink, StopSign, WalkPath,
};
use crate::geom::Polyline;

/// SUMO's default lane width [m] when neither the lane nor its type gives one.
pub const DEFAULT_LANE_WIDTH: f32 = 3.2;
/// SUMO's default speed [m/s] (50 km/h) when neither the lane nor its type gives one.
pub const DEFAULT_SPEED: f32 = 13.89;
/// Length of the stop-sign trigger zone at the end of the approach lane [m].
pub const STOP_ZONE_LENGTH: f32 = 4.0;
/// Length a degenerate lane is padded to [m].
const PAD_LENGTH: f32 = 0.1;
/// The highest lane index an edge may have (SUMO numbers an edge's lanes from 0; no real road
/// comes near this, and the importer sizes a table by the highest index).
pub const MAX_LANE_INDEX: usize = 255;
/// The widest a sidewalk, crossing or walking area may be to become a walk path [m] (the lane
/// graph's limit).
const MAX_WALK_WIDTH: f32 = 20.0;

/// An error while importing a SUMO network.
#[derive(Debug, thiserror::Error)]
pub enum SumoError {
    /// The file could not be read.
    #[error("{file}: cannot read the file")]
    Io {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not well-formed XML (for example, truncated).
    #[error("{file}: XML syntax error at line {line}, column {column}: {message}")]
    Xml {
        /// The file.
        file: String,
        /// Line of the error (1-based).
        line: u32,
        /// Column of the error (1-based).
        column: u32,
        /// roxmltree's description.
        message: String,
    },
    /// An element with a missing or invalid attribute or an unknown reference.
    #[error("{file}: {element}: {problem}")]
    Invalid {
        /// The file.
        file: String,
        /// The element, e.g. `lane ':103_4_0'`.
        element: String,
        /// What is wrong.
        problem: String,
    },
    /// The imported parts did not make a valid lane graph.
    #[error("{file}: {source}")]
    Map {
        /// The file.
        file: String,
        /// The lane-graph error.
        source: MapError,
    },
}

/// Reads and imports the SUMO network at `path`.
pub fn load_net(path: &Path) -> Result<LaneGraph, SumoError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| SumoError::Io {
        file: file.clone(),
        source,
    })?;
    let xml = String::from_utf8(bytes).map_err(|e| {
        // Say where, as for any other syntax error.
        let valid = &e.as_bytes()[..e.utf8_error().valid_up_to()];
        let text = std::str::from_utf8(valid).unwrap_or_default();
        let line = text.matches('\n').count() as u32 + 1;
        let column = text.rsplit('\n').next().map_or(0, |l| l.chars().count()) as u32 + 1;
        SumoError::Xml {
            file: file.clone(),
            line,
            column,
            message: "invalid UTF-8 (a network file is UTF-8 text)".into(),
        }
    })?;
    parse_net(&xml, &file)
}

/// Imports a SUMO network from its XML text; `source_name` names it in errors and gives the
/// town name (its file stem without `.net.xml`).
pub fn parse_net(xml: &str, source_name: &str) -> Result<LaneGraph, SumoError> {
    let cx = Ctx { file: source_name };
    let doc = roxmltree::Document::parse(xml).map_err(|e| {
        let (line, column) = match e {
            roxmltree::Error::UnexpectedEndOfStream | roxmltree::Error::UnclosedRootNode => {
                // These carry no position: point at the end of the input.
                let line = xml.lines().count().max(1) as u32;
                let column = xml.lines().last().map_or(0, |l| l.chars().count()) as u32 + 1;
                (line, column)
            }
            _ => (e.pos().row, e.pos().col),
        };
        let message = match e {
            roxmltree::Error::UnexpectedEndOfStream | roxmltree::Error::UnclosedRootNode => {
                format!("{e} (is the file truncated?)")
            }
            _ => e.to_string(),
        };
        SumoError::Xml {
            file: source_name.to_string(),
            line,
            column,
            message,
        }
    })?;
    let root = doc.root_element();
    if root.tag_name().name() != "net" {
        return Err(cx.err(
            format!("element <{}>", root.tag_name().name()),
            "the root element must be <net>",
        ));
    }
    let parts = Importer::new(cx, town_name(source_name)).run(root)?;
    LaneGraph::build(parts).map_err(|source| SumoError::Map {
        file: source_name.to_string(),
        source,
    })
}

/// `dir/Town03.net.xml` → `Town03`.
fn town_name(source: &str) -> String {
    let base = source.rsplit(['/', '\\']).next().unwrap_or(source);
    let base = base
        .strip_suffix(".net.xml")
        .or_else(|| base.strip_suffix(".xml"))
        .unwrap_or(base);
    base.to_string()
}

#[derive(Clone, Copy)]
struct Ctx<'a> {
    file: &'a str,
}

impl Ctx<'_> {
    fn err(&self, element: impl Into<String>, problem: impl Into<String>) -> SumoError {
        SumoError::Invalid {
            file: self.file.to_string(),
            element: element.into(),
            problem: problem.into(),
        }
    }

    fn attr<'a>(&self, n: Node<'a, '_>, element: &str, key: &str) -> Result<&'a str, SumoError> {
        n.attribute(key)
            .ok_or_else(|| self.err(element, format!("missing attribute '{key}'")))
    }

    fn opt_f32(&self, n: Node, element: &str, key: &str) -> Result<Option<f32>, SumoError> {
        match n.attribute(key) {
            None => Ok(None),
            Some(v) => parse_f32(v).map(Some).ok_or_else(|| {
                self.err(
                    element,
                    format!("attribute '{key}' = '{v}' is not a finite number"),
                )
            }),
        }
    }

    fn index(&self, n: Node, element: &str, key: &str) -> Result<usize, SumoError> {
        let v = self.attr(n, element, key)?;
        v.trim().parse::<usize>().map_err(|_| {
            self.err(
                element,
                format!("attribute '{key}' = '{v}' is not a non-negative integer"),
            )
        })
    }

    fn shape(&self, n: Node, element: &str) -> Result<Vec<Vec2>, SumoError> {
        let v = self.attr(n, element, "shape")?;
        parse_shape(v).map_err(|p| self.err(element, format!("attribute 'shape': {p}")))
    }
}

fn parse_f32(v: &str) -> Option<f32> {
    v.trim().parse::<f32>().ok().filter(|x| x.is_finite())
}

/// Parses `"x,y[,z] x,y[,z] ..."`.
fn parse_shape(v: &str) -> Result<Vec<Vec2>, String> {
    v.split_whitespace()
        .map(|pt| {
            let mut it = pt.split(',');
            let x = it.next().and_then(parse_f32);
            let y = it.next().and_then(parse_f32);
            match (x, y) {
                (Some(x), Some(y)) => Ok(Vec2::new(x, y)),
                _ => Err(format!("'{pt}' is not a point 'x,y[,z]'")),
            }
        })
        .collect()
}

/// Whether a SUMO permission pair lets passenger cars use a lane.
fn allows_passenger(allow: Option<&str>, disallow: Option<&str>) -> Option<bool> {
    let names = |s: &str| s.split_whitespace().any(|c| c == "passenger" || c == "all");
    match (allow, disallow) {
        (Some(a), _) => Some(names(a)),
        (None, Some(d)) => Some(!names(d)),
        (None, None) => None,
    }
}

/// Whether a permission pair lets pedestrians use a lane.
fn allows_pedestrian(allow: Option<&str>, disallow: Option<&str>) -> bool {
    let names = |s: &str| {
        s.split_whitespace()
            .any(|c| c == "pedestrian" || c == "all")
    };
    match (allow, disallow) {
        (Some(a), _) => names(a),
        (None, Some(d)) => !names(d),
        (None, None) => true,
    }
}

#[derive(Default)]
struct EdgeType<'a> {
    width: Option<f32>,
    speed: Option<f32>,
    allow: Option<&'a str>,
    disallow: Option<&'a str>,
}

/// A driving lane as read, before its polyline is made.
struct RawLane<'a> {
    id: &'a str,
    points: Vec<Vec2>,
    width: f32,
    speed: f32,
    internal: bool,
    successors: Vec<usize>,
    signal: Option<SignalLink>,
    yields: bool,
    stop_sign: bool,
}

/// What a SUMO lane id stands for.
#[derive(Clone, Copy)]
enum LaneRef {
    /// A driving lane: index into the raw lanes.
    Driving(usize),
    /// A lane cars cannot use (sidewalk, crossing, ...): connections to it are dropped.
    Other,
}

struct Importer<'a> {
    cx: Ctx<'a>,
    name: String,
    raw: Vec<RawLane<'a>>,
    /// SUMO lane id → what it is.
    lane_ids: HashMap<&'a str, LaneRef>,
    /// SUMO edge id → lane ids by index (`None` for a missing index).
    edges: HashMap<&'a str, Vec<Option<&'a str>>>,
    /// Normal edges' driving lanes by index, for neighbours: (edge lanes by index).
    normal_edges: Vec<Vec<Option<usize>>>,
    walk_paths: Vec<WalkPath>,
}

impl<'a> Importer<'a> {
    fn new(cx: Ctx<'a>, name: String) -> Self {
        Self {
            cx,
            name,
            raw: Vec::new(),
            lane_ids: HashMap::new(),
            edges: HashMap::new(),
            normal_edges: Vec::new(),
            walk_paths: Vec::new(),
        }
    }

    fn run(mut self, root: Node<'a, '_>) -> Result<MapParts, SumoError> {
        let cx = self.cx;
        let types = self.read_types(root)?;
        for edge in root.children().filter(|n| n.has_tag_name("edge")) {
            self.read_edge(edge, &types)?;
        }
        let (junctions, lane_junction) = self.read_junctions(root)?;
        let (light_groups, group_ids) = self.read_light_groups(root)?;
        self.read_connections(root, &group_ids)?;

        // Polylines, padding degenerate lanes.
        let mut centres = Vec::with_capacity(self.raw.len());
        for i in 0..self.raw.len() {
            centres.push(self.centre(i)?);
        }

        let mut lanes: Vec<Lane> = Vec::with_capacity(self.raw.len());
        let mut junctions = junctions;
        let mut stop_signs = Vec::new();
        for (i, (r, centre)) in self.raw.iter().zip(centres).enumerate() {
            let junction = if r.internal {
                let j = lane_junction
                    .get(r.id)
                    .copied()
                    .or_else(|| junction_by_id_rule(r.id, &junctions));
                let j = j.ok_or_else(|| {
                    cx.err(
                        format!("lane '{}'", r.id),
                        "internal lane belongs to no junction (no <junction intLanes> lists it)",
                    )
                })?;
                junctions[j].0.connectors.push(i as LaneId);
                Some(j as u32)
            } else {
                None
            };
            let stop_sign = if r.stop_sign {
                stop_signs.push(stop_zone(i as LaneId, &centre, r.width));
                Some((stop_signs.len() - 1) as u32)
            } else {
                None
            };
            let boundary = if r.internal {
                BoundaryKind::None
            } else {
                BoundaryKind::Solid
            };
            lanes.push(Lane {
                name: r.id.to_string(),
                centre,
                width: r.width,
                left_boundary: boundary,
                right_boundary: boundary,
                speed_limit: r.speed,
                successors: r.successors.iter().map(|&s| s as LaneId).collect(),
                predecessors: Vec::new(),
                left_neighbour: None,
                right_neighbour: None,
                junction,
                signal: r.signal,
                yields: r.yields,
                stop_sign,
                conflicts: Vec::new(),
            });
        }
        for edge in &self.normal_edges {
            for (k, lane) in edge.iter().enumerate() {
                let Some(l) = *lane else { continue };
                let left = edge.get(k + 1).copied().flatten();
                let right = if k > 0 { edge[k - 1] } else { None };
                let lane = &mut lanes[l];
                lane.left_neighbour = left.map(|x| x as LaneId);
                lane.right_neighbour = right.map(|x| x as LaneId);
                if left.is_some() {
                    lane.left_boundary = BoundaryKind::Broken;
                }
                if right.is_some() {
                    lane.right_boundary = BoundaryKind::Broken;
                }
            }
        }
        Ok(MapParts {
            name: self.name,
            lanes,
            junctions: junctions.into_iter().map(|(j, _)| j).collect(),
            light_groups,
            stop_signs,
            walk_paths: self.walk_paths,
        })
    }

    fn read_types(&self, root: Node<'a, '_>) -> Result<HashMap<&'a str, EdgeType<'a>>, SumoError> {
        let mut types = HashMap::new();
        for t in root.children().filter(|n| n.has_tag_name("type")) {
            let id = self.cx.attr(t, "element <type>", "id")?;
            let el = format!("type '{id}'");
            types.insert(
                id,
                EdgeType {
                    width: self.cx.opt_f32(t, &el, "width")?.filter(|w| *w > 0.0),
                    speed: self.cx.opt_f32(t, &el, "speed")?,
                    allow: t.attribute("allow"),
                    disallow: t.attribute("disallow"),
                },
            );
        }
        Ok(types)
    }

    fn read_edge(
        &mut self,
        edge: Node<'a, '_>,
        types: &HashMap<&'a str, EdgeType<'a>>,
    ) -> Result<(), SumoError> {
        let cx = self.cx;
        let id = cx.attr(edge, "element <edge>", "id")?;
        let function = edge.attribute("function").unwrap_or("normal");
        let no_type = EdgeType::default();
        let ty = edge
            .attribute("type")
            .and_then(|t| types.get(t))
            .unwrap_or(&no_type);
        let mut by_index: Vec<Option<&'a str>> = Vec::new();
        let mut driving: Vec<Option<usize>> = Vec::new();
        for lane in edge.children().filter(|n| n.has_tag_name("lane")) {
            let lid = cx.attr(lane, &format!("lane of edge '{id}'"), "id")?;
            let el = format!("lane '{lid}'");
            let index = cx.index(lane, &el, "index")?;
            if index > MAX_LANE_INDEX {
                return Err(cx.err(
                    el,
                    format!("attribute 'index' = {index} is above the limit of {MAX_LANE_INDEX}"),
                ));
            }
            if by_index.len() <= index {
                by_index.resize(index + 1, None);
                driving.resize(index + 1, None);
            }
            if let Some(other) = by_index[index] {
                return Err(cx.err(
                    el,
                    format!("index {index} is also the index of lane '{other}' of edge '{id}'"),
                ));
            }
            by_index[index] = Some(lid);
            let (allow, disallow) = match (lane.attribute("allow"), lane.attribute("disallow")) {
                (None, None) => (ty.allow, ty.disallow),
                p => p,
            };
            let width = cx
                .opt_f32(lane, &el, "width")?
                .filter(|w| *w > 0.0)
                .or(ty.width)
                .unwrap_or(DEFAULT_LANE_WIDTH);
            let is_road = matches!(function, "normal" | "internal");
            let cars = is_road && allows_passenger(allow, disallow).unwrap_or(true);
            let lane_ref = if cars {
                let points = cx.shape(lane, &el)?;
                if function == "normal" && points.len() < 2 {
                    return Err(cx.err(
                        el,
                        format!(
                            "shape has {} point(s); a lane needs at least 2",
                            points.len()
                        ),
                    ));
                }
                if points.is_empty() {
                    return Err(cx.err(el, "shape has no points"));
                }
                let speed = cx
                    .opt_f32(lane, &el, "speed")?
                    .or(ty.speed)
                    .unwrap_or(DEFAULT_SPEED);
                self.raw.push(RawLane {
                    id: lid,
                    points,
                    width,
                    speed,
                    internal: function == "internal",
                    successors: Vec::new(),
                    signal: None,
                    yields: false,
                    stop_sign: false,
                });
                driving[index] = Some(self.raw.len() - 1);
                LaneRef::Driving(self.raw.len() - 1)
            } else {
                let walk = match function {
                    "crossing" => Some(true),
                    "walkingarea" => Some(false),
                    "normal" if allows_pedestrian(allow, disallow) => Some(false),
                    _ => None,
                };
                if let Some(crossing) = walk {
                    // A walk lane's shape must read like any other (a degenerate one, as
                    // netconvert writes for some walking areas, is skipped), and its width
                    // must suit a walk path.
                    let line = match lane.attribute("shape") {
                        Some(_) => Polyline::new(cx.shape(lane, &el)?),
                        None => None,
                    };
                    if width >= MAX_WALK_WIDTH {
                        return Err(cx.err(
                            el,
                            format!(
                                "width {width} m is too wide for a walk path (at most {MAX_WALK_WIDTH} m)"
                            ),
                        ));
                    }
                    if let Some(line) = line {
                        if !line.points().iter().all(|p| super::spec::in_range(*p)) {
                            return Err(cx.err(
                                el,
                                format!(
                                    "attribute 'shape': a point is not within ±{} m",
                                    super::MAX_COORDINATE
                                ),
                            ));
                        }
                        self.walk_paths.push(WalkPath {
                            line,
                            width,
                            crossing,
                            links: Vec::new(),
                        });
                    }
                }
                LaneRef::Other
            };
            if self.lane_ids.insert(lid, lane_ref).is_some() {
                return Err(cx.err(el, "duplicate lane id"));
            }
        }
        if function == "normal" {
            self.normal_edges.push(driving);
        }
        if self.edges.insert(id, by_index).is_some() {
            return Err(cx.err(format!("edge '{id}'"), "duplicate edge id"));
        }
        Ok(())
    }

    /// Junction entries with their SUMO ids, and internal lane id → junction index.
    #[allow(clippy::type_complexity)]
    fn read_junctions(
        &self,
        root: Node<'a, '_>,
    ) -> Result<(Vec<(Junction, &'a str)>, HashMap<&'a str, usize>), SumoError> {
        let cx = self.cx;
        let roundabout: HashSet<&str> = root
            .children()
            .filter(|n| n.has_tag_name("roundabout"))
            .filter_map(|n| n.attribute("nodes"))
            .flat_map(|s| s.split_whitespace())
            .collect();
        let mut out = Vec::new();
        let mut lane_junction = HashMap::new();
        for j in root.children().filter(|n| n.has_tag_name("junction")) {
            let id = cx.attr(j, "element <junction>", "id")?;
            let el = format!("junction '{id}'");
            let ty = j.attribute("type").unwrap_or("priority");
            let int_lanes: Vec<&str> = j
                .attribute("intLanes")
                .map(|s| s.split_whitespace().collect())
                .unwrap_or_default();
            if ty == "internal" || (ty == "dead_end" && int_lanes.is_empty()) {
                continue;
            }
            let polygon = match j.attribute("shape") {
                Some(_) => cx.shape(j, &el)?,
                None => Vec::new(),
            };
            let control = if ty.starts_with("traffic_light") {
                JunctionControl::TrafficLight
            } else if roundabout.contains(id) {
                JunctionControl::Roundabout
            } else {
                match ty {
                    "priority_stop" => JunctionControl::Stop,
                    "allway_stop" => JunctionControl::AllWayStop,
                    _ => JunctionControl::Priority,
                }
            };
            let index = out.len();
            for l in int_lanes {
                lane_junction.insert(l, index);
            }
            out.push((
                Junction {
                    name: id.to_string(),
                    polygon,
                    connectors: Vec::new(),
                    control,
                },
                id,
            ));
        }
        Ok((out, lane_junction))
    }

    #[allow(clippy::type_complexity)]
    fn read_light_groups(
        &self,
        root: Node<'a, '_>,
    ) -> Result<(Vec<LightGroup>, HashMap<&'a str, u32>), SumoError> {
        let cx = self.cx;
        let mut groups = Vec::new();
        let mut ids = HashMap::new();
        for t in root.children().filter(|n| n.has_tag_name("tlLogic")) {
            let id = cx.attr(t, "element <tlLogic>", "id")?;
            if ids.contains_key(id) {
                continue;
            }
            let el = format!("tlLogic '{id}'");
            let offset = cx.opt_f32(t, &el, "offset")?.unwrap_or(0.0);
            let mut phases = Vec::new();
            for (k, p) in t.children().filter(|n| n.has_tag_name("phase")).enumerate() {
                let pel = format!("phase {k} of tlLogic '{id}'");
                let duration = cx
                    .opt_f32(p, &pel, "duration")?
                    .ok_or_else(|| cx.err(&pel, "missing attribute 'duration'"))?;
                let state = cx.attr(p, &pel, "state")?;
                let states = state
                    .chars()
                    .map(|c| {
                        LightState::from_sumo(c).ok_or_else(|| {
                            cx.err(&pel, format!("unknown signal state '{c}' in '{state}'"))
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                phases.push(Phase { duration, states });
            }
            ids.insert(id, groups.len() as u32);
            groups.push(LightGroup {
                name: id.to_string(),
                phases,
                offset,
            });
        }
        Ok((groups, ids))
    }

    /// The lane `edge`_`index` as a driving-lane index, `None` for non-driving lanes.
    fn lane_of(
        &self,
        edge: &str,
        index: usize,
        el: &str,
        role: &str,
    ) -> Result<Option<usize>, SumoError> {
        let lanes = self.edges.get(edge).ok_or_else(|| {
            self.cx
                .err(el, format!("{role} refers to unknown edge '{edge}'"))
        })?;
        let id = lanes.get(index).copied().flatten().ok_or_else(|| {
            self.cx.err(
                el,
                format!("{role} lane {index} does not exist on edge '{edge}'"),
            )
        })?;
        Ok(match self.lane_ids[id] {
            LaneRef::Driving(i) => Some(i),
            LaneRef::Other => None,
        })
    }

    fn read_connections(
        &mut self,
        root: Node<'a, '_>,
        group_ids: &HashMap<&'a str, u32>,
    ) -> Result<(), SumoError> {
        let cx = self.cx;
        struct Conn {
            from: Option<usize>,
            to: Option<usize>,
            via: Option<usize>,
            has_via: bool,
            signal: Option<SignalLink>,
            state: char,
        }
        let mut conns = Vec::new();
        for c in root.children().filter(|n| n.has_tag_name("connection")) {
            let from_e = cx.attr(c, "element <connection>", "from")?;
            let to_e = cx.attr(c, &format!("connection from '{from_e}'"), "to")?;
            let el = format!("connection from '{from_e}' to '{to_e}'");
            let from = self.lane_of(from_e, cx.index(c, &el, "fromLane")?, &el, "from")?;
            let to = self.lane_of(to_e, cx.index(c, &el, "toLane")?, &el, "to")?;
            let via = match c.attribute("via") {
                None => None,
                Some(v) => match self.lane_ids.get(v) {
                    None => {
                        return Err(cx.err(&el, format!("via refers to unknown lane '{v}'")));
                    }
                    Some(LaneRef::Driving(i)) => Some(*i),
                    Some(LaneRef::Other) => None,
                },
            };
            let signal = match c.attribute("tl") {
                None => None,
                Some(tl) => {
                    let group = *group_ids.get(tl).ok_or_else(|| {
                        cx.err(&el, format!("tl refers to unknown tlLogic '{tl}'"))
                    })?;
                    let link = cx.index(c, &el, "linkIndex")?;
                    Some(SignalLink { group, link })
                }
            };
            let state = c.attribute("state").and_then(|s| s.chars().next());
            conns.push(Conn {
                from,
                to,
                via,
                has_via: c.attribute("via").is_some(),
                signal,
                state: state.unwrap_or('M'),
            });
        }
        let has_out: HashSet<usize> = conns.iter().filter_map(|c| c.from).collect();
        for c in &conns {
            let (Some(from), Some(to)) = (c.from, c.to) else {
                continue;
            };
            if c.has_via && c.via.is_none() {
                continue;
            }
            match c.via {
                Some(via) => {
                    self.raw[from].successors.push(via);
                    if !has_out.contains(&via) {
                        self.raw[via].successors.push(to);
                    }
                    let v = &mut self.raw[via];
                    if c.signal.is_some() && v.signal.is_none() {
                        v.signal = c.signal;
                    }
                    if matches!(c.state, 'm' | 's' | 'w' | 'o') {
                        v.yields = true;
                    }
                }
                None => self.raw[from].successors.push(to),
            }
            if matches!(c.state, 's' | 'w') && !self.raw[from].internal {
                self.raw[from].stop_sign = true;
            }
        }
        Ok(())
    }

    /// The centre polyline of raw lane `i`, padding a degenerate one.
    fn centre(&self, i: usize) -> Result<Polyline, SumoError> {
        let r = &self.raw[i];
        if let Some(pl) = Polyline::new(r.points.clone()) {
            return Ok(pl);
        }
        let p = r.points[0];
        let end_dir = |pts: &[Vec2]| {
            let n = pts.len();
            (n >= 2)
                .then(|| (pts[n - 1] - pts[n - 2]).try_normalize())
                .flatten()
        };
        let start_dir = |pts: &[Vec2]| {
            (pts.len() >= 2)
                .then(|| (pts[1] - pts[0]).try_normalize())
                .flatten()
        };
        let dir = self
            .raw
            .iter()
            .filter(|o| o.successors.contains(&i))
            .find_map(|o| end_dir(&o.points))
            .or_else(|| {
                r.successors
                    .iter()
                    .find_map(|&s| start_dir(&self.raw[s].points))
            })
            .unwrap_or(Vec2::X);
        let half = dir * (PAD_LENGTH / 2.0);
        Polyline::new(vec![p - half, p + half]).ok_or_else(|| {
            self.cx.err(
                format!("lane '{}'", r.id),
                "shape is degenerate and cannot be padded",
            )
        })
    }
}

/// `:103_4_0` → junction `103`, for internal lanes no `intLanes` lists.
fn junction_by_id_rule(lane: &str, junctions: &[(Junction, &str)]) -> Option<usize> {
    let edge = lane.strip_prefix(':')?.rsplit_once('_')?.0;
    let id = edge.rsplit_once('_')?.0;
    junctions.iter().position(|(_, j)| *j == id)
}

/// The stop-sign zone over the last [`STOP_ZONE_LENGTH`] of a lane, lane-width wide,
/// counter-clockwise from rear-right.
fn stop_zone(lane: LaneId, centre: &Polyline, width: f32) -> StopSign {
    let len = centre.length();
    let p0 = centre.point_at((len - STOP_ZONE_LENGTH).max(0.0));
    let end = centre.pose_at(len);
    let l = end.left() * (width / 2.0);
    StopSign {
        lane,
        zone: [p0 - l, end.pos - l, end.pos + l, p0 + l],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A T-less crossing: an approach with a stop sign and a minor connection.
    const STOP_NET: &str = r#"<net>
  <edge id="a" from="A" to="C"><lane id="a_0" index="0" speed="10" shape="0,0 50,0"/></edge>
  <edge id="b" from="C" to="B"><lane id="b_0" index="0" speed="10" shape="60,0 100,0"/></edge>
  <edge id=":C_0" function="internal">
    <lane id=":C_0_0" index="0" speed="5" shape="50,0 50,0"/>
  </edge>
  <junction id="C" type="priority_stop" incLanes="a_0" intLanes=":C_0_0"
            shape="50,-5 60,-5 60,5 50,5"/>
  <junction id="A" type="dead_end" incLanes="" intLanes=""/>
  <connection from="a" to="b" fromLane="0" toLane="0" via=":C_0_0" state="s"/>
</net>"#;

    #[test]
    fn stop_sign_zone_and_padded_connector() {
        let g = parse_net(STOP_NET, "stop.net.xml").unwrap();
        assert_eq!(g.name, "stop");
        assert_eq!(g.lanes.len(), 3);
        assert_eq!(g.stop_signs.len(), 1);
        let a = g.lanes.iter().position(|l| l.name == "a_0").unwrap() as u32;
        let c = g.lanes.iter().position(|l| l.name == ":C_0_0").unwrap();
        assert_eq!(g.stop_signs[0].lane, a);
        assert_eq!(g.lane(a).stop_sign, Some(0));
        let z = g.stop_signs[0].zone;
        assert!((z[0] - Vec2::new(46.0, -0.5 * DEFAULT_LANE_WIDTH)).length() < 1e-4);
        assert!((z[2] - Vec2::new(50.0, 0.5 * DEFAULT_LANE_WIDTH)).length() < 1e-4);
        // The zero-length connector is padded along the approach, keeps its junction and yields.
        let conn = &g.lanes[c];
        assert!((conn.length() - PAD_LENGTH).abs() < 1e-5);
        assert!((conn.centre.heading_at(0.0)).abs() < 1e-5);
        assert!(conn.yields && conn.junction == Some(0));
        assert_eq!(g.junctions[0].control, JunctionControl::Stop);
        assert_eq!(conn.successors.len(), 1);
    }

    #[test]
    fn permissions_and_names() {
        assert_eq!(allows_passenger(Some("pedestrian"), None), Some(false));
        assert_eq!(allows_passenger(None, Some("pedestrian tram")), Some(true));
        assert_eq!(allows_passenger(None, Some("all")), Some(false));
        assert_eq!(
            allows_passenger(Some("emergency authority"), None),
            Some(false)
        );
        assert_eq!(town_name("../maps/Town03.net.xml"), "Town03");
        assert_eq!(
            parse_shape("1,2 3.5,4,0.1").unwrap(),
            vec![Vec2::new(1.0, 2.0), Vec2::new(3.5, 4.0)]
        );
        assert!(parse_shape("1,2 x,4").is_err());
    }

    #[test]
    fn junction_id_rule() {
        let j = |n: &'static str| {
            (
                Junction {
                    name: n.into(),
                    polygon: vec![],
                    connectors: vec![],
                    control: JunctionControl::Priority,
                },
                n,
            )
        };
        let js = [j("1"), j("103"), j("35.11")];
        assert_eq!(junction_by_id_rule(":103_4_0", &js), Some(1));
        assert_eq!(junction_by_id_rule(":35.11_0_1", &js), Some(2));
        assert_eq!(junction_by_id_rule(":9_0_0", &js), None);
    }
}
