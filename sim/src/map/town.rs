//! A town: a lane graph plus its fixed evaluation routes.
//!
//! The five embedded towns live under `maps/` at the workspace root as a spec file
//! (`<name>.toml`, see [`super::spec`]) and a routes file (`<name>.routes.toml`). Both are
//! compiled into the binary with `include_str!`, so the simulator runs from any folder and
//! every run sees byte-identical maps. A routes file is a list of
//!
//! ```toml
//! [[route]]
//! name = "r00"
//! start = [12.0, -5.25]
//! start_yaw_deg = 0.0
//! end = [210.0, 101.75]
//! ```

use glam::Vec2;
use serde::Deserialize;

use super::spec::{build_town, exact, in_range, toml_error, SpecError};
use super::{LaneGraph, Route, RouteError};

/// A fixed evaluation route: where it starts (and facing which way) and where it ends.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteSpec {
    /// Route name, unique in its town.
    pub name: String,
    /// Start point [m].
    pub start: Vec2,
    /// Heading at the start [rad]; picks the lane direction.
    pub start_yaw: f32,
    /// End point [m].
    pub end: Vec2,
}

/// A drivable town.
#[derive(Clone, Debug)]
pub struct Town {
    /// The lane graph.
    pub graph: LaneGraph,
    /// The evaluation routes (empty for imported networks).
    pub routes: Vec<RouteSpec>,
}

impl Town {
    /// Plans route `index` of this town.
    pub fn plan(&self, index: usize) -> Result<Route, RouteError> {
        let r = &self.routes[index];
        self.graph.plan_route(r.start, r.start_yaw, r.end)
    }

    /// Builds a town from a spec and a routes file; the names are used in error messages.
    pub fn from_sources(
        spec_toml: &str,
        spec_name: &str,
        routes_toml: &str,
        routes_name: &str,
    ) -> Result<Self, SpecError> {
        let graph = build_town(spec_toml, spec_name)?;
        let routes = parse_routes(routes_toml, routes_name)?;
        Ok(Self { graph, routes })
    }
}

/// The embedded towns: the training towns first, the unseen test town (`gridtown`) last.
pub const EMBEDDED_TOWNS: [&str; 5] = ["hamlet", "downtown", "ringroad", "boulevard", "gridtown"];

/// The town the leaderboard trains and evaluates in.
pub const TRAINING_EVAL_TOWN: &str = "downtown";

/// The unseen test town.
pub const TEST_TOWN: &str = "gridtown";

/// Whether `name` is one of the embedded training towns (every embedded town but the test town).
pub fn is_training_town(name: &str) -> bool {
    EMBEDDED_TOWNS.contains(&name) && name != TEST_TOWN
}

/// Why an embedded town could not be loaded.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TownError {
    /// No embedded town has that name.
    #[error("unknown town '{name}'; the embedded towns are: {}", EMBEDDED_TOWNS.join(", "))]
    Unknown {
        /// The name asked for.
        name: String,
    },
    /// The town's files are faulty.
    #[error(transparent)]
    Spec(#[from] SpecError),
}

/// The embedded spec and routes sources of town `name`.
pub fn embedded_sources(name: &str) -> Option<(&'static str, &'static str)> {
    Some(match name {
        "hamlet" => (
            include_str!("../../../maps/hamlet.toml"),
            include_str!("../../../maps/hamlet.routes.toml"),
        ),
        "downtown" => (
            include_str!("../../../maps/downtown.toml"),
            include_str!("../../../maps/downtown.routes.toml"),
        ),
        "ringroad" => (
            include_str!("../../../maps/ringroad.toml"),
            include_str!("../../../maps/ringroad.routes.toml"),
        ),
        "boulevard" => (
            include_str!("../../../maps/boulevard.toml"),
            include_str!("../../../maps/boulevard.routes.toml"),
        ),
        "gridtown" => (
            include_str!("../../../maps/gridtown.toml"),
            include_str!("../../../maps/gridtown.routes.toml"),
        ),
        _ => return None,
    })
}

/// Default background traffic of a town: (vehicles, walkers). Scaled to each town's lane
/// length and character, in the spirit of Roach's per-town counts (denser in the city, more
/// vehicles on the long multi-lane roads). Other names (imported networks) get 40 / 20.
pub fn default_traffic(name: &str) -> (usize, usize) {
    match name {
        "hamlet" => (30, 30),
        "downtown" => (50, 30),
        "ringroad" => (60, 20),
        "boulevard" => (70, 30),
        "gridtown" => (50, 40),
        _ => (40, 20),
    }
}

/// Loads embedded town `name` (one of [`EMBEDDED_TOWNS`]).
pub fn load_embedded(name: &str) -> Result<Town, TownError> {
    let (spec, routes) = embedded_sources(name).ok_or_else(|| TownError::Unknown {
        name: name.to_string(),
    })?;
    Ok(Town::from_sources(
        spec,
        &format!("maps/{name}.toml"),
        routes,
        &format!("maps/{name}.routes.toml"),
    )?)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RoutesFile {
    #[serde(default)]
    route: Vec<RouteEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RouteEntry {
    name: String,
    #[serde(deserialize_with = "exact::point")]
    start: [f32; 2],
    start_yaw_deg: f32,
    #[serde(deserialize_with = "exact::point")]
    end: [f32; 2],
}

/// Parses a routes file (`[[route]]` tables with `name`, `start`, `start_yaw_deg`, `end`).
pub fn parse_routes(src: &str, file: &str) -> Result<Vec<RouteSpec>, SpecError> {
    let parsed: RoutesFile = toml::from_str(src).map_err(|e| toml_error(e, src, file))?;
    let mut out: Vec<RouteSpec> = Vec::with_capacity(parsed.route.len());
    for r in parsed.route {
        let item = format!("route '{}'", r.name);
        let bad = |problem: &str| SpecError::Invalid {
            file: file.to_string(),
            item: item.clone(),
            problem: problem.to_string(),
        };
        if out.iter().any(|o| o.name == r.name) {
            return Err(bad("duplicate route name"));
        }
        let (start, end) = (Vec2::from(r.start), Vec2::from(r.end));
        if !(start.is_finite() && end.is_finite() && r.start_yaw_deg.is_finite()) {
            return Err(bad("has a coordinate or heading that is not finite"));
        }
        if !(in_range(start) && in_range(end)) {
            return Err(bad(&format!(
                "start or end is not within ±{} m of the origin (no map reaches there)",
                super::MAX_COORDINATE
            )));
        }
        out.push(RouteSpec {
            name: r.name,
            start,
            start_yaw: r.start_yaw_deg.to_radians(),
            end,
        });
    }
    Ok(out)
}
