//! Throughput measurements (`benchmark perf ...`). Timings live here, never in tests.

use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;
use sim::map::{LaneGraph, Town};
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

/// Result of `perf sim`.
#[derive(Clone, Debug, Serialize)]
pub struct SimPerf {
    /// Environment steps per second (one thread).
    pub steps_per_sec: f64,
    /// Steps measured.
    pub steps: u64,
    /// Episodes started during the measurement.
    pub episodes: u64,
    /// Town measured.
    pub town: String,
    /// Background vehicles.
    pub vehicles: usize,
    /// Walkers.
    pub walkers: usize,
    /// Wall time measured [s].
    pub seconds: f64,
}

/// Runs the ego along the town's routes with the route follower for `steps` steps, resetting
/// on each termination (cycling through routes), and measures the rate.
pub fn sim_throughput(
    town_name: &str,
    town: &Town,
    vehicles: usize,
    walkers: usize,
    steps: u64,
    seed: u64,
) -> Result<SimPerf> {
    let graph: Arc<LaneGraph> = Arc::new(town.graph.clone());
    anyhow::ensure!(
        !town.routes.is_empty(),
        "town '{town_name}' has no routes to drive"
    );
    let follower = RouteFollower::default();
    let make = |k: usize| -> Result<Env> {
        let route = town
            .plan(k % town.routes.len())
            .with_context(|| format!("route {k} of '{town_name}'"))?;
        Ok(Env::new(
            graph.clone(),
            Scenario::new(
                route,
                Weather::ClearNoon,
                vehicles,
                walkers,
                seed + k as u64,
            ),
        ))
    };
    // Warm-up: one short episode, not timed.
    let mut env = make(0)?;
    for _ in 0..50 {
        let a = follower.drive(&env);
        env.step(a);
    }
    let mut episode = 1usize;
    let mut env = make(episode)?;
    let t0 = Instant::now();
    let mut done = 0u64;
    while done < steps {
        let a = follower.drive(&env);
        let r = env.step(a);
        done += 1;
        if r.termination.is_some() {
            episode += 1;
            env = make(episode)?;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(SimPerf {
        steps_per_sec: done as f64 / secs,
        steps: done,
        episodes: episode as u64,
        town: town_name.to_string(),
        vehicles,
        walkers,
        seconds: secs,
    })
}

/// Result of `perf bev`.
#[derive(Clone, Debug, Serialize)]
pub struct BevPerf {
    /// BEV frames per second at 15×192×192 (snapshot capture + render), one thread.
    pub frames_per_sec_192: f64,
    /// BEV frames per second at 15×64×64, one thread.
    pub frames_per_sec_64: f64,
    /// Environment steps per second with 64 px observations on (step + capture + render + the
    /// copy into the step result), one thread. Only the steps are timed: the set-up of each new
    /// episode (`Env::new`, which rasterises the town's static layers, ~15-35 ms at 64 px) is
    /// not, as a long-running user (or the Python package, which keeps the layers) pays it
    /// once per town.
    pub env_steps_per_sec_64: f64,
    /// Environment steps per second with observations off, same run length, for comparison.
    pub env_steps_per_sec_off: f64,
    /// Time to rasterise the town's static layers for 192 px BEVs, once per town [ms].
    pub static_raster_ms_192: f64,
    /// Time to rasterise the town's static layers for 64 px BEVs [ms].
    pub static_raster_ms_64: f64,
    /// Frames timed per size.
    pub frames: u64,
    /// Environment steps timed per setting.
    pub steps: u64,
    /// Town measured.
    pub town: String,
    /// Background vehicles.
    pub vehicles: usize,
    /// Walkers.
    pub walkers: usize,
}

/// Measures the BEV: frames per second at 192 and 64 px on the states of an episode driven by
/// the route follower (only the observation work is timed), and the environment's step rate
/// with 64 px observations on and off.
pub fn bev_throughput(
    town_name: &str,
    town: &Town,
    vehicles: usize,
    walkers: usize,
    frames: u64,
    steps: u64,
    seed: u64,
) -> Result<BevPerf> {
    use sim::bev::{Bev, BevConfig, BevRenderer, StaticLayers};
    let graph: Arc<LaneGraph> = Arc::new(town.graph.clone());
    anyhow::ensure!(
        !town.routes.is_empty(),
        "town '{town_name}' has no routes to drive"
    );
    let time_ms = |cfg: BevConfig| {
        let t0 = Instant::now();
        let layers = StaticLayers::build(&graph, cfg);
        std::hint::black_box(layers.size());
        t0.elapsed().as_secs_f64() * 1e3
    };
    let (raster_192, raster_64) = (time_ms(BevConfig::PAPER), time_ms(BevConfig::CPU));
    let follower = RouteFollower::default();
    let make = |k: usize, bev: Option<BevConfig>| -> Result<Env> {
        let route = town
            .plan(k % town.routes.len())
            .with_context(|| format!("route {k} of '{town_name}'"))?;
        let mut sc = Scenario::new(
            route,
            Weather::ClearNoon,
            vehicles,
            walkers,
            seed + k as u64,
        );
        sc.bev = bev;
        Ok(Env::new(graph.clone(), sc))
    };

    // Frames: drive without observations, time only the BEV work at each state.
    let sizes = [BevConfig::PAPER, BevConfig::CPU];
    let mut renderers: Vec<BevRenderer> =
        sizes.iter().map(|&c| BevRenderer::new(&graph, c)).collect();
    let mut bevs: Vec<Bev> = sizes.iter().map(|&c| Bev::new(c)).collect();
    let mut spent = [0f64; 2];
    let mut episode = 0usize;
    let mut env = make(episode, None)?;
    for k in 0..frames + 20 {
        let a = follower.drive(&env);
        let r = env.step(a);
        let ego = env.ego_state().pose;
        for (i, (rd, bev)) in renderers.iter_mut().zip(bevs.iter_mut()).enumerate() {
            let t0 = Instant::now();
            rd.capture(
                env.map(),
                env.time(),
                ego,
                env.traffic(),
                env.walkers(),
                env.monitor().pending_stop_sign(),
            );
            rd.render(
                ego,
                &env.scenario().route.line,
                env.monitor().route_index(),
                bev,
            );
            std::hint::black_box(bev.data()[0]);
            // The first 20 frames warm the history ring up and are not counted.
            if k >= 20 {
                spent[i] += t0.elapsed().as_secs_f64();
            }
        }
        if r.termination.is_some() {
            episode += 1;
            env = make(episode, None)?;
            renderers.iter_mut().for_each(|r| r.reset());
        }
    }

    // Environment steps with observations on and off.
    // Episode k drives route k mod routes with scenario seed `seed + k`, from k = 100 (the
    // Python package's bench.py replays the same episodes).
    let env_rate = |bev: Option<BevConfig>| -> Result<f64> {
        let mut episode = 100usize;
        let mut env = make(episode, bev)?;
        let mut stepping = 0f64;
        let mut t0 = Instant::now();
        for _ in 0..steps {
            let a = follower.drive(&env);
            let r = env.step(a);
            std::hint::black_box(r.observation.as_ref().map(|o| o.bev.data()[0]));
            if r.termination.is_some() {
                stepping += t0.elapsed().as_secs_f64();
                episode += 1;
                env = make(episode, bev)?;
                t0 = Instant::now();
            }
        }
        stepping += t0.elapsed().as_secs_f64();
        Ok(steps as f64 / stepping)
    };
    let on = env_rate(Some(BevConfig::CPU))?;
    let off = env_rate(None)?;
    Ok(BevPerf {
        frames_per_sec_192: frames as f64 / spent[0],
        frames_per_sec_64: frames as f64 / spent[1],
        env_steps_per_sec_64: on,
        env_steps_per_sec_off: off,
        static_raster_ms_192: raster_192,
        static_raster_ms_64: raster_64,
        frames,
        steps,
        town: town_name.to_string(),
        vehicles,
        walkers,
    })
}

/// Result of `perf data`.
#[derive(Clone, Debug, Serialize)]
pub struct DataPerf {
    /// BEV frames rendered per second for batches of states sₜ only (what behaviour cloning
    /// and the encoder's pre-training read), on rayon's threads.
    pub frames_per_sec_states: f64,
    /// The same for full transitions (sₜ and sₜ₊₁: two frames per transition).
    pub frames_per_sec_transitions: f64,
    /// Transitions in the training data.
    pub transitions: usize,
    /// BEV side [px].
    pub bev_size: usize,
    /// Frames timed per setting.
    pub frames: usize,
    /// Transitions per batch.
    pub batch: usize,
    /// Rayon threads.
    pub threads: usize,
}

/// Times [`crate::datasource::DatasetSource`] rendering random batches of the preset's
/// training data, with and without the next states.
pub fn data_throughput(
    preset: &crate::preset::Preset,
    data: Vec<crate::leaderboard::TownData>,
    frames: usize,
    batch: usize,
) -> Result<DataPerf> {
    use agent_core::BatchSource;
    let source = crate::roles::role_bev(preset, &data, crate::preset::Role::Train)
        .filter(|s| s.len() > 0)
        .ok_or_else(|| anyhow::anyhow!("the preset has no training data"))?;
    let batch = batch.max(1);
    let batches = frames.div_ceil(batch).max(1);
    let mut rng = agent_core::agent_rng(1);
    let draws: Vec<Vec<usize>> = (0..batches)
        .map(|_| agent_core::rng::sample_indices(&mut rng, source.len(), batch))
        .collect();
    let time = |next: bool| {
        let t0 = Instant::now();
        for idx in &draws {
            let b = if next {
                source.transitions(idx)
            } else {
                source.transitions_without_next(idx)
            };
            std::hint::black_box(b.obs.bev.len());
        }
        let rendered = batches * batch * if next { 2 } else { 1 };
        rendered as f64 / t0.elapsed().as_secs_f64()
    };
    Ok(DataPerf {
        frames_per_sec_states: time(false),
        frames_per_sec_transitions: time(true),
        transitions: source.len(),
        bev_size: preset.bev_size,
        frames: batches * batch,
        batch,
        threads: rayon::current_num_threads(),
    })
}
