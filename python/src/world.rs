//! The settings of an environment, checked once at construction, and the town they run in.
//!
//! Every keyword argument of the Python classes arrives here as a loosely typed value and leaves
//! as a [`World`]: the lane graph (shared by every environment of a vector, so the town's BEV
//! raster is built once), the fixed route if one was asked for, and the scenario settings. Each
//! problem is raised as the Python exception a Python user expects (`ValueError` for a bad
//! value, `FileNotFoundError` for a missing network file), with the argument and the value
//! named, so that a typo fails at construction rather than at the first reset.

use std::path::Path;
use std::sync::Arc;

use pyo3::exceptions::{PyFileNotFoundError, PyValueError};
use pyo3::PyResult;
use sim::map::town::{default_traffic, load_embedded, EMBEDDED_TOWNS};
use sim::map::{LaneGraph, Route};
use sim::reward::TerminalReward;
use sim::rng::{self, Purpose};
use sim::weather::Weather;
use sim::{BevConfig, Scenario};

/// The largest BEV side accepted [px]: 4× the paper's, far beyond any use, but it keeps a typo
/// from allocating gigabytes per environment.
pub const MAX_BEV_SIZE: i64 = 768;

/// Random route lengths when none are given [m]: the evaluation harness's random routes.
pub const DEFAULT_ROUTE_LENGTH: (f32, f32) = (300.0, 1500.0);

/// Attempts at drawing a random route before giving up (as the evaluation harness does).
pub const ROUTE_TRIES: usize = 500;

/// The stream id of random route draws, distinct from every stream the simulator uses.
const ROUTE_STREAM_ID: u64 = 0x7079_0001;

/// The scenario settings of every episode of an environment.
#[derive(Clone, Debug)]
pub struct Settings {
    /// The fixed route, or `None` for a random route of [`Settings::route_length`] per episode.
    pub route: Option<Route>,
    /// Bounds of a random route's length [m].
    pub route_length: (f32, f32),
    /// Background vehicles.
    pub vehicles: usize,
    /// Walkers.
    pub walkers: usize,
    /// Weather.
    pub weather: Weather,
    /// The BEV's size.
    pub bev: BevConfig,
    /// Optional step limit.
    pub max_steps: Option<u32>,
    /// The reward's terminal term.
    pub terminal_reward: TerminalReward,
}

/// A town and the settings of the episodes driven in it.
pub struct World {
    /// The town's name (an embedded town's, or the network's as SUMO names it).
    pub town: String,
    /// The lane graph, shared by every environment built on this world.
    pub graph: Arc<LaneGraph>,
    /// The scenario settings.
    pub settings: Settings,
}

/// The arguments of a world as Python passed them, before any check.
pub struct WorldArgs<'a> {
    /// An embedded town's name or a path to a SUMO `.net.xml` file.
    pub town: &'a str,
    /// A fixed route's index, or `None`.
    pub route: Option<i64>,
    /// Random route length bounds [m].
    pub route_length: (f64, f64),
    /// Background vehicles, or `None` for the town's default.
    pub vehicles: Option<i64>,
    /// Walkers, or `None` for the town's default.
    pub walkers: Option<i64>,
    /// A weather name, e.g. `ClearNoon`.
    pub weather: &'a str,
    /// The BEV's side [px].
    pub bev_size: i64,
    /// Optional step limit.
    pub max_steps: Option<i64>,
    /// `"roach"` or `"none"`.
    pub terminal_reward: &'a str,
}

fn bad(msg: String) -> pyo3::PyErr {
    PyValueError::new_err(msg)
}

/// Whether `town` names a file rather than an embedded town.
fn looks_like_path(town: &str) -> bool {
    town.ends_with(".xml") || town.contains('/') || town.contains(std::path::MAIN_SEPARATOR)
}

/// Loads `town`: an embedded town (its graph and fixed routes' specs) or a SUMO network.
fn load_town(town: &str) -> PyResult<(String, LaneGraph, Option<sim::map::town::Town>)> {
    if !looks_like_path(town) {
        return match load_embedded(town) {
            Ok(t) => Ok((town.to_string(), t.graph.clone(), Some(t))),
            Err(sim::map::town::TownError::Unknown { .. }) => Err(bad(format!(
                "town={town:?}: unknown town; the embedded towns are {}, or pass the path of a \
                 SUMO .net.xml file",
                EMBEDDED_TOWNS.join(", ")
            ))),
            Err(e) => Err(bad(format!("town={town:?}: {e}"))),
        };
    }
    let path = Path::new(town);
    if !path.is_file() {
        return Err(PyFileNotFoundError::new_err(format!(
            "town={town:?}: no such SUMO network file"
        )));
    }
    let graph = sim::map::sumo::load_net(path).map_err(|e| bad(format!("town={town:?}: {e}")))?;
    Ok((graph.name.clone(), graph, None))
}

fn count(name: &str, v: Option<i64>, default: usize) -> PyResult<usize> {
    match v {
        None => Ok(default),
        Some(n) if (0..=10_000).contains(&n) => Ok(n as usize),
        Some(n) => Err(bad(format!("{name}={n}: must be between 0 and 10000"))),
    }
}

impl World {
    /// Checks `a` and loads the town.
    pub fn new(a: &WorldArgs) -> PyResult<World> {
        let weather = Weather::parse(a.weather).ok_or_else(|| {
            let names: Vec<String> = Weather::ALL.iter().map(|w| format!("{w:?}")).collect();
            bad(format!(
                "weather={:?}: unknown weather; one of {}",
                a.weather,
                names.join(", ")
            ))
        })?;
        if !(16..=MAX_BEV_SIZE).contains(&a.bev_size) {
            return Err(bad(format!(
                "bev_size={}: must be between 16 and {MAX_BEV_SIZE} pixels",
                a.bev_size
            )));
        }
        let max_steps = match a.max_steps {
            None => None,
            Some(m) if (1..=u32::MAX as i64).contains(&m) => Some(m as u32),
            Some(m) => return Err(bad(format!("max_steps={m}: must be a positive integer"))),
        };
        let terminal_reward = match a.terminal_reward.to_ascii_lowercase().as_str() {
            "roach" => TerminalReward::Roach,
            "none" => TerminalReward::None,
            _ => {
                return Err(bad(format!(
                    "terminal_reward={:?}: must be \"roach\" (Roach's RL terminal term) or \
                     \"none\" (the leaderboard's, no terminal term)",
                    a.terminal_reward
                )))
            }
        };
        let (lo, hi) = a.route_length;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
            return Err(bad(format!(
                "route_length=({lo}, {hi}): must be two finite lengths in metres with \
                 0 < min <= max"
            )));
        }
        let (town, graph, embedded) = load_town(a.town)?;
        let (dv, dw) = default_traffic(&town);
        let vehicles = count("vehicles", a.vehicles, dv)?;
        let walkers = count("walkers", a.walkers, dw)?;
        let route = match a.route {
            None => None,
            Some(i) => {
                let n = embedded.as_ref().map_or(0, |t| t.routes.len());
                if n == 0 {
                    return Err(bad(format!(
                        "route={i}: town {:?} has no fixed routes (an imported network); leave \
                         route=None for random routes of route_length metres",
                        a.town
                    )));
                }
                if !(0..n as i64).contains(&i) {
                    return Err(bad(format!(
                        "route={i}: town {:?} has routes 0 to {}",
                        a.town,
                        n - 1
                    )));
                }
                let t = embedded.as_ref().expect("checked above");
                Some(
                    t.plan(i as usize)
                        .map_err(|e| bad(format!("route={i} of town {:?}: {e}", a.town)))?,
                )
            }
        };
        let world = World {
            town,
            graph: Arc::new(graph),
            settings: Settings {
                route,
                route_length: (lo as f32, hi as f32),
                vehicles,
                walkers,
                weather,
                bev: BevConfig::new(a.bev_size as usize),
                max_steps,
                terminal_reward,
            },
        };
        if world.settings.route.is_none() {
            // One draw now, so that a network too small for the lengths fails here, not in the
            // middle of a run.
            world.route_for(0).map_err(bad)?;
        }
        Ok(world)
    }

    /// The route of the episode with seed `seed`: the fixed one, or a random one drawn from a
    /// stream of the seed.
    pub fn route_for(&self, seed: u64) -> Result<Route, String> {
        if let Some(r) = &self.settings.route {
            return Ok(r.clone());
        }
        let (lo, hi) = self.settings.route_length;
        let mut rng = rng::stream(seed, Purpose::External, ROUTE_STREAM_ID);
        self.graph
            .random_route(&mut rng, lo, hi, ROUTE_TRIES)
            .ok_or_else(|| {
                format!(
                    "route_length=({lo}, {hi}): no route of that length found in town {:?} \
                     after {ROUTE_TRIES} tries",
                    self.town
                )
            })
    }

    /// The scenario of the episode with seed `seed`.
    pub fn scenario(&self, seed: u64) -> Result<Scenario, String> {
        let s = &self.settings;
        let mut sc = Scenario::new(
            self.route_for(seed)?,
            s.weather,
            s.vehicles,
            s.walkers,
            seed,
        );
        sc.bev = Some(s.bev);
        sc.max_steps = s.max_steps;
        sc.terminal_reward = s.terminal_reward;
        Ok(sc)
    }
}
