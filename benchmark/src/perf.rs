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
        let a = follower.act(
            &env.scenario().route,
            env.monitor().route_index(),
            &env.ego_state(),
        );
        env.step(a);
    }
    let mut episode = 1usize;
    let mut env = make(episode)?;
    let t0 = Instant::now();
    let mut done = 0u64;
    while done < steps {
        let a = follower.act(
            &env.scenario().route,
            env.monitor().route_index(),
            &env.ego_state(),
        );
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
