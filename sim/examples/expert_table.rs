//! Scores the scripted expert on the embedded towns' routes with default traffic.
//!
//! `cargo run --release -p sim --example expert_table -- [--towns a,b] [--seeds N]
//! [--routes N] [--events]`: every route of each town (or the first N) × seeds 0..N, training
//! weathers in the training towns and the test weathers in the test town (cycled by route and
//! seed). Prints one table row per town and, with `--events`, every route's infractions.

use std::sync::Arc;

use rayon::prelude::*;
use sim::expert::{Expert, ExpertConfig};
use sim::infractions::Infraction;
use sim::map::town::{default_traffic, is_training_town, load_embedded, EMBEDDED_TOWNS};
use sim::policy::{Policy, PolicyInput};
use sim::score::{summarise, InfractionCounts, RouteScore};
use sim::weather::Weather;
use sim::{Env, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let towns: Vec<String> = get("--towns")
        .map(|s| s.split(',').map(String::from).collect())
        .unwrap_or_else(|| EMBEDDED_TOWNS.iter().map(|s| s.to_string()).collect());
    let seeds: u64 = get("--seeds").and_then(|s| s.parse().ok()).unwrap_or(3);
    let max_routes: usize = get("--routes")
        .and_then(|s| s.parse().ok())
        .unwrap_or(usize::MAX);
    let only_route: Option<usize> = get("--route").and_then(|s| s.parse().ok());
    let show = args.iter().any(|a| a == "--events");
    // `--trace T0,T1` with `--route R --seed S`: print every step between T0 and T1 [s].
    let trace: Option<(f32, f32)> = get("--trace").map(|s| {
        let v: Vec<f32> = s.split(',').map(|x| x.parse().expect("time")).collect();
        (v[0], v[1])
    });
    let empty = args.iter().any(|a| a == "--empty");
    // `--cfg a=1,b=2`: override expert config fields (a few tuning knobs).
    let mut cfg = ExpertConfig::default();
    if let Some(c) = get("--cfg") {
        for kv in c.split(',') {
            let (k, v) = kv.split_once('=').expect("key=value");
            let v: f32 = v.parse().expect("number");
            match k {
                "lookahead_base" => cfg.lookahead_base = v,
                "lookahead_gain" => cfg.lookahead_gain = v,
                "curve_shift" => cfg.curve_shift = v,
                "curve_shift_max" => cfg.curve_shift_max = v,
                "right_turn_shift" => cfg.right_turn_shift = v,
                "lateral_accel" => cfg.lateral_accel = v,
                "corridor_margin" => cfg.corridor_margin = v,
                "walker_margin" => cfg.walker_margin = v,
                _ => panic!("unknown field {k}"),
            }
        }
    }
    let only_seed: Option<u64> = get("--seed").and_then(|s| s.parse().ok());
    println!(
        "{:<10} {:>6} {:>7} {:>7} {:>7} {:>7}  {:>4} {:>4} {:>4} {:>4} {:>4} {:>4} {:>4} {:>4}",
        "town",
        "runs",
        "DS",
        "SR",
        "RC",
        "IS",
        "walk",
        "veh",
        "lay",
        "red",
        "stop",
        "dev",
        "blk",
        "tout"
    );
    for town_name in &towns {
        let town = load_embedded(town_name).expect("town");
        let map = Arc::new(town.graph.clone());
        let (nv, nw) = if empty {
            (0, 0)
        } else {
            default_traffic(town_name)
        };
        let weathers: Vec<Weather> = if is_training_town(town_name) {
            Weather::TRAINING.to_vec()
        } else {
            Weather::TEST.to_vec()
        };
        let routes: Vec<usize> = match only_route {
            Some(r) => vec![r],
            None => (0..town.routes.len().min(max_routes)).collect(),
        };
        let jobs: Vec<(usize, u64)> = routes
            .iter()
            .flat_map(|&r| (0..seeds).map(move |s| (r, s)))
            .filter(|&(_, s)| only_seed.is_none_or(|o| o == s))
            .collect();
        let results: Vec<(usize, u64, RouteScore, Vec<Infraction>, f32)> = jobs
            .par_iter()
            .map(|&(r, seed)| {
                let route = town.plan(r).expect("route plans");
                let weather = weathers[(r + seed as usize) % weathers.len()];
                let sc = Scenario::new(route, weather, nv, nw, seed);
                let mut env = Env::new(map.clone(), sc);
                let mut expert = Expert::new(cfg);
                expert.reset(seed);
                let mut events = Vec::new();
                loop {
                    let a = expert.act(&PolicyInput::new(&env));
                    if let Some((t0, t1)) = trace {
                        let t = env.time();
                        if t >= t0 && t <= t1 {
                            let e = env.ego_state();
                            let st = expert.last_step().expect("acted");
                            let line = &env.scenario().route.line;
                            let pr = line.project(e.pose.pos);
                            let he = sim::geom::wrap_angle(line.heading_at(pr.s) - e.pose.yaw);
                            let off = sim::geom::box_corners(&e.pose, 2.45, 1.05)
                                .iter()
                                .filter(|p| !env.map().is_drivable(**p))
                                .count();
                            print!("he={he:.2} off={off} ");
                            let nw = env
                                .walkers()
                                .walkers
                                .iter()
                                .map(|w| (w.pose.pos.distance(e.pose.pos), w))
                                .min_by(|a, b| a.0.total_cmp(&b.0));
                            if let Some((d, w)) = nw {
                                print!(
                                    "[walker {} d={d:.1} ({:.1},{:.1}) yaw={:.2} {:?}] ",
                                    w.id, w.pose.pos.x, w.pose.pos.y, w.pose.yaw,
                                    matches!(w.mode, sim::walkers::WalkerMode::Jaywalking { .. })
                                );
                            }
                            if let Some(id) = get("--walker").and_then(|x| x.parse::<usize>().ok()) {
                                let w = &env.walkers().walkers[id];
                                print!("[W{id} ({:.2},{:.2}) {:?}] ", w.pose.pos.x, w.pose.pos.y, w.mode);
                            }
                            let near = env
                                .traffic()
                                .vehicles
                                .iter()
                                .map(|v| (v.pose(env.map()).pos.distance(e.pose.pos), v))
                                .min_by(|a, b| a.0.total_cmp(&b.0));
                            if let Some((d, v)) = near {
                                let p = v.pose(env.map());
                                print!(
                                    "[veh {} d={d:.1} ({:.1},{:.1}) yaw={:.2} v={:.1} lane={} res={}] ",
                                    v.id, p.pos.x, p.pos.y, p.yaw, v.speed,
                                    env.map().lane(v.lane).name, v.reserved
                                );
                            }
                            println!(
                                "t={t:.1} pos=({:.1},{:.1}) yaw={:.2} v={:.2} vt={:.2} a=({:.2},{:.2}) {:?} ct={:.2} ri={}",
                                e.pose.pos.x, e.pose.pos.y, e.pose.yaw, e.speed, st.target_speed,
                                a.steer, a.accel, st.hazard, st.cross_track, env.monitor().route_index()
                            );
                        }
                    }
                    let res = env.step(a);
                    events.extend(res.events.iter().copied());
                    if let Some(term) = res.termination {
                        let score = RouteScore::new(&res.progress, &events, Some(term));
                        return (r, seed, score, events, res.time);
                    }
                }
            })
            .collect();
        let scores: Vec<RouteScore> = results.iter().map(|r| r.2).collect();
        let sum = summarise(&scores);
        let mut c = InfractionCounts::default();
        for s in &scores {
            let i = s.infractions;
            c.collision_walker += i.collision_walker;
            c.collision_vehicle += i.collision_vehicle;
            c.collision_layout += i.collision_layout;
            c.red_light += i.red_light;
            c.stop_sign += i.stop_sign;
            c.route_deviation += i.route_deviation;
            c.agent_blocked += i.agent_blocked;
            c.timeout += i.timeout;
        }
        println!(
            "{:<10} {:>6} {:>7.1} {:>7.1} {:>7.1} {:>7.1}  {:>4} {:>4} {:>4} {:>4} {:>4} {:>4} {:>4} {:>4}",
            town_name,
            sum.routes,
            sum.driving_score,
            sum.success_rate,
            sum.route_completion,
            sum.infraction_score,
            c.collision_walker,
            c.collision_vehicle,
            c.collision_layout,
            c.red_light,
            c.stop_sign,
            c.route_deviation,
            c.agent_blocked,
            c.timeout
        );
        if show {
            for (r, seed, s, ev, time) in &results {
                if ev.is_empty() {
                    continue;
                }
                println!(
                    "  route {r:2} seed {seed}: DS {:.1} RC {:.1} t {time:.1}s",
                    s.driving_score, s.route_completion
                );
                for e in ev {
                    println!(
                        "    {:?} t={:.1} at ({:.1}, {:.1}) {:?}",
                        e.kind, e.time, e.position[0], e.position[1], e.other
                    );
                }
            }
        }
    }
}
