//! The scripted expert: clean routes in empty towns, lights, stop signs, the drivable area,
//! a fast scored smoke run with default traffic, determinism and noise labels. The full
//! measurement (every route, 3 seeds) is the ignored `expert_full_table` and the
//! `expert_table` example.

use std::sync::Arc;

use sim::expert::{Expert, ExpertConfig, ExpertStep, Hazard, NoiseConfig};
use sim::infractions::{Infraction, InfractionKind, Termination};
use sim::map::town::{default_traffic, is_training_town, load_embedded, Town, EMBEDDED_TOWNS};
use sim::map::LaneGraph;
use sim::policy::{Policy, PolicyInput};
use sim::score::{summarise, RouteScore};
use sim::weather::Weather;
use sim::{Action, Env, Scenario};

/// What one episode gave.
struct Run {
    events: Vec<Infraction>,
    termination: Termination,
    score: RouteScore,
    actions: Vec<Action>,
    /// Steps standing still (< 0.1 m/s) with a light as the binding hazard.
    light_stops: usize,
    /// Steps standing still with a stop sign as the binding hazard.
    sign_stops: usize,
    /// Steps whose executed action differs from the label.
    perturbed: usize,
    /// The first step at which a light was the binding hazard.
    first_light_step: Option<usize>,
    /// Steps after which a corner of the ego's box was off the drivable area (no infraction
    /// under LB1's rules, unless it reaches the building line, but not how the expert drives).
    off_road_steps: usize,
}

fn town(name: &str) -> (Town, Arc<LaneGraph>) {
    let t = load_embedded(name).expect("embedded town loads");
    let g = Arc::new(t.graph.clone());
    (t, g)
}

fn weather_for(town: &str, route: usize, seed: u64) -> Weather {
    let set: &[Weather] = if is_training_town(town) {
        &Weather::TRAINING
    } else {
        &Weather::TEST
    };
    set[(route + seed as usize) % set.len()]
}

/// Drives one episode of `route` in an empty town, clear noon, seed 0, calling `each` before
/// every step with the environment and the expert's step record; returns how it ended.
fn drive_empty(
    t: &Town,
    g: &Arc<LaneGraph>,
    route: usize,
    cfg: ExpertConfig,
    mut each: impl FnMut(&Env, &ExpertStep),
) -> Termination {
    let r = t.plan(route).expect("route plans");
    let mut env = Env::new(g.clone(), Scenario::new(r, Weather::ClearNoon, 0, 0, 0));
    let mut expert = Expert::new(cfg);
    expert.reset(0);
    loop {
        let a = expert.act(&PolicyInput::new(&env));
        each(&env, &expert.last_step().expect("act records its step"));
        if let Some(term) = env.step(a).termination {
            return term;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run(
    t: &Town,
    g: &Arc<LaneGraph>,
    route: usize,
    traffic: (usize, usize),
    seed: u64,
    weather: Weather,
    cfg: ExpertConfig,
) -> Run {
    run_at(t, g, route, traffic, seed, weather, cfg, sim::reward::V_MAX)
}

/// [`run`] with the scenario's v_max (the reward's speed cap and the expert's top speed).
#[allow(clippy::too_many_arguments)]
fn run_at(
    t: &Town,
    g: &Arc<LaneGraph>,
    route: usize,
    traffic: (usize, usize),
    seed: u64,
    weather: Weather,
    cfg: ExpertConfig,
    max_speed: f32,
) -> Run {
    let r = t.plan(route).expect("route plans");
    let mut sc = Scenario::new(r, weather, traffic.0, traffic.1, seed);
    sc.max_speed = max_speed;
    let mut env = Env::new(g.clone(), sc);
    let mut expert = Expert::new(cfg);
    expert.reset(seed);
    let mut out = Run {
        events: Vec::new(),
        termination: Termination::StepLimit,
        score: RouteScore::new(&env.monitor().progress(), &[], None),
        actions: Vec::new(),
        light_stops: 0,
        sign_stops: 0,
        perturbed: 0,
        first_light_step: None,
        off_road_steps: 0,
    };
    loop {
        let a = expert.act(&PolicyInput::new(&env));
        let st = expert.last_step().expect("act records its step");
        assert_eq!(st.executed, a);
        assert_eq!(expert.label(), Some(st.label));
        if st.executed != st.label {
            out.perturbed += 1;
        }
        if st.hazard == Some(Hazard::Light) && out.first_light_step.is_none() {
            out.first_light_step = Some(out.actions.len());
        }
        if env.ego_state().speed < 0.1 {
            match st.hazard {
                Some(Hazard::Light) => out.light_stops += 1,
                Some(Hazard::StopSign) => out.sign_stops += 1,
                _ => {}
            }
        }
        out.actions.push(a);
        let res = env.step(a);
        out.events.extend(res.events.iter().copied());
        let vp = env.scenario().vehicle;
        let corners = sim::geom::box_corners(&res.ego.pose, vp.length / 2.0, vp.width / 2.0);
        if corners.iter().any(|c| !env.map().is_drivable(*c)) {
            out.off_road_steps += 1;
        }
        if let Some(term) = res.termination {
            out.termination = term;
            out.score = RouteScore::new(&res.progress, &out.events, Some(term));
            return out;
        }
    }
}

fn kinds(events: &[Infraction]) -> Vec<InfractionKind> {
    events.iter().map(|e| e.kind).collect()
}

#[test]
fn completes_a_route_in_an_empty_town_without_infractions() {
    let (t, g) = town("downtown");
    let r = run(
        &t,
        &g,
        0,
        (0, 0),
        0,
        Weather::ClearNoon,
        ExpertConfig::default(),
    );
    assert_eq!(r.termination, Termination::Completed);
    assert!(r.events.is_empty(), "events: {:?}", r.events);
    assert_eq!(r.score.driving_score, 100.0);
}

#[test]
fn stops_for_red_lights_and_never_runs_one() {
    let (t, g) = town("downtown");
    let mut light_stops = 0;
    for route in 0..6 {
        let r = run(
            &t,
            &g,
            route,
            (0, 0),
            0,
            Weather::ClearNoon,
            ExpertConfig::default(),
        );
        assert_eq!(r.termination, Termination::Completed, "route {route}");
        assert!(
            !kinds(&r.events).contains(&InfractionKind::RedLight),
            "route {route}: {:?}",
            r.events
        );
        light_stops += r.light_stops;
    }
    assert!(light_stops > 0, "never stood still at a red light");
}

#[test]
fn stops_at_stop_signs() {
    let (t, g) = town("hamlet");
    assert_eq!(g.stop_signs.len(), 6);
    let mut sign_stops = 0;
    for route in 0..8 {
        let r = run(
            &t,
            &g,
            route,
            (0, 0),
            0,
            Weather::ClearNoon,
            ExpertConfig::default(),
        );
        assert_eq!(r.termination, Termination::Completed, "route {route}");
        assert!(
            !kinds(&r.events).contains(&InfractionKind::StopSign),
            "route {route}: {:?}",
            r.events
        );
        sign_stops += r.sign_stops;
    }
    assert!(sign_stops > 0, "never stood still at a stop sign");
}

#[test]
fn stays_on_the_drivable_area_on_every_route() {
    for name in EMBEDDED_TOWNS {
        let (t, g) = town(name);
        for route in 0..t.routes.len() {
            let w = weather_for(name, route, 0);
            let r = run(&t, &g, route, (0, 0), 0, w, ExpertConfig::default());
            assert!(
                r.events.is_empty(),
                "{name} route {route} ({w:?}): {:?}",
                r.events
            );
            assert_eq!(
                r.off_road_steps, 0,
                "{name} route {route} ({w:?}): a corner off the drivable area"
            );
            assert_eq!(
                r.termination,
                Termination::Completed,
                "{name} route {route}"
            );
        }
    }
}

#[test]
fn drives_two_routes_per_town_in_default_traffic() {
    for name in EMBEDDED_TOWNS {
        let (t, g) = town(name);
        for route in [2, 3] {
            let w = weather_for(name, route, 0);
            let r = run(
                &t,
                &g,
                route,
                default_traffic(name),
                0,
                w,
                ExpertConfig::default(),
            );
            assert_eq!(
                r.termination,
                Termination::Completed,
                "{name} route {route}: {:?}",
                r.events
            );
            assert!(
                r.score.driving_score >= 80.0,
                "{name} route {route}: DS {:.1}, {:?}",
                r.score.driving_score,
                r.events
            );
        }
    }
}

#[test]
fn a_perception_range_delays_the_reaction_to_lights_and_still_stops_for_them() {
    // The BEV shows ~28 m ahead of the front bumper: an expert limited to that reacts to red
    // lights later than with its own ~80 m horizon (summed over the routes: on one route the
    // binding hazard can switch a step earlier), changes its driving, and never runs a light.
    // At Roach's 6 m/s the expert brakes within 10 m and a 28 m range changes nothing, so the
    // scenario lets it drive at the lane limits (v_max 25 m/s), where the range matters.
    let (t, g) = town("downtown");
    let run = |t: &Town, g: &Arc<LaneGraph>, route, traffic, seed, w, cfg| {
        run_at(t, g, route, traffic, seed, w, cfg, 25.0)
    };
    let limited = ExpertConfig {
        perception_range: Some(28.0),
        ..ExpertConfig::default()
    };
    let (mut first_full, mut first_near, mut stops, mut changed) = (0, 0, 0, 0);
    for route in 0..6 {
        let full = run(
            &t,
            &g,
            route,
            (0, 0),
            0,
            Weather::ClearNoon,
            ExpertConfig::default(),
        );
        let near = run(&t, &g, route, (0, 0), 0, Weather::ClearNoon, limited);
        assert_eq!(near.termination, Termination::Completed, "route {route}");
        assert!(
            !kinds(&near.events).contains(&InfractionKind::RedLight),
            "route {route}: {:?}",
            near.events
        );
        stops += near.light_stops;
        changed += usize::from(near.actions != full.actions);
        if let (Some(a), Some(b)) = (full.first_light_step, near.first_light_step) {
            first_full += a;
            first_near += b;
        }
    }
    assert!(stops > 0, "never stood still at a red light");
    assert!(changed > 0, "the range changed nothing");
    assert!(
        first_near > first_full,
        "first light reactions at steps {first_near} (limited) vs {first_full}"
    );
}

#[test]
fn same_seed_same_actions_with_and_without_noise() {
    let (t, g) = town("gridtown");
    let noisy = ExpertConfig {
        noise: Some(NoiseConfig {
            steer_episode_share: 1.0,
            accel_episode_share: 1.0,
            start_delay_share: 0.5,
            ..NoiseConfig::default()
        }),
        ..ExpertConfig::default()
    };
    for cfg in [ExpertConfig::default(), noisy] {
        let a = run(&t, &g, 2, (20, 10), 7, Weather::WetSunset, cfg);
        let b = run(&t, &g, 2, (20, 10), 7, Weather::WetSunset, cfg);
        assert_eq!(a.actions, b.actions);
    }
}

#[test]
fn noise_perturbs_the_executed_action_and_keeps_the_label_clean() {
    let (t, g) = town("boulevard");
    let clean = run(
        &t,
        &g,
        0,
        (0, 0),
        3,
        Weather::ClearNoon,
        ExpertConfig::default(),
    );
    assert_eq!(clean.perturbed, 0);
    let cfg = ExpertConfig {
        noise: Some(NoiseConfig {
            steer_episode_share: 1.0,
            accel_episode_share: 1.0,
            mean_interval_s: 4.0,
            ..NoiseConfig::default()
        }),
        ..ExpertConfig::default()
    };
    let noisy = run(&t, &g, 0, (0, 0), 3, Weather::ClearNoon, cfg);
    assert!(noisy.perturbed > 20, "{} perturbed steps", noisy.perturbed);
    assert!(noisy.actions != clean.actions);
    // The expert recovers from its perturbations.
    assert_eq!(
        noisy.termination,
        Termination::Completed,
        "{:?}",
        noisy.events
    );
}

#[test]
fn start_delays_hold_the_brake_while_the_label_says_go() {
    // Every start from a red light is delayed by 0.5–2 s: the executed action holds the brake,
    // the label goes; then the expert moves off and still completes the route.
    let cfg = ExpertConfig {
        noise: Some(NoiseConfig {
            steer_episode_share: 0.0,
            accel_episode_share: 0.0,
            start_delay_share: 1.0,
            ..NoiseConfig::default()
        }),
        ..ExpertConfig::default()
    };
    let (t, g) = town("downtown");
    let (mut delayed_steps, mut starts) = (0, 0);
    for route in 0..6 {
        let mut run_len = 0;
        let term = drive_empty(&t, &g, route, cfg, |env, st| {
            if st.perturbed {
                assert_eq!(st.executed.accel, sim::expert::HOLD_BRAKE);
                assert!(st.label.accel > 0.0, "a delay while the label holds");
                assert!(env.ego_state().speed < 0.05, "a delay while moving");
                run_len += 1;
            } else if run_len > 0 {
                assert!((5..=20).contains(&run_len), "a delay of {run_len} steps");
                delayed_steps += run_len;
                starts += 1;
                run_len = 0;
            }
        });
        assert_eq!(term, Termination::Completed, "route {route}");
    }
    assert!(
        starts > 0 && delayed_steps >= 5 * starts,
        "{starts} delayed starts"
    );
}

/// The main measurement: every embedded town's 24 routes, default traffic, seeds 0–2,
/// training weathers in the training towns and the test weathers in the test town. Run with
/// `cargo test --release -p sim --test suite expert -- --ignored --nocapture`.
#[test]
#[ignore]
fn expert_full_table() {
    for name in EMBEDDED_TOWNS {
        let (t, g) = town(name);
        let mut scores = Vec::new();
        for route in 0..t.routes.len() {
            for seed in 0..3 {
                let w = weather_for(name, route, seed);
                let r = run(
                    &t,
                    &g,
                    route,
                    default_traffic(name),
                    seed,
                    w,
                    ExpertConfig::default(),
                );
                scores.push(r.score);
            }
        }
        let s = summarise(&scores);
        println!(
            "{name}: DS {:.1} SR {:.1} RC {:.1} IS {:.1}",
            s.driving_score, s.success_rate, s.route_completion, s.infraction_score
        );
        assert!(s.driving_score >= 85.0, "{name}: DS {:.1}", s.driving_score);
        assert!(
            s.route_completion >= 95.0,
            "{name}: RC {:.1}",
            s.route_completion
        );
    }
}

#[test]
fn the_first_label_after_a_light_turns_green_says_go() {
    // A cloned policy sees the light and its speed, not the expert's acceleration ramp: if the
    // step the light turns green were labelled "hold" like the steps before it, standing still
    // at a green light would look like the expert's choice.
    // Going means at least the first step of the jerk-limited ramp from zero acceleration
    // (jerk · DT) in throttle units, rolling resistance aside.
    let cfg = ExpertConfig::default();
    let vp = sim::physics::VehicleParams::default();
    let go = cfg.jerk * sim::env::DT * vp.mass / vp.max_drive_force;
    let (t, g) = town("downtown");
    let mut starts = 0;
    for route in 0..6 {
        let mut held = 0;
        drive_empty(&t, &g, route, cfg, |env, st| {
            let still = env.ego_state().speed < 0.05;
            if still && st.hazard == Some(Hazard::Light) {
                held += 1;
            } else {
                if still && held >= 10 && st.hazard.is_none() {
                    assert!(
                        st.label.accel >= go,
                        "route {route}: first label after a red light {:?}, go is {go}",
                        st.label
                    );
                    starts += 1;
                }
                held = 0;
            }
        });
    }
    assert!(starts > 0, "the expert never waited at a red light");
}

#[test]
fn with_its_nose_over_a_red_line_the_expert_waits_until_green() {
    // LB1 scores a run when the segment behind the centre crosses a red line; a car whose
    // nose is already over it (pushed there, say) must wait, not drive on.
    let (t, g) = town("downtown");
    let map = &t.graph;
    let red_from_start =
        |sig| (0..80).all(|k| map.signal_state(sig, k as f32 * 0.1) == sim::map::LightState::Red);
    let line = map
        .stop_lines
        .iter()
        .find(|l| {
            red_from_start(l.signal)
                && map.stop_lines.iter().filter(|m| m.lane == l.lane).count() == 1
        })
        .expect("a light red for the first 8 s");
    let lane = map.lane(line.lane);
    let end = lane.centre.pose_at(lane.length());
    let hl = sim::physics::VehicleParams::default().length / 2.0;
    let start = end.pos - end.forward() * (hl - 1.0);
    let exit = map.lane(map.lane(line.connectors[0]).successors[0]);
    let goal = exit.centre.point_at(exit.length().min(30.0));
    let route = map.plan_route(start, end.yaw, goal).expect("plans");
    let mut env = Env::new(g.clone(), Scenario::new(route, Weather::ClearNoon, 0, 0, 0));
    let mut expert = Expert::new(ExpertConfig::default());
    expert.reset(0);
    let mid = (line.a + line.b) / 2.0;
    let mut events = Vec::new();
    let mut crossed_at = None;
    for _ in 0..600 {
        let a = expert.act(&PolicyInput::new(&env));
        let r = env.step(a);
        events.extend(r.events.iter().copied());
        let near_tail = r.ego.pose.pos - r.ego.pose.forward() * (0.8 * hl);
        if crossed_at.is_none() && (near_tail - mid).dot(end.forward()) > 0.0 {
            crossed_at = Some(env.time());
        }
        if r.termination.is_some() {
            break;
        }
    }
    let crossed_at = crossed_at.expect("the expert goes on at green");
    assert_ne!(
        map.signal_state(line.signal, crossed_at),
        sim::map::LightState::Red,
        "its tail crossed at {crossed_at} s, at red"
    );
    assert!(
        crossed_at > 8.0,
        "it waited out the red: crossed at {crossed_at} s"
    );
    assert!(
        !kinds(&events).contains(&InfractionKind::RedLight),
        "{events:?}"
    );
}
