//! Data collection: the scripted expert, with noise injection, drives random routes of a town
//! and every episode is recorded as world snapshots ([`sim::dataset`]).
//!
//! **Determinism.** Episode `i` of town `t` has the data seed
//! `seed_base + 100 000 · index_of(t) + i` (`index_of` = the town's position in
//! [`EMBEDDED_TOWNS`], so adding a town to a preset shifts nothing) and everything about it —
//! (+ 50 000 for a `skills` town, so its traffic-free episodes drive other routes than the
//! `train` role's) the route (drawn from the seed's [`Purpose::External`] stream), the weather (`i mod n`), the
//! traffic, the noise — follows from that seed alone. Episodes run one per rayon task and are
//! put back in index order, so a chunk's bytes do not depend on the thread count.
//!
//! **Chunks.** A town's episodes are grouped in chunks of `episodes_per_chunk`; a chunk is one
//! dataset file and the unit of caching. Its content depends only on its index and the data
//! settings, not on how much data the preset asks for, so asking for more hours reuses every
//! chunk already collected. With `hours`, chunks are added until the steps reach
//! `hours · 36 000` and the last one is cut to the shortest prefix that does: the amount is
//! exact to one episode and still independent of the thread count.
//!
//! **Labels.** Each step stores the expert's clean action (the training label) and the executed,
//! possibly perturbed, one (which produced the next state and the reward); Roach's reward with
//! its RL terminal term; `terminal` for a failed end and `timeout` for a cut one (step cap,
//! route timeout, or the route completed: the state after it is not absorbing for the task of
//! driving on, so TD targets keep bootstrapping, as agent-core's contract asks).
//!
//! **Failures end data episodes.** Roach's terminal reward (−1, or −1 − v on an unsafe end) is
//! the only signal against collisions and traffic-rule runs, and it fires only when an episode
//! ends. Collection therefore ends an episode at the first collision (walker, vehicle or
//! layout), red-light or stop-sign run, as well as at a route deviation or a block, with the
//! terminal reward on that last transition and `terminal = true`; what came before is kept.
//! Evaluation keeps LB1's rules (collisions and runs do not end a route), see [`crate::eval`].
//!
//! **One desired speed.** The chunk's `max_speed` is the scenario's v_max: the reward's speed
//! cap and the expert's top speed (see `sim::reward`), so the data's demonstrator drives at the
//! speed its reward asks for.

use std::sync::Arc;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use sim::dataset::record::{infraction_bits, EpisodeRecorder};
use sim::dataset::{Dataset, Episode, EpisodeMeta, Step};
use sim::expert::{Expert, ExpertConfig};
use sim::infractions::{InfractionKind, Termination};
use sim::map::town::EMBEDDED_TOWNS;
use sim::map::LaneGraph;
use sim::policy::{Policy, PolicyInput};
use sim::rng::{self, Purpose, DATA_SEED_MAX};
use sim::weather::Weather;
use sim::{Env, Scenario};

use crate::preset::{DataPreset, DataTown};

/// Seeds reserved per town: town k's seeds start at `seed_base + k · SEEDS_PER_TOWN`.
pub const SEEDS_PER_TOWN: u64 = 100_000;
/// Steps in an hour at 10 Hz.
pub const STEPS_PER_HOUR: f64 = 36_000.0;
/// Stream id of data route sampling among the [`Purpose::External`] streams.
const DATA_ROUTE_STREAM_ID: u64 = 0xDA7A_0001;
/// Attempts per random route.
const ROUTE_TRIES: usize = 500;

/// Everything one chunk depends on: stored in the file (its `config`) and hashed into its key.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ChunkConfig {
    /// Town.
    pub town: String,
    /// Chunk index.
    pub chunk: usize,
    /// First data seed of the chunk.
    pub first_seed: u64,
    /// Episodes in the chunk.
    pub episodes: usize,
    /// Weather cycle.
    pub weathers: Vec<Weather>,
    /// Background vehicles.
    pub vehicles: usize,
    /// Walkers.
    pub walkers: usize,
    /// Step cap.
    pub max_episode_steps: u32,
    /// Route length range [m].
    pub route_m: (f32, f32),
    /// The noise settings.
    pub noise: crate::preset::NoisePreset,
    /// The expert's perception range [m] (absent: its own horizons).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expert_perception_m: Option<f32>,
    /// The reward's v_max and the expert's top speed [m/s] (the preset's `max_speed`).
    pub max_speed: f32,
    /// The dataset format version.
    pub format_version: u32,
}

impl ChunkConfig {
    /// The config of chunk `chunk` of `town`.
    pub fn new(data: &DataPreset, town: &DataTown, chunk: usize, max_speed: f32) -> Result<Self> {
        let (vehicles, walkers) = town.traffic();
        let idx = EMBEDDED_TOWNS
            .iter()
            .position(|t| *t == town.name)
            .with_context(|| format!("unknown town '{}'", town.name))? as u64;
        // Checked: a preset's amounts are outside input, and a wrapped product would pass.
        let per = data.episodes_per_chunk as u64;
        // The skills role draws from the upper half of the town's seeds.
        let (offset, room) = if town.role == crate::preset::Role::Skills {
            (SEEDS_PER_TOWN / 2, SEEDS_PER_TOWN / 2)
        } else {
            (0, SEEDS_PER_TOWN / 2)
        };
        let first_seed = (chunk as u64)
            .checked_mul(per)
            .and_then(|x| x.checked_add(idx * SEEDS_PER_TOWN + offset))
            .and_then(|x| x.checked_add(data.seed_base));
        let in_range = first_seed
            .and_then(|f| f.checked_add(per))
            .and_then(|x| x.checked_sub(1))
            .is_some_and(|last| last <= DATA_SEED_MAX)
            && (chunk as u64 + 1)
                .checked_mul(per)
                .is_some_and(|n| n <= room);
        let first_seed = first_seed.filter(|_| in_range).with_context(|| {
            format!(
                "data seeds of {} chunk {chunk} leave the data seed range (at most {room} episodes per town and role, seeds ≤ {DATA_SEED_MAX})",
                town.name
            )
        })?;
        Ok(Self {
            town: town.name.clone(),
            chunk,
            first_seed,
            episodes: data.episodes_per_chunk,
            weathers: town.weather_set()?,
            vehicles,
            walkers,
            max_episode_steps: data.max_episode_steps,
            route_m: (data.route_min_m, data.route_max_m),
            noise: data.noise,
            expert_perception_m: data.expert_perception_m,
            max_speed,
            format_version: sim::dataset::FORMAT_VERSION,
        })
    }

    /// The JSON stored as the dataset's config.
    pub fn json(&self) -> String {
        serde_json::to_string(self).expect("a chunk config serialises")
    }
}

/// Whether a termination is a true absorbing end (`terminal`) rather than a cut (`timeout`).
pub fn is_terminal(t: Termination) -> bool {
    matches!(
        t,
        Termination::Collision
            | Termination::RedLight
            | Termination::StopSign
            | Termination::RouteDeviation
            | Termination::Blocked
    )
}

/// Drives and records episode `k` (0-based within the chunk) of `cfg`.
pub fn collect_episode(graph: &Arc<LaneGraph>, cfg: &ChunkConfig, k: usize) -> Result<Episode> {
    let seed = cfg.first_seed + k as u64;
    let index = cfg.chunk * cfg.episodes + k;
    let mut rng = rng::stream(seed, Purpose::External, DATA_ROUTE_STREAM_ID);
    let route = graph
        .random_route(&mut rng, cfg.route_m.0, cfg.route_m.1, ROUTE_TRIES)
        .with_context(|| {
            format!(
                "no data route of {:?} m in '{}' (seed {seed})",
                cfg.route_m, cfg.town
            )
        })?;
    let weather = cfg.weathers[index % cfg.weathers.len()];
    let mut sc = Scenario::new(route, weather, cfg.vehicles, cfg.walkers, seed);
    sc.max_steps = Some(cfg.max_episode_steps);
    sc.max_speed = cfg.max_speed;
    sc.criteria.terminate_on_collision = true;
    sc.criteria.terminate_on_traffic_rule = true;
    let mut env = Env::new(graph.clone(), sc);
    let mut expert = Expert::new(ExpertConfig {
        noise: Some(cfg.noise.config()),
        perception_range: cfg.expert_perception_m,
        ..ExpertConfig::default()
    });
    expert.reset(seed);
    let mut rec = EpisodeRecorder::start(&env);
    let termination = loop {
        let executed = expert.act(&PolicyInput::new(&env));
        let label = expert.last_step().map(|s| s.label).unwrap_or(executed);
        let r = env.step(executed);
        let (terminal, timeout) = match r.termination {
            Some(t) => (is_terminal(t), !is_terminal(t)),
            None => (false, false),
        };
        rec.step(
            &env,
            Step {
                label,
                executed,
                reward: r.reward.total,
                terminal,
                timeout,
                infractions: infraction_bits(&r.events),
            },
        );
        if let Some(t) = r.termination {
            break t;
        }
    };
    let meta = EpisodeMeta {
        town: cfg.town.clone(),
        route: "random".into(),
        weather: format!("{weather:?}"),
        seed,
        termination: serde_json::to_value(termination)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| format!("{termination:?}")),
    };
    Ok(rec.finish(&env, meta))
}

/// Collects a whole chunk, episodes in parallel, calling `tick(steps)` after each episode.
pub fn collect_chunk(
    graph: &Arc<LaneGraph>,
    cfg: &ChunkConfig,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<Dataset> {
    let episodes = (0..cfg.episodes)
        .into_par_iter()
        .map(|k| {
            let e = collect_episode(graph, cfg, k);
            if let Ok(e) = &e {
                tick(e.steps.len() as u64);
            }
            e
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Dataset {
        config: cfg.json(),
        episodes,
    })
}

/// How a town's data episodes ended: `{town: {episodes, steps, hours, ended: {cause: n}}}`,
/// causes as the episodes' `termination` names, a collision named by what was hit
/// (`collision_walker`, `collision_vehicle`, `collision_layout`, `red_light`, `stop_sign`,
/// `route_deviation`, `blocked` are failures; `completed`, `step_limit`, `timeout` are not).
/// Written beside the results as `data.json`, so a reader sees how much failure the data hold.
pub fn data_summary<'a>(
    towns: impl IntoIterator<Item = (&'a str, &'a Dataset)>,
) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    for (town, ds) in towns {
        let mut ended: std::collections::BTreeMap<&str, u64> = Default::default();
        let mut steps = 0u64;
        for e in &ds.episodes {
            // A collision is named by what was hit: the last step's infraction bits.
            let last = e.steps.last().map_or(0, |s| s.infractions);
            let hit = |k: InfractionKind| last & (1 << k as u8) != 0;
            let cause = match e.meta.termination.as_str() {
                "collision" if hit(InfractionKind::CollisionWalker) => "collision_walker",
                "collision" if hit(InfractionKind::CollisionVehicle) => "collision_vehicle",
                "collision" if hit(InfractionKind::CollisionLayout) => "collision_layout",
                other => other,
            };
            *ended.entry(cause).or_default() += 1;
            steps += e.steps.len() as u64;
        }
        out.insert(
            town.to_string(),
            serde_json::json!({
                "episodes": ds.episodes.len(),
                "steps": steps,
                "hours": steps as f64 / STEPS_PER_HOUR,
                "ended": ended,
            }),
        );
    }
    serde_json::Value::Object(out)
}

/// The step target of a town (None: an episode count).
pub fn step_target(town: &DataTown) -> Option<u64> {
    town.hours.map(|h| (h * STEPS_PER_HOUR).round() as u64)
}

/// Cuts a town's chunks (in order) to the amount its preset asks for: the first `episodes`
/// episodes, or the shortest prefix whose steps reach the `hours` target. Returns whether the
/// amount was reached (false: more chunks are needed).
pub fn cut_to_amount(town: &DataTown, chunks: &mut Vec<Dataset>) -> bool {
    let mut kept_eps = 0usize;
    let mut steps = 0u64;
    let target_steps = step_target(town);
    for ci in 0..chunks.len() {
        let n = chunks[ci].episodes.len();
        for ei in 0..n {
            let done = match (town.episodes, target_steps) {
                (Some(e), _) => kept_eps >= e,
                (None, Some(t)) => steps >= t,
                _ => true,
            };
            if done {
                chunks[ci].episodes.truncate(ei);
                chunks.truncate(ci + usize::from(ei > 0));
                return true;
            }
            kept_eps += 1;
            steps += chunks[ci].episodes[ei].steps.len() as u64;
        }
    }
    match (town.episodes, target_steps) {
        (Some(e), _) => kept_eps >= e,
        (None, Some(t)) => steps >= t,
        _ => true,
    }
}

/// How many chunks a town needs at least (exact for `episodes`; for `hours`, assuming every
/// episode runs to the step cap — more are added if episodes end early).
pub fn min_chunks(data: &DataPreset, town: &DataTown) -> usize {
    let eps = match (town.episodes, step_target(town)) {
        (Some(e), _) => e as u64,
        (None, Some(t)) => t.div_ceil(data.max_episode_steps as u64),
        _ => 1,
    };
    (eps as usize).div_ceil(data.episodes_per_chunk).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ds(lens: &[usize]) -> Dataset {
        let ep = |n: usize| Episode {
            meta: EpisodeMeta {
                town: "t".into(),
                route: "r".into(),
                weather: "w".into(),
                seed: 1,
                termination: "x".into(),
            },
            route: vec![],
            states: vec![],
            steps: vec![
                Step {
                    label: sim::Action::default(),
                    executed: sim::Action::default(),
                    reward: 0.0,
                    terminal: false,
                    timeout: false,
                    infractions: 0
                };
                n
            ],
        };
        Dataset {
            config: String::new(),
            episodes: lens.iter().map(|&n| ep(n)).collect(),
        }
    }

    fn town(hours: Option<f64>, episodes: Option<usize>) -> DataTown {
        DataTown {
            name: "hamlet".into(),
            weathers: "training".into(),
            hours,
            episodes,
            role: crate::preset::Role::Train,
            vehicles: None,
            walkers: None,
        }
    }

    #[test]
    fn the_data_summary_names_each_end_and_what_a_collision_hit() {
        let mut d = ds(&[10, 20, 30, 40]);
        let ends = ["collision", "collision", "red_light", "step_limit"];
        for (e, end) in d.episodes.iter_mut().zip(ends) {
            e.meta.termination = end.into();
        }
        d.episodes[0].steps[9].infractions = 1 << InfractionKind::CollisionVehicle as u8;
        d.episodes[1].steps[19].infractions = 1 << InfractionKind::CollisionLayout as u8;
        let s = data_summary([("t", &d)]);
        assert_eq!(s["t"]["episodes"], 4);
        assert_eq!(s["t"]["steps"], 100);
        assert_eq!(
            s["t"]["ended"],
            serde_json::json!({
                "collision_vehicle": 1, "collision_layout": 1, "red_light": 1, "step_limit": 1
            })
        );
    }

    #[test]
    fn amounts_cut_to_the_shortest_prefix() {
        // 36 steps = 0.001 h; episodes of 10: four are needed (40 ≥ 36).
        let mut c = vec![ds(&[10, 10, 10]), ds(&[10, 10, 10])];
        assert!(cut_to_amount(&town(Some(0.001), None), &mut c));
        assert_eq!(
            c.iter().map(|d| d.episodes.len()).collect::<Vec<_>>(),
            vec![3, 1]
        );
        // Exactly a chunk boundary: the second chunk is dropped, not kept empty.
        let mut c = vec![ds(&[10, 10, 10]), ds(&[10, 10, 10])];
        assert!(cut_to_amount(&town(None, Some(3)), &mut c));
        assert_eq!(c.len(), 1);
        // Not enough yet.
        let mut c = vec![ds(&[10, 10])];
        assert!(!cut_to_amount(&town(None, Some(3)), &mut c));
        assert_eq!(c[0].episodes.len(), 2);
    }
}
