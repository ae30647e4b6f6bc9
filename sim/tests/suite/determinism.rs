//! Golden determinism digests, one per part (ego, vehicles, walkers), in the manner of
//! rapier's golden tests: 3 episodes of 1000 steps in `downtown` with 40 vehicles and 20
//! walkers. The per-step digests are chained; the chains are pinned below, and must be the
//! same on a re-run, after re-creating the `Env` rather than resetting it, and with episodes
//! run on rayon pools of 1 and 2 threads.
//!
//! When a deliberate change to the simulation moves these numbers, run
//! `cargo test --release -p sim --test suite determinism -- --nocapture` and copy the printed values.

use std::sync::Arc;

use rayon::prelude::*;
use sim::env::PartDigests;
use sim::map::town::load_embedded;
use sim::map::LaneGraph;
use sim::pilot::RouteFollower;
use sim::rng::Digest;
use sim::weather::Weather;
use sim::{Env, Scenario};

/// Pinned chained digests (ego, vehicles, walkers) of episodes 0, 1, 2. The vehicles digests
/// of episodes 0 and 1 moved when background traffic began to see the ego along its lanes
/// (`sim::traffic`), not only in a straight corridor ahead.
const GOLDEN: [[u64; 3]; 3] = [
    [
        10919583156613693456,
        7501792529841206864,
        7376672668653141589,
    ],
    [
        8823423997558740478,
        7702645277155299155,
        18332707272231980970,
    ],
    [
        10656049561984096923,
        5308764503357894751,
        12659320009949703495,
    ],
];

const STEPS: usize = 1000;

fn scenario(routes: &[sim::map::Route], episode: usize) -> Scenario {
    let weather = Weather::TRAINING[episode % 4];
    Scenario::new(
        routes[episode].clone(),
        weather,
        40,
        20,
        100 + episode as u64,
    )
}

/// Runs an episode for STEPS steps (resetting if it ends early) and chains the part digests.
fn run(env: &mut Env) -> [u64; 3] {
    let f = RouteFollower {
        speed: 6.0,
        ..Default::default()
    };
    let mut chains = [Digest::default(), Digest::default(), Digest::default()];
    for _ in 0..STEPS {
        let a = f.drive(env);
        if env.step(a).termination.is_some() {
            env.reset();
        }
        let PartDigests {
            ego,
            vehicles,
            walkers,
        } = env.part_digests();
        for (c, x) in chains.iter_mut().zip([ego, vehicles, walkers]) {
            c.u64(x);
        }
    }
    [chains[0].0, chains[1].0, chains[2].0]
}

fn setup() -> (Arc<LaneGraph>, Vec<sim::map::Route>) {
    let town = load_embedded("downtown").expect("downtown loads");
    let routes = (0..3).map(|i| town.plan(i).expect("plans")).collect();
    (Arc::new(town.graph.clone()), routes)
}

fn run_on_pool(
    threads: usize,
    graph: &Arc<LaneGraph>,
    routes: &[sim::map::Route],
) -> Vec<[u64; 3]> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        (0..3)
            .into_par_iter()
            .map(|e| run(&mut Env::new(graph.clone(), scenario(routes, e))))
            .collect()
    })
}

#[test]
fn episodes_match_the_golden_digests_in_any_thread_count() {
    let (graph, routes) = setup();
    let one = run_on_pool(1, &graph, &routes);
    println!("const GOLDEN: [[u64; 3]; 3] = {one:?};");
    let two = run_on_pool(2, &graph, &routes);
    assert_eq!(one, two, "1 and 2 threads differ");
    for (e, (got, want)) in one.iter().zip(GOLDEN.iter()).enumerate() {
        for (part, name) in ["ego", "vehicles", "walkers"].iter().enumerate() {
            assert_eq!(
                got[part], want[part],
                "episode {e}: the {name} digest changed"
            );
        }
    }
}

#[test]
fn reset_equals_recreate() {
    let (graph, routes) = setup();
    let mut env = Env::new(graph.clone(), scenario(&routes, 1));
    let first = run(&mut env);
    env.reset();
    let after_reset = run(&mut env);
    let recreated = run(&mut Env::new(graph.clone(), scenario(&routes, 1)));
    assert_eq!(first, after_reset, "reset does not restore the episode");
    assert_eq!(
        first, recreated,
        "a re-created Env differs from a reset one"
    );
}
