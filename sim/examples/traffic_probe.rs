//! Runs background traffic on a SUMO network and prints what happens, contacts among
//! background vehicles included:
//! `cargo run --release -p sim --example traffic_probe -- PATH.net.xml [vehicles] [steps]`.
use std::sync::Arc;

use rand::SeedableRng;
use sim::physics::BodyKind;
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let Some(path) = args.get(1) else {
        eprintln!("usage: traffic_probe PATH.net.xml [vehicles] [steps]");
        std::process::exit(2);
    };
    let vehicles: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(40);
    let steps: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let graph = match sim::map::sumo::load_net(std::path::Path::new(path)) {
        Ok(g) => Arc::new(g),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let route = graph
        .random_route(&mut rng, 300.0, 1500.0, 500)
        .expect("a route");
    let mut env = Env::new(
        graph.clone(),
        Scenario::new(route, Weather::ClearNoon, vehicles, 20, 3),
    );
    let f = RouteFollower::default();
    for k in 0..steps {
        let a = f.drive(&env);
        let r = env.step(a);
        for c in env.last_contacts() {
            if let (BodyKind::Vehicle(a), BodyKind::Vehicle(b)) = (c.a, c.b) {
                let va = &env.traffic().vehicles[a as usize];
                let vb = &env.traffic().vehicles[b as usize];
                let desc = |v: &sim::traffic::Vehicle| {
                    format!(
                        "#{} lane {} ({}) s {:.1} v {:.1} path {:?} res {}",
                        v.id,
                        v.lane,
                        graph.lane(v.lane).name,
                        v.s,
                        v.speed,
                        v.path
                            .iter()
                            .map(|l| graph.lane(*l).name.clone())
                            .collect::<Vec<_>>(),
                        v.reserved
                    )
                };
                println!(
                    "step {k}: contact at {:?}\n   {}\n   {}",
                    c.point,
                    desc(va),
                    desc(vb)
                );
            }
        }
        if r.termination.is_some() {
            env.reset();
        }
    }
    println!(
        "background contacts {:?}, stats {:?}",
        env.background_contacts(),
        env.traffic().stats
    );
}
