//! The evaluation harness: byte-identical JSONL whatever the thread count, hand-computed
//! aggregates, and clear command-line errors.

use std::process::Command;

use benchmark::eval::{self, EpisodeRow, EvalConfig};
use indicatif::ProgressBar;
use sim::infractions::{Infraction, InfractionKind, Progress, Termination};
use sim::map::load_embedded;
use sim::score::RouteScore;
use sim::weather::Weather;

fn jsonl(threads: usize) -> Vec<u8> {
    // The expert in downtown's traffic: lights, junction yielding and walkers all take part.
    let town = load_embedded("downtown").expect("town");
    let routes = eval::town_routes(&town, Some(3)).expect("routes");
    let mut cfg = EvalConfig::new("expert", "downtown", 2);
    cfg.max_steps = Some(300);
    let rows = eval::run_grid(
        std::sync::Arc::new(town.graph.clone()),
        &routes,
        &cfg,
        Some(threads),
        &ProgressBar::hidden(),
    )
    .expect("grid");
    assert_eq!(rows.len(), 6);
    let mut out = Vec::new();
    eval::write_jsonl(&rows, &mut out).expect("write");
    // The rows read back equal the rows written.
    let back = eval::read_jsonl(std::str::from_utf8(&out).expect("utf8")).expect("read");
    assert_eq!(back, rows);
    out
}

#[test]
fn same_grid_gives_byte_identical_jsonl_with_one_and_two_threads() {
    let one = jsonl(1);
    let two = jsonl(2);
    assert!(one == two, "JSONL differs between 1 and 2 threads");
    let text = String::from_utf8(one).expect("utf8");
    let rows = eval::read_jsonl(&text).expect("rows");
    // Grid order: seeds, then routes; weathers cycled over routes.
    let order: Vec<(u64, usize)> = rows.iter().map(|r| (r.seed, r.route)).collect();
    assert_eq!(
        order,
        vec![
            (1_000_001, 0),
            (1_000_001, 1),
            (1_000_001, 2),
            (1_000_002, 0),
            (1_000_002, 1),
            (1_000_002, 2)
        ]
    );
    assert_eq!(rows[1].weather, Weather::TRAINING[1]);
    assert!(rows.iter().all(|r| r.steps <= 300 && r.steps > 0));
    // Different grid seeds give different episodes of the same route.
    assert_ne!(rows[0].episode_seed, rows[3].episode_seed);
}

fn row(seed: u64, completion: f32, kinds: &[InfractionKind], normalized: f64) -> EpisodeRow {
    let events: Vec<Infraction> = kinds
        .iter()
        .map(|&kind| Infraction {
            kind,
            time: 0.0,
            position: [0.0, 0.0],
            other: None,
        })
        .collect();
    let progress = Progress {
        completion,
        route_length: 1000.0,
        outside_lanes_m: 0.0,
        completed: completion >= 100.0,
    };
    let termination = if completion >= 100.0 {
        Termination::Completed
    } else {
        Termination::Blocked
    };
    EpisodeRow {
        policy: "hand".into(),
        town: "hamlet".into(),
        route: 0,
        route_name: "r".into(),
        weather: Weather::ClearNoon,
        seed,
        episode_seed: 0,
        route_length_m: 1000.0,
        score: RouteScore::new(&progress, &events, Some(termination)),
        termination,
        steps: 100,
        episode_return: normalized * 100.0,
        normalized_reward: normalized,
        clamped_actions: 0,
    }
}

#[test]
fn aggregate_is_mean_and_sample_std_over_seeds_of_per_route_means() {
    use InfractionKind::{CollisionVehicle as V, RedLight as R};
    let rows = vec![
        // Seed 1: DS 100 and 50 → 75; success 50 %; RC 75; IS 100; NR 0.6.
        row(1, 100.0, &[], 0.8),
        row(1, 50.0, &[], 0.4),
        // Seed 2: DS 60 and 100 → 80; success 50 %; RC 100; IS 80; NR 0.6.
        row(2, 100.0, &[V], 0.5),
        row(2, 100.0, &[], 0.7),
        // Seed 3: DS 60 × 0.6 × 0.7 = 25.2 and 0 → 12.6; success 0; RC 30; IS 71; NR 0.1.
        row(3, 60.0, &[V, R], 0.2),
        row(3, 0.0, &[], 0.0),
    ];
    let a = eval::aggregate(&rows);
    let close = |a: f64, b: f64| assert!((a - b).abs() < 1e-9, "{a} != {b}");
    let ds: Vec<f64> = a.per_seed.iter().map(|s| s.metrics.driving_score).collect();
    assert_eq!(a.per_seed.len(), 3);
    for (x, y) in ds.iter().zip([75.0, 80.0, 12.6]) {
        close(*x, y);
    }
    close(a.mean.driving_score, 55.866_666_666_666_67);
    close(a.std.driving_score, 37.553_339_842_593_67);
    close(a.mean.success_rate, 33.333_333_333_333_336);
    close(a.std.success_rate, 28.867_513_459_481_287);
    close(a.mean.route_completion, 68.333_333_333_333_33);
    close(a.std.route_completion, 35.472_994_422_987_94);
    close(a.mean.infraction_score, 83.666_666_666_666_67);
    close(a.std.infraction_score, 14.843_629_385_474_879);
    close(a.mean.normalized_reward, 0.433_333_333_333_333_35);
    close(a.std.normalized_reward, 0.288_675_134_594_812_87);
    // One seed: std 0.
    let one = eval::aggregate(&rows[..2]);
    close(one.mean.driving_score, 75.0);
    assert_eq!(one.std, eval::Metrics::default());
}

#[test]
fn seeds_and_weathers_follow_the_conventions() {
    let seeds = sim::rng::evaluation_seeds(3);
    assert_eq!(seeds, vec![1_000_001, 1_000_002, 1_000_003]);
    assert!(seeds.iter().all(|&s| sim::rng::is_evaluation_seed(s)));
    assert!(!sim::rng::is_evaluation_seed(sim::rng::DATA_SEED_MAX));
    assert_eq!(eval::parse_weathers("training").unwrap(), Weather::TRAINING);
    assert_eq!(eval::parse_weathers("test").unwrap(), Weather::TEST);
    assert_eq!(
        eval::parse_weathers("clearnoon, WetSunset").unwrap(),
        vec![Weather::ClearNoon, Weather::WetSunset]
    );
    assert_eq!(eval::default_weathers("gridtown"), Weather::TEST);
    let mut cfg = EvalConfig::new("follower", "hamlet", 2);
    cfg.pairing = eval::WeatherPairing::Cross;
    assert_eq!(eval::grid(&cfg, 3).len(), 2 * 3 * 4);
    cfg.pairing = eval::WeatherPairing::Cycle;
    assert_eq!(eval::grid(&cfg, 3).len(), 2 * 3);
    // Episode seeds depend on every part of the cell.
    let e = eval::episode_seed(1_000_001, 0, Weather::ClearNoon);
    assert_ne!(e, eval::episode_seed(1_000_002, 0, Weather::ClearNoon));
    assert_ne!(e, eval::episode_seed(1_000_001, 1, Weather::ClearNoon));
    assert_ne!(e, eval::episode_seed(1_000_001, 0, Weather::WetNoon));
}

fn cli(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_benchmark"))
        .args(args)
        .output()
        .expect("run the benchmark binary");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn cli_argument_errors_are_clear() {
    let err = |args: &[&str], needles: &[&str]| {
        let (ok, _, stderr) = cli(args);
        assert!(!ok, "{args:?} should fail");
        for n in needles {
            assert!(stderr.contains(n), "{args:?}: '{n}' not in: {stderr}");
        }
    };
    err(
        &["eval", "--policy", "nope", "--town", "hamlet"],
        &["unknown policy 'nope'", "follower"],
    );
    err(
        &["eval", "--policy", "follower", "--town", "atlantis"],
        &["unknown town 'atlantis'", "hamlet", "gridtown"],
    );
    err(
        &[
            "eval",
            "--policy",
            "follower",
            "--town",
            "hamlet",
            "--weathers",
            "Sunny",
        ],
        &["unknown weather 'Sunny'", "training", "ClearNoon"],
    );
    err(
        &[
            "eval",
            "--policy",
            "follower",
            "--net",
            "/no/such/file.net.xml",
        ],
        &["/no/such/file.net.xml"],
    );
    err(
        &["eval", "--policy", "follower"],
        &["exactly one of --town"],
    );
    err(
        &[
            "eval",
            "--policy",
            "follower",
            "--town",
            "hamlet",
            "--net",
            "x.net.xml",
        ],
        &["cannot be used with"],
    );
    err(
        &[
            "eval", "--policy", "follower", "--town", "hamlet", "--routes", "99",
        ],
        &["only 24 routes"],
    );
}

#[test]
fn cli_json_report_has_mean_and_std() {
    let (ok, stdout, stderr) = cli(&[
        "eval",
        "--policy",
        "follower",
        "--town",
        "hamlet",
        "--routes",
        "2",
        "--seeds",
        "2",
        "--max-steps",
        "60",
        "--threads",
        "2",
        "--json",
    ]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    for part in ["mean", "std"] {
        for key in [
            "driving_score",
            "success_rate",
            "route_completion",
            "infraction_score",
            "normalized_reward",
        ] {
            assert!(v[part][key].is_number(), "{part}.{key} missing in {v}");
        }
    }
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["seeds"][0], 1_000_001);
}

/// A stateless learned policy for the lockstep tests: speed control towards 4 m/s from the
/// measurement vector, a steer read off the BEV (so both inputs matter), no network.
struct SpeedKeeper;

impl agent_core::LearnedPolicy for SpeedKeeper {
    fn name(&self) -> &str {
        "speed_keeper"
    }
    fn reset(&mut self, _seed: u64) {}
    fn act(&mut self, obs: &agent_core::Observation) -> anyhow::Result<sim::Action> {
        let v = obs.measurements[4];
        let lit = obs.bev.iter().filter(|&&b| b > 0).count() as f32 / obs.bev.len() as f32;
        Ok(sim::Action::new(
            0.2 * (lit - 0.1),
            (4.0 - v).clamp(-1.0, 1.0) * 0.5,
        ))
    }
    fn save(&self, _dir: &std::path::Path) -> anyhow::Result<()> {
        Ok(())
    }
    fn stateless(&self) -> bool {
        true
    }
}

fn speed_keeper_obs(env: &sim::Env) -> agent_core::Observation {
    let o = env.observation().expect("observations are on");
    agent_core::Observation {
        bev: o.bev.data().to_vec(),
        measurements: o.measurements.to_array().to_vec(),
    }
}

fn lockstep_setup() -> (
    std::sync::Arc<sim::map::LaneGraph>,
    Vec<eval::EvalRoute>,
    EvalConfig,
) {
    let town = load_embedded("downtown").expect("town");
    let routes = eval::town_routes(&town, Some(3)).expect("routes");
    let mut cfg = EvalConfig::new("speed_keeper", "downtown", 2);
    cfg.max_steps = Some(120);
    cfg.bev = Some(sim::BevConfig::new(64));
    (std::sync::Arc::new(town.graph.clone()), routes, cfg)
}

fn lockstep_jsonl(threads: usize) -> Vec<u8> {
    let (graph, routes, cfg) = lockstep_setup();
    let rows = eval::run_grid_lockstep(
        graph,
        &routes,
        &cfg,
        Some(threads),
        &ProgressBar::hidden(),
        &mut SpeedKeeper,
        &speed_keeper_obs,
    )
    .expect("lockstep grid");
    let mut out = Vec::new();
    eval::write_jsonl(&rows, &mut out).expect("write");
    out
}

#[test]
fn lockstep_equals_per_episode_evaluation_and_ignores_the_thread_count() {
    let one = lockstep_jsonl(1);
    assert!(
        one == lockstep_jsonl(2),
        "lockstep JSONL differs between 1 and 2 threads"
    );
    // The same policy, one instance per episode through the simulator's Policy trait: a
    // policy without batched arithmetic gives the very same rows.
    let (graph, routes, cfg) = lockstep_setup();
    let make = || -> anyhow::Result<Box<dyn sim::policy::Policy>> {
        Ok(Box::new(agent_core::SimPolicy::new(
            SpeedKeeper,
            speed_keeper_obs,
        )))
    };
    let rows = eval::run_grid_with(graph, &routes, &cfg, Some(2), &ProgressBar::hidden(), &make)
        .expect("per-episode grid");
    let mut per_episode = Vec::new();
    eval::write_jsonl(&rows, &mut per_episode).expect("write");
    assert!(one == per_episode, "lockstep and per-episode rows differ");
    assert_eq!(rows.len(), 6);
    assert!(
        rows.iter().any(|r| r.steps > 50),
        "the episodes drive a while"
    );
}
