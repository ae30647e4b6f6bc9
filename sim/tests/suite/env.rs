//! The environment on a hand-built ring road: routes complete, actions are sanitised,
//! infractions fire with the leaderboard's rules.

use std::sync::Arc;

use glam::Vec2;
use sim::geom::Polyline;
use sim::infractions::{InfractionKind, Termination};
use sim::map::{BoundaryKind, Lane, LaneGraph, MapParts};
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Action, Env, Scenario};

/// A counter-clockwise two-lane ring of radius ~80 m, each lane cut in two halves.
fn ring() -> LaneGraph {
    let arc = |r: f32, a0: f32, a1: f32| {
        let n = 120;
        Polyline::new(
            (0..=n)
                .map(|k| {
                    let a = a0 + (a1 - a0) * k as f32 / n as f32;
                    Vec2::new(r * a.cos(), r * a.sin())
                })
                .collect(),
        )
        .expect("arc")
    };
    let pi = std::f32::consts::PI;
    let mk = |name: &str, line: Polyline, succ: u32, left: Option<u32>, right: Option<u32>| Lane {
        name: name.into(),
        centre: line,
        width: 3.5,
        left_boundary: if left.is_some() {
            BoundaryKind::Broken
        } else {
            BoundaryKind::Solid
        },
        right_boundary: if right.is_some() {
            BoundaryKind::Broken
        } else {
            BoundaryKind::Solid
        },
        speed_limit: 12.0,
        successors: vec![succ],
        predecessors: vec![],
        left_neighbour: left,
        right_neighbour: right,
        junction: None,
        signal: None,
        yields: false,
        stop_sign: None,
        conflicts: vec![],
    };
    // Counter-clockwise travel: the right side is the outside. Outer lane r = 81.75, inner 78.25.
    let lanes = vec![
        mk("outer:a", arc(81.75, 0.0, pi), 1, Some(2), None),
        mk("outer:b", arc(81.75, pi, 2.0 * pi), 0, Some(3), None),
        mk("inner:a", arc(78.25, 0.0, pi), 3, None, Some(0)),
        mk("inner:b", arc(78.25, pi, 2.0 * pi), 2, None, Some(1)),
    ];
    LaneGraph::build(MapParts {
        name: "ring".into(),
        lanes,
        ..Default::default()
    })
    .expect("ring builds")
}

fn scenario(map: &LaneGraph, vehicles: usize, seed: u64) -> Scenario {
    // From the east, counter-clockwise (heading north), three quarters of the way round.
    let route = map
        .plan_route(
            Vec2::new(81.75, 1.0),
            std::f32::consts::FRAC_PI_2,
            Vec2::new(0.0, -81.75),
        )
        .expect("plans");
    Scenario::new(route, Weather::ClearNoon, vehicles, 0, seed)
}

#[test]
fn follower_completes_the_route_without_infractions() {
    let map = Arc::new(ring());
    let sc = scenario(&map, 0, 1);
    let len = sc.route.length();
    assert!(
        (len - 81.75 * 1.5 * std::f32::consts::PI).abs() < 3.0,
        "route length {len}"
    );
    let mut env = Env::new(map, sc);
    let follower = RouteFollower::default();
    let mut events = Vec::new();
    let mut end = None;
    for _ in 0..2000 {
        let a = follower.drive(&env);
        let r = env.step(a);
        events.extend(r.events);
        if let Some(t) = r.termination {
            end = Some((t, r.progress));
            break;
        }
    }
    let (t, progress) = end.expect("the route ends");
    assert_eq!(t, Termination::Completed);
    assert_eq!(progress.completion, 100.0);
    assert!(
        events.is_empty(),
        "no infractions on an empty ring: {events:?}"
    );
    assert_eq!(progress.outside_lanes_m, 0.0);
}

#[test]
fn bad_actions_are_clamped_and_counted() {
    let map = Arc::new(ring());
    let mut env = Env::new(map, scenario(&map_clone(), 0, 2));
    for a in [
        Action::new(f32::NAN, 0.5),
        Action::new(0.0, f32::INFINITY),
        Action::new(-7.0, 0.2),
        Action::new(0.1, 0.3),
    ] {
        let r = env.step(a);
        assert!(r.ego.pose.pos.is_finite() && r.ego.velocity.is_finite());
    }
    assert_eq!(env.clamped_actions(), 3);
    let (a, changed) = Action::new(f32::NEG_INFINITY, f32::NAN).sanitised();
    assert!(changed);
    assert_eq!(a, Action::new(-1.0, 0.0));
}

fn map_clone() -> LaneGraph {
    ring()
}

#[test]
fn standing_still_ends_as_blocked_and_timeout_is_set_by_length() {
    let map = Arc::new(ring());
    let mut sc = scenario(&map, 0, 3);
    sc.criteria.blocked_seconds = 5.0;
    let mut env = Env::new(map.clone(), sc);
    let mut last = None;
    for _ in 0..100 {
        let r = env.step(Action::new(0.0, -1.0));
        if let Some(t) = r.termination {
            last = Some((t, r.events));
            break;
        }
    }
    let (t, events) = last.expect("blocked within 10 s");
    assert_eq!(t, Termination::Blocked);
    assert_eq!(events.len(), 1);
    assert_eq!(events[0].kind, InfractionKind::AgentBlocked);
    assert!(
        (env.time() - 5.1).abs() < 0.01,
        "blocked after 5 s standing, at {}",
        env.time()
    );

    // Timeout: 0.8 s/m × length + 5 s, floored; with blocking disabled.
    let mut sc = scenario(&map, 0, 3);
    sc.criteria.blocked_seconds = f32::INFINITY;
    let expected = (0.8 * sc.route.length() + 5.0).floor();
    let mut env = Env::new(map, sc);
    let t = loop {
        let r = env.step(Action::new(0.0, -1.0));
        if let Some(t) = r.termination {
            break t;
        }
    };
    assert_eq!(t, Termination::Timeout);
    assert!(
        env.time() > expected && env.time() < expected + 0.15,
        "timeout at {} for {expected}",
        env.time()
    );
}

#[test]
fn leaving_the_road_is_outside_the_lanes_and_the_building_line_is_a_layout_collision() {
    let map = Arc::new(ring());
    let sc = scenario(&ring(), 0, 4);
    let (hl, hw) = (sc.vehicle.length / 2.0, sc.vehicle.width / 2.0);
    let mut env = Env::new(map.clone(), sc);
    // Drive straight north off the ring (the route curves left). The outer lane's edge is at
    // r = 83.5 m and the building line 2.5 m beyond it, at r = 86 m.
    let mut events = Vec::new();
    // Per step: the time and the largest radius of the ego's corners.
    let mut reach = Vec::new();
    for _ in 0..600 {
        let r = env.step(Action::new(0.0, 0.6));
        events.extend(r.events.iter().copied());
        let corners = sim::geom::box_corners(&r.ego.pose, hl, hw);
        reach.push((
            env.time(),
            corners.iter().map(|c| c.length()).fold(0.0, f32::max),
        ));
        if r.termination.is_some() {
            break;
        }
    }
    let layout: Vec<_> = events
        .iter()
        .filter(|e| e.kind == InfractionKind::CollisionLayout)
        .collect();
    assert_eq!(layout.len(), 1, "{events:?}");
    assert_eq!(layout[0].other, Some(sim::infractions::Party::Layout));
    let t_hit = layout[0].time;
    let reach_at = |t: f32| reach.iter().find(|(s, _)| (s - t).abs() < 1e-3).unwrap().1;
    assert!(
        (85.8..86.1).contains(&reach_at(t_hit)),
        "the contact is at the building line: a corner at r = {}",
        reach_at(t_hit)
    );
    // The ego had left the road (and crossed the sidewalk) well before, with no collision.
    let off_road = reach.iter().find(|(_, r)| *r > 83.5).unwrap().0;
    assert!(
        t_hit - off_road > 1.0,
        "left the road at {off_road} s, hit at {t_hit} s"
    );
    assert!(env.monitor().progress().outside_lanes_m > 0.0);
    // The building line is solid: the ego never gets through it.
    let deepest = reach.iter().map(|(_, r)| *r).fold(0.0, f32::max);
    assert!(deepest < 86.1, "a corner reached r = {deepest}");
}

#[test]
fn reset_and_recreate_give_the_same_episode() {
    let map = Arc::new(ring());
    let run = |env: &mut Env| {
        let f = RouteFollower::default();
        (0..300)
            .map(|_| {
                let a = f.drive(env);
                env.step(a);
                env.state_digest()
            })
            .collect::<Vec<u64>>()
    };
    let mut env = Env::new(map.clone(), scenario(&map, 12, 5));
    let first = run(&mut env);
    env.reset();
    let again = run(&mut env);
    let mut fresh = Env::new(map.clone(), scenario(&map, 12, 5));
    let recreated = run(&mut fresh);
    assert_eq!(first, again);
    assert_eq!(first, recreated);
    let mut other = Env::new(map.clone(), scenario(&map, 12, 6));
    assert_ne!(first, run(&mut other), "another seed gives another episode");
}

#[test]
fn driving_into_a_vehicle_gives_one_collision_event_naming_it() {
    // One background vehicle on the ring; the ego chases it at 20 m/s, ignoring it, and keeps
    // pushing once it has hit: the leaderboard's rules count that as one collision.
    let map = Arc::new(ring());
    // The first seed whose vehicle spawns 30–150 m ahead on the route.
    let mut env = (0..200)
        .map(|seed| Env::new(map.clone(), scenario(&map, 1, seed)))
        .find(|env| {
            let p = env.traffic().vehicles[0].pose(&map).pos;
            let pr = env.scenario().route.line.project(p);
            pr.distance < 3.0 && (30.0..150.0).contains(&pr.s)
        })
        .expect("some seed places the vehicle ahead");
    let target = env.traffic().vehicles[0].id;
    let fast = RouteFollower {
        speed: 20.0,
        ..Default::default()
    };
    let mut hits = Vec::new();
    for _ in 0..1500 {
        let a = fast.drive(&env);
        let r = env.step(a);
        hits.extend(
            r.events
                .into_iter()
                .filter(|e| e.kind == InfractionKind::CollisionVehicle),
        );
        if r.termination.is_some() || env.time() > 60.0 {
            break;
        }
    }
    assert!(!hits.is_empty(), "the ego reaches the vehicle");
    let first = hits[0];
    assert_eq!(first.other, Some(sim::infractions::Party::Vehicle(target)));
    // Any further event with the same vehicle is at least 5 s later (a new crash).
    for w in hits.windows(2) {
        assert!(
            w[1].time - w[0].time >= 5.0,
            "duplicate collision events: {hits:?}"
        );
    }
    assert!(env.background_contacts().vehicle_vehicle == 0);
}

#[test]
fn data_criteria_end_an_episode_at_its_first_red_light_or_stop_sign_run_with_roach_terminal() {
    // The blind route follower runs every red light. With the data-collection criteria its
    // episode ends at the first run, as `Termination::RedLight` or `StopSign`, with Roach's
    // unsafe terminal (−1 − v) on that step; with LB1's criteria the same drive goes on.
    use sim::pilot::RouteFollowerPolicy;
    use sim::policy::{Policy, PolicyInput};
    let town = sim::map::load_embedded("downtown").expect("town");
    let graph = Arc::new(town.graph.clone());
    // Steps until the end and the end's (termination, ego speed, terminal term, events).
    let drive = |route: usize, data: bool| {
        let mut sc = Scenario::new(
            town.plan(route).expect("route"),
            Weather::ClearNoon,
            0,
            0,
            11,
        );
        sc.criteria.terminate_on_traffic_rule = data;
        let mut env = Env::new(graph.clone(), sc);
        let mut pilot = RouteFollowerPolicy::default();
        pilot.reset(11);
        let mut runs = Vec::new();
        loop {
            let a = pilot.act(&PolicyInput::new(&env));
            let r = env.step(a);
            runs.extend(
                r.events
                    .iter()
                    .filter(|e| {
                        matches!(e.kind, InfractionKind::RedLight | InfractionKind::StopSign)
                    })
                    .map(|e| (env.steps(), e.kind)),
            );
            if let Some(t) = r.termination {
                return (env.steps(), t, r.ego.speed, r.reward.terminal, runs);
            }
        }
    };
    let mut ended = 0;
    for route in 0..4 {
        let (steps, t, v, terminal, runs) = drive(route, true);
        if !matches!(t, Termination::RedLight | Termination::StopSign) {
            assert!(
                runs.is_empty(),
                "route {route}: a run did not end the episode"
            );
            continue;
        }
        ended += 1;
        assert_eq!(runs.len(), 1, "route {route}: {runs:?}");
        let kind = if t == Termination::RedLight {
            InfractionKind::RedLight
        } else {
            InfractionKind::StopSign
        };
        assert_eq!(
            runs[0],
            (steps, kind),
            "route {route}: the run is the last step"
        );
        assert!(
            (terminal - (-1.0 - v)).abs() < 1e-5,
            "route {route}: terminal {terminal} at {v} m/s"
        );
        // LB1's criteria: the run is scored and the route goes on.
        let (lb_steps, _, _, _, lb_runs) = drive(route, false);
        assert!(
            lb_steps > steps,
            "route {route}: LB1 ended the route at the run"
        );
        assert_eq!(lb_runs[0], runs[0], "route {route}: the same first run");
    }
    assert!(
        ended > 0,
        "the follower ran no light or sign on four routes"
    );
}
