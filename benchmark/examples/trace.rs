//! Traces one evaluation episode of a trained checkpoint: every 10th step (pose, speed,
//! action, the route hazards of its BEV) and every infraction, to see where and how a planner
//! fails.
//!
//! `cargo run --release -p benchmark --example trace -- AGENT CHECKPOINT_DIR TOWN ROUTE SEED_INDEX [BEV]`

use anyhow::{Context, Result};
use benchmark::eval::{default_weathers, episode_seed, town_routes};
use sim::env::Scenario;
use sim::reward::TerminalReward;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 5,
        "usage: AGENT CHECKPOINT_DIR TOWN ROUTE SEED_INDEX [BEV]"
    );
    let (agent, dir, town_name) = (&args[0], &args[1], &args[2]);
    let route: usize = args[3].parse()?;
    let seed_index: usize = args[4].parse()?;
    let bev: u32 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(64);
    let factory = benchmark::agents::AGENTS
        .iter()
        .find(|(n, _)| n == agent)
        .with_context(|| {
            format!(
                "unknown agent '{agent}'; the agents are: {}",
                benchmark::agents::agent_names().join(", ")
            )
        })?
        .1;
    let mut policy = factory(&toml::Table::new())?.load(std::path::Path::new(dir))?;
    let town = benchmark::source::embedded_town(town_name)?;
    let graph = benchmark::source::shared_graph(&town);
    let routes = town_routes(&town, None)?;
    let weathers = default_weathers(town_name);
    let weather = weathers[route % weathers.len()];
    let seed = episode_seed(
        sim::rng::evaluation_seeds(seed_index + 1)[seed_index],
        route,
        weather,
    );
    let (vehicles, walkers) = sim::map::town::default_traffic(town_name);
    let mut sc = Scenario::new(
        routes[route].route.clone(),
        weather,
        vehicles,
        walkers,
        seed,
    );
    sc.terminal_reward = TerminalReward::None;
    sc.bev = Some(sim::BevConfig::new(bev as usize));
    let mut env = sim::Env::new(graph, sc);
    policy.reset(seed);
    for step in 0.. {
        let o = env.observation().context("observation")?;
        let obs = agent_core::Observation {
            bev: o.bev.data().to_vec(),
            measurements: o.measurements.to_array().to_vec(),
        };
        let bev_config = o.bev.config();
        let a = policy.act(&obs)?;
        let r = env.step(a);
        if step % 10 == 0 {
            // What the encoder's pre-training asked it to see: how close the nearest vehicle,
            // walker, red / yellow and green stop line on the route ahead are (0: none).
            let [hv, hw, hs, hg] = sim::bev::route_hazards(&obs.bev, bev_config);
            println!(
                "t {:6.1} x {:7.1} y {:7.1} v {:5.2} steer {:+.3} accel {:+.3} completion {:.1} of {:.0} m \
                 hazards v {hv:.2} w {hw:.2} s {hs:.2} g {hg:.2}",
                r.time, r.ego.pose.pos.x, r.ego.pose.pos.y, r.ego.speed, a.steer, a.accel,
                r.progress.completion, r.progress.route_length
            );
        }
        for e in &r.events {
            println!(
                "  EVENT {:?} at t {:.1} pos {:?} other {:?} speed {:.2}",
                e.kind, e.time, e.position, e.other, r.ego.speed
            );
        }
        if let Some(t) = r.termination {
            println!("END {t:?} at step {step}");
            break;
        }
    }
    Ok(())
}
