//! Background traffic in every embedded town: with the town's default counts, 1000 steps
//! give no collision among background vehicles and no red-light run by them, and traffic
//! keeps flowing.

use std::sync::Arc;

use sim::map::town::{default_traffic, load_embedded, EMBEDDED_TOWNS};
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

fn run_town(name: &str, weather: Weather, seed: u64) {
    let town = load_embedded(name).expect("embedded town loads");
    let (vehicles, walkers) = default_traffic(name);
    let graph = Arc::new(town.graph.clone());
    let route = town.plan(0).expect("route 0 plans");
    let mut env = Env::new(
        graph,
        Scenario::new(route, weather, vehicles, walkers, seed),
    );
    assert_eq!(
        env.traffic().vehicles.len(),
        vehicles,
        "{name}: all vehicles spawn"
    );
    assert_eq!(
        env.walkers().walkers.len(),
        walkers,
        "{name}: all walkers spawn"
    );
    let follower = RouteFollower::default();
    let (mut vv, mut runs, mut moving) = (0, 0, 0.0);
    for k in 0..1000 {
        let a = follower.drive(&env);
        let ended = env.step(a).termination.is_some();
        if k >= 800 {
            let v = &env.traffic().vehicles;
            moving += v.iter().filter(|v| v.speed > 0.5).count() as f32 / v.len() as f32;
        }
        if ended {
            vv += env.background_contacts().vehicle_vehicle;
            runs += env.traffic().stats.red_light_runs;
            env.reset();
        }
    }
    vv += env.background_contacts().vehicle_vehicle;
    runs += env.traffic().stats.red_light_runs;
    let moving = moving / 200.0;
    eprintln!(
        "{name} {weather:?}: moving share {moving:.2}, stats {:?}",
        env.traffic().stats
    );
    assert_eq!(
        vv, 0,
        "{name}: background vehicles collided with each other"
    );
    assert_eq!(runs, 0, "{name}: background vehicles ran red lights");
    assert!(
        moving > 0.3,
        "{name}: only {moving:.2} of the vehicles keep moving"
    );
}

#[test]
fn background_traffic_is_safe_in_every_embedded_town() {
    for name in EMBEDDED_TOWNS {
        run_town(name, Weather::ClearNoon, 1);
    }
}

#[test]
fn background_traffic_is_safe_in_rain() {
    for name in ["downtown", "gridtown"] {
        run_town(name, Weather::HardRainNoon, 2);
    }
}
