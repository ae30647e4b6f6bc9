//! The evaluation harness: a policy × town × weather set × route set × seeds grid, scored
//! with the CARLA leaderboard 1.0 rules ([`sim::score`]) and Roach's normalised reward.
//!
//! Conventions (the paper reports mean ± std over 3 evaluation seeds):
//! - **Seeds.** Grid seeds are evaluation seeds ([`sim::rng::evaluation_seeds`]: 1 000 001,
//!   1 000 002, ..), disjoint from the data seeds 1..=1 000 000. Each episode's seed is
//!   derived from (grid seed, route index, weather) by [`episode_seed`], so an episode's
//!   traffic does not depend on which other episodes the grid holds.
//! - **Weathers** are *cycled* over routes by default (route i gets weather i mod n), as the
//!   leaderboard pairs each route with one weather; [`WeatherPairing::Cross`] runs every route
//!   in every weather instead. The default set is the training weathers, or the test weathers
//!   in the test town.
//! - **Routes.** An embedded town's fixed routes (the first N with `--routes N`); on a SUMO
//!   network, N random routes of 300–1500 m drawn from the *first* grid seed, so that every
//!   seed drives the same route set and seeds vary only traffic, as in the embedded towns.
//! - **Traffic** is the town's [`sim::map::town::default_traffic`] unless overridden.
//! - **Reward.** Evaluation uses Roach's leaderboard terminal, which gives no terminal reward
//!   ([`TerminalReward::None`]), as MILE's and HsO-VP's normalised reward (return / steps).
//! - **Determinism.** One rayon task per episode, each with its own environment and a fresh
//!   policy; the rows are collected in grid order (seed, route, weather) whatever the thread
//!   count, and written as JSONL with serde's fixed key order and shortest round-trip floats,
//!   so 1 and N threads give byte-identical files.
//! - **Lockstep** ([`run_grid_lockstep`]): learned policies run all episodes of a grid step by
//!   step, one batched network pass per step for every running episode (a batch of 24–72
//!   observations instead of 24–72 passes of one); the batch composition depends on the grid
//!   only, so this too is thread-count independent.
//! - **Aggregates.** Per seed, the leaderboard means over that seed's routes
//!   ([`sim::score::summarise`]) and the mean normalised reward; then the mean and the sample
//!   standard deviation (n − 1; 0 for a single seed) of those per-seed values.

use std::io::Write;
use std::sync::Arc;

use anyhow::{Context, Result};
use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::infractions::{Criteria, Termination};
use sim::map::{LaneGraph, Route, Town};
use sim::policy::PolicyInput;
use sim::reward::TerminalReward;
use sim::rng::{self, Purpose};
use sim::score::{self, RouteScore};
use sim::weather::Weather;
use sim::{Env, Scenario};

use crate::policies::policy_factory;

/// Shortest random route on a SUMO network [m].
pub const RANDOM_ROUTE_MIN_M: f32 = 300.0;
/// Longest random route on a SUMO network [m].
pub const RANDOM_ROUTE_MAX_M: f32 = 1500.0;
/// Attempts per random route before giving up.
const RANDOM_ROUTE_TRIES: usize = 500;
/// Stream id of route sampling in the [`Purpose::External`] streams.
const ROUTE_STREAM_ID: u64 = 0x5_0075;

/// How weathers meet routes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeatherPairing {
    /// Route i runs in weather i mod n (the leaderboard's one weather per route).
    #[default]
    Cycle,
    /// Every route runs in every weather.
    Cross,
}

/// Parses a weather set: `training`, `test`, or a comma-separated list of preset names.
pub fn parse_weathers(spec: &str) -> Result<Vec<Weather>> {
    match spec.trim().to_ascii_lowercase().as_str() {
        "training" | "train" => return Ok(Weather::TRAINING.to_vec()),
        "test" => return Ok(Weather::TEST.to_vec()),
        _ => {}
    }
    let mut out = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let w = Weather::parse(name).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown weather '{name}'; give training, test or a comma-separated list of: {}",
                Weather::ALL.map(|w| format!("{w:?}")).join(", ")
            )
        })?;
        out.push(w);
    }
    anyhow::ensure!(!out.is_empty(), "the weather set '{spec}' is empty");
    Ok(out)
}

/// The default weather set of a town: the test weathers in the test town, else training.
pub fn default_weathers(town: &str) -> Vec<Weather> {
    if town == sim::map::town::TEST_TOWN {
        Weather::TEST.to_vec()
    } else {
        Weather::TRAINING.to_vec()
    }
}

/// One route of the route set.
#[derive(Clone, Debug)]
pub struct EvalRoute {
    /// Its name (the town's, or `random_NN`).
    pub name: String,
    /// The planned route.
    pub route: Route,
}

/// The first `n` (default all) fixed routes of an embedded town, planned.
pub fn town_routes(town: &Town, n: Option<usize>) -> Result<Vec<EvalRoute>> {
    let n = n.unwrap_or(town.routes.len());
    anyhow::ensure!(
        n <= town.routes.len(),
        "--routes {n}: the town has only {} routes",
        town.routes.len()
    );
    (0..n)
        .map(|i| {
            Ok(EvalRoute {
                name: town.routes[i].name.clone(),
                route: town
                    .plan(i)
                    .with_context(|| format!("planning route '{}'", town.routes[i].name))?,
            })
        })
        .collect()
}

/// `n` random routes of 300–1500 m on `graph`, drawn from `seed`.
pub fn random_routes(graph: &LaneGraph, n: usize, seed: u64) -> Result<Vec<EvalRoute>> {
    let mut rng = rng::stream(seed, Purpose::External, ROUTE_STREAM_ID);
    (0..n)
        .map(|i| {
            let route = graph
                .random_route(
                    &mut rng,
                    RANDOM_ROUTE_MIN_M,
                    RANDOM_ROUTE_MAX_M,
                    RANDOM_ROUTE_TRIES,
                )
                .with_context(|| {
                    format!(
                        "no route of {RANDOM_ROUTE_MIN_M}–{RANDOM_ROUTE_MAX_M} m found on '{}' after {RANDOM_ROUTE_TRIES} tries",
                        graph.name
                    )
                })?;
            Ok(EvalRoute {
                name: format!("random_{i:02}"),
                route,
            })
        })
        .collect()
}

/// What to evaluate, besides the map and its routes.
#[derive(Clone, Debug)]
pub struct EvalConfig {
    /// Registered policy name (see [`crate::policies`]).
    pub policy: String,
    /// Town name (an embedded town, or a network's name) for the rows and the traffic.
    pub town: String,
    /// The weather set.
    pub weathers: Vec<Weather>,
    /// How weathers meet routes.
    pub pairing: WeatherPairing,
    /// Grid seeds (normally [`sim::rng::evaluation_seeds`]).
    pub seeds: Vec<u64>,
    /// Background vehicles per episode.
    pub vehicles: usize,
    /// Walkers per episode.
    pub walkers: usize,
    /// Optional step limit per episode (None: the leaderboard timeout ends routes).
    pub max_steps: Option<u32>,
    /// Leaderboard criteria.
    pub criteria: Criteria,
    /// The reward's v_max and the expert's top speed [m/s] (see `sim::reward`).
    pub max_speed: f32,
    /// Observations for learned policies (BEV at this size + measurements); None for
    /// policies that read the privileged state only.
    pub bev: Option<sim::BevConfig>,
}

impl EvalConfig {
    /// A leaderboard configuration for `policy` in `town`: default weathers and traffic, the
    /// first `seeds` evaluation seeds.
    pub fn new(policy: &str, town: &str, seeds: usize) -> Self {
        let (vehicles, walkers) = sim::map::town::default_traffic(town);
        Self {
            policy: policy.to_string(),
            town: town.to_string(),
            weathers: default_weathers(town),
            pairing: WeatherPairing::Cycle,
            seeds: rng::evaluation_seeds(seeds),
            vehicles,
            walkers,
            max_steps: None,
            criteria: Criteria::default(),
            max_speed: sim::reward::V_MAX,
            bev: None,
        }
    }
}

/// One cell of the grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeTask {
    /// Grid seed.
    pub seed: u64,
    /// Route index in the route set.
    pub route: usize,
    /// Weather.
    pub weather: Weather,
}

/// The grid in its fixed order: seeds, then routes, then (with [`WeatherPairing::Cross`])
/// weathers.
pub fn grid(cfg: &EvalConfig, routes: usize) -> Vec<EpisodeTask> {
    let mut out = Vec::new();
    for &seed in &cfg.seeds {
        for route in 0..routes {
            match cfg.pairing {
                WeatherPairing::Cycle => out.push(EpisodeTask {
                    seed,
                    route,
                    weather: cfg.weathers[route % cfg.weathers.len()],
                }),
                WeatherPairing::Cross => {
                    out.extend(cfg.weathers.iter().map(|&weather| EpisodeTask {
                        seed,
                        route,
                        weather,
                    }))
                }
            }
        }
    }
    out
}

/// The episode seed of a grid cell: a mix of the grid seed, the route index and the weather.
pub fn episode_seed(seed: u64, route: usize, weather: Weather) -> u64 {
    rng::mix(rng::mix(seed) ^ rng::mix(((route as u64) << 8) | weather as u64))
}

/// One evaluated episode: the row kept for every route of every seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    /// Policy name.
    pub policy: String,
    /// Town.
    pub town: String,
    /// Route index in the route set.
    pub route: usize,
    /// Route name.
    pub route_name: String,
    /// Weather.
    pub weather: Weather,
    /// Grid seed.
    pub seed: u64,
    /// The episode's own seed ([`episode_seed`]).
    pub episode_seed: u64,
    /// Route length [m].
    pub route_length_m: f64,
    /// The leaderboard metrics and infraction counts.
    #[serde(flatten)]
    pub score: RouteScore,
    /// Why the episode ended.
    pub termination: Termination,
    /// Steps driven.
    pub steps: u32,
    /// Sum of Roach's per-step rewards (no terminal term).
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Return / steps.
    pub normalized_reward: f64,
    /// Actions that had to be clamped.
    pub clamped_actions: u32,
}

/// Makes a fresh policy for one episode (registry policies, or a learned agent's checkpoint
/// wrapped in `agent_core::SimPolicy`).
pub type DynPolicyFactory<'a> = dyn Fn() -> Result<Box<dyn sim::policy::Policy>> + Sync + 'a;

/// Runs one episode of the grid with the registered policy `cfg.policy`.
pub fn run_episode(
    graph: &Arc<LaneGraph>,
    routes: &[EvalRoute],
    cfg: &EvalConfig,
    task: EpisodeTask,
) -> Result<EpisodeRow> {
    let factory = policy_factory(&cfg.policy)?;
    run_episode_with(graph, routes, cfg, task, &|| Ok(factory()))
}

/// An episode in progress: its grid cell, environment and running totals.
struct Running {
    task: EpisodeTask,
    seed: u64,
    env: Env,
    events: Vec<sim::infractions::Infraction>,
    ret: f64,
    steps: u32,
    end: Option<(Termination, sim::infractions::Progress)>,
}

impl Running {
    /// The environment of grid cell `task`.
    fn start(
        graph: &Arc<LaneGraph>,
        routes: &[EvalRoute],
        cfg: &EvalConfig,
        task: EpisodeTask,
    ) -> Self {
        let r = &routes[task.route];
        let seed = episode_seed(task.seed, task.route, task.weather);
        let mut sc = Scenario::new(
            r.route.clone(),
            task.weather,
            cfg.vehicles,
            cfg.walkers,
            seed,
        );
        sc.terminal_reward = TerminalReward::None;
        sc.max_steps = cfg.max_steps;
        sc.criteria = cfg.criteria.clone();
        sc.max_speed = cfg.max_speed;
        sc.bev = cfg.bev;
        Self {
            task,
            seed,
            env: Env::new(graph.clone(), sc),
            events: Vec::new(),
            ret: 0.0,
            steps: 0,
            end: None,
        }
    }

    /// Steps with `action`; true once the episode has ended.
    fn step(&mut self, action: sim::Action) -> bool {
        let step = self.env.step(action);
        self.ret += step.reward.total as f64;
        self.steps += 1;
        self.events.extend_from_slice(&step.events);
        if let Some(t) = step.termination {
            self.end = Some((t, step.progress));
        }
        self.end.is_some()
    }

    /// The row of the ended episode.
    fn row(self, routes: &[EvalRoute], cfg: &EvalConfig) -> EpisodeRow {
        let (termination, progress) = self.end.expect("the episode has ended");
        let task = self.task;
        EpisodeRow {
            policy: cfg.policy.clone(),
            town: cfg.town.clone(),
            route: task.route,
            route_name: routes[task.route].name.clone(),
            weather: task.weather,
            seed: task.seed,
            episode_seed: self.seed,
            route_length_m: progress.route_length as f64,
            score: RouteScore::new(&progress, &self.events, Some(termination)),
            termination,
            steps: self.steps,
            episode_return: self.ret,
            normalized_reward: self.ret / self.steps.max(1) as f64,
            clamped_actions: self.env.clamped_actions(),
        }
    }
}

/// Runs one episode of the grid with a policy from `factory` (rows are named `cfg.policy`).
pub fn run_episode_with(
    graph: &Arc<LaneGraph>,
    routes: &[EvalRoute],
    cfg: &EvalConfig,
    task: EpisodeTask,
    factory: &DynPolicyFactory<'_>,
) -> Result<EpisodeRow> {
    let mut ep = Running::start(graph, routes, cfg, task);
    let mut policy = factory()?;
    policy.reset(ep.seed);
    loop {
        let action = policy.act(&PolicyInput::new(&ep.env));
        if ep.step(action) {
            break;
        }
    }
    Ok(ep.row(routes, cfg))
}

/// What a learned policy reads from an environment (its BEV and measurements).
pub type ObserveFn<'a> = dyn Fn(&Env) -> agent_core::Observation + Sync + 'a;

/// Runs the whole grid in lockstep with one learned policy: every step, all running episodes
/// advance in parallel on `threads` threads, then `policy` acts for all of them in one
/// [`agent_core::LearnedPolicy::act_batch`] call, so its encoder runs one batched pass per
/// step instead of one pass per episode. Ticks `progress` once per finished episode; rows
/// come back in grid order.
///
/// The policy must act for many episodes at once ([`agent_core::LearnedPolicy::lockstep`]):
/// stateless, or keeping each episode's state in its slot (episode i of the grid is slot i,
/// begun with its seed). The batch at a step holds the running episodes in grid
/// order, a function of the grid alone, so results do not depend on the thread count (a
/// batched matmul may round differently from one-row passes, so rows can differ in the last
/// bits from per-episode evaluation of the same policy).
pub fn run_grid_lockstep(
    graph: Arc<LaneGraph>,
    routes: &[EvalRoute],
    cfg: &EvalConfig,
    threads: Option<usize>,
    progress: &ProgressBar,
    policy: &mut dyn agent_core::LearnedPolicy,
    observe: &ObserveFn<'_>,
) -> Result<Vec<EpisodeRow>> {
    check_grid(routes, cfg)?;
    anyhow::ensure!(
        policy.lockstep(),
        "policy '{}' keeps per-episode state and cannot act for several episodes at once",
        policy.name()
    );
    let tasks = grid(cfg, routes.len());
    let pool = thread_pool(threads)?;
    pool.install(|| -> Result<Vec<EpisodeRow>> {
        let mut eps: Vec<Running> = tasks
            .par_iter()
            .map(|&t| Running::start(&graph, routes, cfg, t))
            .collect();
        // One slot per episode of the grid, in grid order; a slot keeps its episode's state.
        let seeds: Vec<u64> = eps.iter().map(|e| e.seed).collect();
        policy.begin_episodes(&seeds);
        loop {
            let (slots, mut live): (Vec<usize>, Vec<&mut Running>) = eps
                .iter_mut()
                .enumerate()
                .filter(|(_, e)| e.end.is_none())
                .unzip();
            if live.is_empty() {
                break;
            }
            let obs: Vec<agent_core::Observation> =
                live.par_iter().map(|e| observe(&e.env)).collect();
            let actions = policy
                .act_episodes(&obs, &slots)
                .with_context(|| format!("policy '{}' failed to act", policy.name()))?;
            anyhow::ensure!(
                actions.len() == live.len(),
                "policy '{}' returned {} actions for {} observations",
                policy.name(),
                actions.len(),
                live.len()
            );
            live.par_iter_mut().zip(actions).for_each(|(e, a)| {
                if e.step(a) {
                    progress.inc(1);
                }
            });
        }
        Ok(eps.into_iter().map(|e| e.row(routes, cfg)).collect())
    })
}

fn check_grid(routes: &[EvalRoute], cfg: &EvalConfig) -> Result<()> {
    anyhow::ensure!(!routes.is_empty(), "the route set is empty");
    anyhow::ensure!(!cfg.weathers.is_empty(), "the weather set is empty");
    anyhow::ensure!(!cfg.seeds.is_empty(), "give at least one seed");
    Ok(())
}

fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or_else(rayon::current_num_threads))
        .build()
        .context("building the thread pool")
}

/// Runs the whole grid on `threads` threads (None: rayon's default), ticking `progress` once
/// per episode. Rows come back in grid order.
pub fn run_grid(
    graph: Arc<LaneGraph>,
    routes: &[EvalRoute],
    cfg: &EvalConfig,
    threads: Option<usize>,
    progress: &ProgressBar,
) -> Result<Vec<EpisodeRow>> {
    let factory = policy_factory(&cfg.policy)?;
    run_grid_with(graph, routes, cfg, threads, progress, &|| Ok(factory()))
}

/// [`run_grid`] with a policy from `factory` (one per episode; rows are named `cfg.policy`).
pub fn run_grid_with(
    graph: Arc<LaneGraph>,
    routes: &[EvalRoute],
    cfg: &EvalConfig,
    threads: Option<usize>,
    progress: &ProgressBar,
    factory: &DynPolicyFactory<'_>,
) -> Result<Vec<EpisodeRow>> {
    check_grid(routes, cfg)?;
    let tasks = grid(cfg, routes.len());
    let pool = thread_pool(threads)?;
    let rows: Vec<Result<EpisodeRow>> = pool.install(|| {
        tasks
            .par_iter()
            .map(|&t| {
                let row = run_episode_with(&graph, routes, cfg, t, factory);
                progress.inc(1);
                row
            })
            .collect()
    });
    let mut rows = rows.into_iter().collect::<Result<Vec<_>>>()?;
    // `collect` on an indexed parallel iterator keeps grid order already; sorting by the grid
    // key makes that explicit and independent of how the rows were gathered.
    let key = |r: &EpisodeRow| {
        (
            cfg.seeds.iter().position(|&s| s == r.seed),
            r.route,
            cfg.weathers.iter().position(|&w| w == r.weather),
        )
    };
    rows.sort_by_key(key);
    Ok(rows)
}

/// Writes rows as JSONL: one JSON object per line, fixed key order.
pub fn write_jsonl(rows: &[EpisodeRow], mut out: impl Write) -> Result<()> {
    for r in rows {
        serde_json::to_writer(&mut out, r)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    Ok(())
}

/// Reads the rows of the JSONL file `path` (a cached evaluation job, a part's `runs.jsonl`);
/// errors name the file and the line.
pub fn read_jsonl_file(path: &std::path::Path) -> Result<Vec<EpisodeRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    read_jsonl(&text).with_context(|| path.display().to_string())
}

/// Reads rows back from JSONL. An error names the line and quotes the row's text around the
/// fault (a row is one long line, so serde's column alone would not say which key is wrong);
/// callers add the file.
pub fn read_jsonl(text: &str) -> Result<Vec<EpisodeRow>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                let at = l
                    .char_indices()
                    .nth(e.column().saturating_sub(1))
                    .map_or(l.len(), |(b, _)| b);
                let from = l[..at].char_indices().rev().nth(40).map_or(0, |(b, _)| b);
                let to = l[at..]
                    .char_indices()
                    .nth(20)
                    .map_or(l.len(), |(b, _)| at + b);
                anyhow::anyhow!("JSONL line {}: {e} (near `{}`)", i + 1, &l[from..to])
            })
        })
        .collect()
}

/// The metrics the paper reports, plus the leaderboard's infractions per km.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Mean driving score [%].
    pub driving_score: f64,
    /// Success rate (completed with no collision) [%].
    pub success_rate: f64,
    /// Mean route completion [%].
    pub route_completion: f64,
    /// Mean infraction penalty [%].
    pub infraction_score: f64,
    /// Mean normalised reward (return / steps) per episode.
    pub normalized_reward: f64,
    /// Collisions with walkers per km (sum of per-route rates).
    pub collisions_walker_per_km: f64,
    /// Collisions with vehicles per km.
    pub collisions_vehicle_per_km: f64,
    /// Collisions with the layout per km.
    pub collisions_layout_per_km: f64,
    /// Red lights per km.
    pub red_light_per_km: f64,
    /// Stop signs per km.
    pub stop_sign_per_km: f64,
}

const METRIC_COUNT: usize = 10;

impl Metrics {
    fn to_array(self) -> [f64; METRIC_COUNT] {
        [
            self.driving_score,
            self.success_rate,
            self.route_completion,
            self.infraction_score,
            self.normalized_reward,
            self.collisions_walker_per_km,
            self.collisions_vehicle_per_km,
            self.collisions_layout_per_km,
            self.red_light_per_km,
            self.stop_sign_per_km,
        ]
    }

    fn from_array(a: [f64; METRIC_COUNT]) -> Self {
        Self {
            driving_score: a[0],
            success_rate: a[1],
            route_completion: a[2],
            infraction_score: a[3],
            normalized_reward: a[4],
            collisions_walker_per_km: a[5],
            collisions_vehicle_per_km: a[6],
            collisions_layout_per_km: a[7],
            red_light_per_km: a[8],
            stop_sign_per_km: a[9],
        }
    }

    /// The metrics of a set of rows (one seed's routes): leaderboard means and the mean
    /// normalised reward.
    pub fn of_rows(rows: &[&EpisodeRow]) -> Self {
        let scores: Vec<RouteScore> = rows.iter().map(|r| r.score).collect();
        let s = score::summarise(&scores);
        let n = rows.len().max(1) as f64;
        Self {
            driving_score: s.driving_score,
            success_rate: s.success_rate,
            route_completion: s.route_completion,
            infraction_score: s.infraction_score,
            normalized_reward: rows.iter().map(|r| r.normalized_reward).sum::<f64>() / n,
            collisions_walker_per_km: s.collisions_walker_per_km,
            collisions_vehicle_per_km: s.collisions_vehicle_per_km,
            collisions_layout_per_km: s.collisions_layout_per_km,
            red_light_per_km: s.red_light_per_km,
            stop_sign_per_km: s.stop_sign_per_km,
        }
    }
}

/// One seed's aggregate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedSummary {
    /// Grid seed.
    pub seed: u64,
    /// Episodes of this seed.
    pub episodes: usize,
    /// The metrics over them.
    #[serde(flatten)]
    pub metrics: Metrics,
}

/// The aggregate of a grid: per-seed metrics and their mean ± sample std.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    /// Per seed, in order of first appearance.
    pub per_seed: Vec<SeedSummary>,
    /// Mean over seeds.
    pub mean: Metrics,
    /// Sample standard deviation over seeds (n − 1; 0 for one seed).
    pub std: Metrics,
}

/// Aggregates rows per seed, then over seeds.
pub fn aggregate(rows: &[EpisodeRow]) -> Aggregate {
    let mut seeds: Vec<u64> = Vec::new();
    for r in rows {
        if !seeds.contains(&r.seed) {
            seeds.push(r.seed);
        }
    }
    let per_seed: Vec<SeedSummary> = seeds
        .iter()
        .map(|&seed| {
            let of: Vec<&EpisodeRow> = rows.iter().filter(|r| r.seed == seed).collect();
            SeedSummary {
                seed,
                episodes: of.len(),
                metrics: Metrics::of_rows(&of),
            }
        })
        .collect();
    let n = per_seed.len();
    let values: Vec<[f64; METRIC_COUNT]> = per_seed.iter().map(|s| s.metrics.to_array()).collect();
    let mut mean = [0.0; METRIC_COUNT];
    let mut std = [0.0; METRIC_COUNT];
    if n > 0 {
        for k in 0..METRIC_COUNT {
            mean[k] = values.iter().map(|v| v[k]).sum::<f64>() / n as f64;
            if n > 1 {
                let ss: f64 = values.iter().map(|v| (v[k] - mean[k]).powi(2)).sum();
                std[k] = (ss / (n - 1) as f64).sqrt();
            }
        }
    }
    Aggregate {
        per_seed,
        mean: Metrics::from_array(mean),
        std: Metrics::from_array(std),
    }
}

/// The `eval --json` report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Policy name.
    pub policy: String,
    /// Town.
    pub town: String,
    /// Weather set.
    pub weathers: Vec<Weather>,
    /// Weather pairing.
    pub pairing: WeatherPairing,
    /// Grid seeds.
    pub seeds: Vec<u64>,
    /// Routes in the route set.
    pub routes: usize,
    /// Episodes run.
    pub episodes: usize,
    /// Background vehicles per episode.
    pub vehicles: usize,
    /// Walkers per episode.
    pub walkers: usize,
    /// Per-seed metrics.
    pub per_seed: Vec<SeedSummary>,
    /// Mean over seeds.
    pub mean: Metrics,
    /// Sample std over seeds.
    pub std: Metrics,
}

impl Report {
    /// The report of a finished grid.
    pub fn new(cfg: &EvalConfig, routes: usize, rows: &[EpisodeRow]) -> Self {
        let a = aggregate(rows);
        Self {
            policy: cfg.policy.clone(),
            town: cfg.town.clone(),
            weathers: cfg.weathers.clone(),
            pairing: cfg.pairing,
            seeds: cfg.seeds.clone(),
            routes,
            episodes: rows.len(),
            vehicles: cfg.vehicles,
            walkers: cfg.walkers,
            per_seed: a.per_seed,
            mean: a.mean,
            std: a.std,
        }
    }

    /// A readable table: one line per seed, then mean ± std.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{} in {}: {} routes × {} seeds = {} episodes, {} vehicles, {} walkers, weathers {}\n",
            self.policy,
            self.town,
            self.routes,
            self.seeds.len(),
            self.episodes,
            self.vehicles,
            self.walkers,
            self.weathers
                .iter()
                .map(|w| format!("{w:?}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        s += &format!(
            "{:<16} {:>15} {:>15} {:>15} {:>15} {:>15}\n",
            "seed", "driving score", "success rate", "route compl.", "infr. score", "norm. reward"
        );
        for p in &self.per_seed {
            let m = &p.metrics;
            s += &format!(
                "{:<16} {:>15.1} {:>15.1} {:>15.1} {:>15.1} {:>15.3}\n",
                p.seed,
                m.driving_score,
                m.success_rate,
                m.route_completion,
                m.infraction_score,
                m.normalized_reward
            );
        }
        let (m, d) = (&self.mean, &self.std);
        let pm = |a: f64, b: f64, p: usize| format!("{a:.p$} ± {b:.p$}");
        s += &format!(
            "{:<16} {:>15} {:>15} {:>15} {:>15} {:>15}\n",
            "mean ± std",
            pm(m.driving_score, d.driving_score, 1),
            pm(m.success_rate, d.success_rate, 1),
            pm(m.route_completion, d.route_completion, 1),
            pm(m.infraction_score, d.infraction_score, 1),
            pm(m.normalized_reward, d.normalized_reward, 3)
        );
        s += &format!(
            "per km (mean): walker {:.2}, vehicle {:.2}, layout {:.2}, red light {:.2}, stop sign {:.2}\n",
            m.collisions_walker_per_km,
            m.collisions_vehicle_per_km,
            m.collisions_layout_per_km,
            m.red_light_per_km,
            m.stop_sign_per_km
        );
        s
    }
}
