//! SUMO import: a hand-written net with exact counts, bad inputs, and CARLA's towns (loading,
//! routing between reachable lanes, drivable area, load time).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::map::sumo::{load_net, parse_net, SumoError};
use sim::map::{BoundaryKind, JunctionControl, LaneGraph, LaneId, LightState, SignalLink};

const TINY: &str = include_str!("../data/tiny_tl.net.xml");
const TINY_NAME: &str = "tiny_tl.net.xml";

fn tiny_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tiny_tl.net.xml")
}

fn lane_by_name(g: &LaneGraph, name: &str) -> LaneId {
    g.lanes
        .iter()
        .position(|l| l.name == name)
        .unwrap_or_else(|| panic!("no lane '{name}'")) as LaneId
}

#[test]
fn tiny_net_imports_exactly() {
    let g = load_net(&tiny_path()).unwrap();
    assert_eq!(g.name, "tiny_tl");
    // 2 + 2 driving lanes on the edges, 2 connectors; the sidewalk is no driving lane.
    assert_eq!(g.lanes.len(), 6);
    assert_eq!(
        g.junctions.len(),
        1,
        "dead ends without internal lanes need no entry"
    );
    assert_eq!(g.light_groups.len(), 1);
    assert_eq!(g.stop_lines.len(), 2);
    assert!(g.stop_signs.is_empty());
    assert_eq!(g.walk_paths.len(), 1, "the sidewalk");
    assert!(!g.walk_paths[0].crossing);

    let (in1, in2) = (lane_by_name(&g, "in_1"), lane_by_name(&g, "in_2"));
    let (c0, c1) = (lane_by_name(&g, ":C_0_0"), lane_by_name(&g, ":C_0_1"));
    let (out0, out1) = (lane_by_name(&g, "out_0"), lane_by_name(&g, "out_1"));

    // Lanes, widths (lane attr, else type), speeds, neighbours and markings.
    let l1 = g.lane(in1);
    assert_eq!(l1.width, 3.5);
    assert_eq!(g.lane(out1).width, 3.0);
    assert!((g.lane(out0).speed_limit - 11.11).abs() < 1e-5);
    assert_eq!(l1.left_neighbour, Some(in2));
    assert_eq!(
        l1.right_neighbour, None,
        "the sidewalk is no lane-change target"
    );
    assert_eq!(l1.right_boundary, BoundaryKind::Solid);
    assert_eq!(l1.left_boundary, BoundaryKind::Broken);
    assert_eq!(g.lane(in2).right_neighbour, Some(in1));
    assert_eq!(g.lane(in2).left_boundary, BoundaryKind::Solid);
    assert_eq!(l1.successors, vec![c0]);
    assert_eq!(g.lane(c0).successors, vec![out0]);
    assert_eq!(g.lane(c1).successors, vec![out1]);
    assert_eq!(g.lane(out0).predecessors, vec![c0]);

    // The connectors: junction, no markings, signal links, not yielding (state "O").
    let j = &g.junctions[0];
    assert_eq!(j.name, "C");
    assert_eq!(j.control, JunctionControl::TrafficLight);
    assert_eq!(j.polygon.len(), 4);
    assert_eq!(j.connectors, vec![c0, c1]);
    let c = g.lane(c0);
    assert_eq!(c.junction, Some(0));
    assert_eq!(c.left_boundary, BoundaryKind::None);
    assert_eq!(c.signal, Some(SignalLink { group: 0, link: 0 }));
    assert_eq!(g.lane(c1).signal, Some(SignalLink { group: 0, link: 1 }));
    assert!(!c.yields);
    assert_eq!(g.lane(in1).signal, None);

    // The light group's programme.
    let lg = &g.light_groups[0];
    assert_eq!(lg.name, "C");
    assert_eq!(lg.offset, 5.0);
    let durations: Vec<f32> = lg.phases.iter().map(|p| p.duration).collect();
    assert_eq!(durations, vec![30.0, 3.0, 27.0]);
    assert_eq!(lg.phases[0].states, vec![LightState::Green; 2]);
    assert_eq!(lg.phases[1].states, vec![LightState::Yellow; 2]);
    assert_eq!(lg.phases[2].states, vec![LightState::Red; 2]);
    assert_eq!(
        g.signal_state(SignalLink { group: 0, link: 1 }, 26.0),
        LightState::Yellow
    );

    // Stop lines across the incoming lanes' ends.
    let sl = g.stop_lines.iter().find(|s| s.lane == in1).unwrap();
    assert_eq!(sl.signal, SignalLink { group: 0, link: 0 });
    assert_eq!(sl.connectors, vec![c0]);
    let mid = (sl.a + sl.b) / 2.0;
    assert!((mid - Vec2::new(50.0, -1.75)).length() < 1e-4);
    assert!((sl.a.distance(sl.b) - 0.8 * 3.5).abs() < 1e-4);

    // And it routes through the junction.
    let r = g.plan_between(in1, 10.0, out0, 30.0).unwrap();
    let lanes: Vec<LaneId> = r.steps.iter().map(|s| s.lane).collect();
    assert_eq!(lanes, vec![in1, c0, out0]);
    assert!((r.length() - 80.0).abs() < 1.0);
}

fn expect_invalid(xml: &str, needles: &[&str]) -> String {
    let err = parse_net(xml, TINY_NAME).expect_err("the net should be rejected");
    let msg = err.to_string();
    assert!(msg.contains(TINY_NAME), "'{msg}' does not name the file");
    for n in needles {
        assert!(msg.contains(n), "'{msg}' does not mention '{n}'");
    }
    msg
}

#[test]
fn truncated_xml_is_a_syntax_error() {
    let half = &TINY[..TINY.len() / 2];
    let err = parse_net(half, TINY_NAME).unwrap_err();
    assert!(matches!(err, SumoError::Xml { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains(TINY_NAME) && msg.contains("XML syntax error at line"),
        "{msg}"
    );
    // Every prefix fails cleanly, none panics.
    for cut in (0..TINY.len() - 10).step_by(97) {
        assert!(parse_net(&TINY[..cut], TINY_NAME).is_err());
    }
}

#[test]
fn one_point_normal_lane_is_rejected() {
    let xml = TINY.replace(r#"shape="0.00,-1.75 50.00,-1.75""#, r#"shape="0.00,-1.75""#);
    expect_invalid(&xml, &["lane 'in_1'", "shape has 1 point"]);
}

#[test]
fn unknown_edge_in_connection_is_rejected() {
    let xml = TINY.replace(
        r#"<connection from="in" to="out" fromLane="2""#,
        r#"<connection from="in" to="nowhere" fromLane="2""#,
    );
    expect_invalid(
        &xml,
        &[
            "connection from 'in' to 'nowhere'",
            "unknown edge 'nowhere'",
        ],
    );
}

#[test]
fn non_numeric_speed_is_rejected() {
    let xml = TINY.replacen(r#"speed="11.11""#, r#"speed="fast""#, 1);
    expect_invalid(&xml, &["lane 'out_0'", "'speed'", "'fast'"]);
}

#[test]
fn other_bad_references_are_rejected() {
    let xml = TINY.replacen(r#"tl="C""#, r#"tl="X""#, 1);
    expect_invalid(
        &xml,
        &["connection from 'in' to 'out'", "unknown tlLogic 'X'"],
    );
    let xml = TINY.replacen(r#"via=":C_0_0""#, r#"via=":C_9_0""#, 1);
    expect_invalid(&xml, &["unknown lane ':C_9_0'"]);
    let xml = TINY.replacen(r#"state="GG""#, r#"state="GQ""#, 1);
    expect_invalid(&xml, &["phase 0 of tlLogic 'C'", "'Q'"]);
    // A link index past the programme's states is caught by the lane-graph build.
    let xml = TINY.replacen(r#"linkIndex="1""#, r#"linkIndex="7""#, 1);
    let err = parse_net(&xml, TINY_NAME).unwrap_err();
    assert!(matches!(err, SumoError::Map { .. }), "{err:?}");
    assert!(err.to_string().contains(":C_0_1"), "{err}");
    let err = load_net(Path::new("/nonexistent/x.net.xml")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/x.net.xml"));
}

/// `../shared/maps/carla` next to the project root (`sim/../../shared`); a git worktree that
/// lives deeper (`/work/wt/<branch>`) finds it in the nearest ancestor that has one.
fn carla_dir() -> Option<PathBuf> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let found = std::iter::once(manifest.join("../../shared/maps/carla"))
        .chain(manifest.ancestors().map(|a| a.join("shared/maps/carla")))
        .find(|d| d.is_dir());
    if found.is_none() {
        sim::skip::skip(
            "the CARLA town tests",
            "../shared/maps/carla was not found next to the project",
        );
    }
    found
}

fn carla_towns() -> Vec<(String, PathBuf)> {
    let Some(dir) = carla_dir() else {
        return Vec::new();
    };
    let mut towns: Vec<(String, PathBuf)> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| {
            let p = e.ok()?.path();
            let name = p
                .file_name()?
                .to_str()?
                .strip_suffix(".net.xml")?
                .to_string();
            Some((name, p))
        })
        .collect();
    towns.sort();
    towns
}

#[test]
fn carla_towns_load() {
    for (name, path) in carla_towns() {
        let t0 = Instant::now();
        let g = load_net(&path).unwrap_or_else(|e| panic!("{e}"));
        let dt = t0.elapsed();
        let connectors = g.lanes.iter().filter(|l| l.junction.is_some()).count();
        let signalled = g.lanes.iter().filter(|l| l.signal.is_some()).count();
        let tiny = g.lanes.iter().filter(|l| l.length() <= 0.1001).count();
        println!(
            "{name}: {} lanes ({connectors} connectors, {signalled} signalled, {tiny} ≤ 0.1 m), \
             {} junctions, \
             {} light groups, {} stop lines, {} stop signs, {} walk paths, {:.0} m of road, \
             loaded in {:.1} ms",
            g.lanes.len(),
            g.junctions.len(),
            g.light_groups.len(),
            g.stop_lines.len(),
            g.stop_signs.len(),
            g.walk_paths.len(),
            g.total_lane_length(),
            dt.as_secs_f64() * 1e3,
        );
        assert_eq!(g.name, name);
        assert!(g.lanes.len() > 100, "{name}");
        assert!(g.junctions.len() >= 10, "{name}");
        assert!(!g.light_groups.is_empty(), "{name} has traffic lights");
        assert!(g.stop_lines.len() >= 2 * g.light_groups.len(), "{name}");
        assert!(connectors > 50 && signalled > 10, "{name}");
        assert!(g.total_lane_length() > 1000.0, "{name}");
        for l in &g.lanes {
            assert!(l.length() > 0.0 && l.width > 2.0, "{name}: lane {}", l.name);
            // Some source lanes (Town03's slow kerb lanes) have no connections of their own and
            // are reached only by a lane change.
            assert!(
                !l.successors.is_empty()
                    || !l.predecessors.is_empty()
                    || l.left_neighbour.is_some()
                    || l.right_neighbour.is_some(),
                "{name}: lane {} is isolated",
                l.name
            );
        }
        if name == "Town03" {
            assert!(g.lanes.len() > 500 && g.light_groups.len() >= 10);
        }
        if name == "Town06" {
            assert!(g
                .junctions
                .iter()
                .any(|j| j.control == JunctionControl::Roundabout));
        }
    }
}

/// Lanes reachable from `from` over successors and lane-change neighbours.
fn reachable(g: &LaneGraph, from: LaneId) -> Vec<bool> {
    let mut seen = vec![false; g.lanes.len()];
    let mut queue = VecDeque::from([from]);
    seen[from as usize] = true;
    while let Some(l) = queue.pop_front() {
        let lane = g.lane(l);
        let nbs = [lane.left_neighbour, lane.right_neighbour];
        for n in lane
            .successors
            .iter()
            .copied()
            .chain(nbs.into_iter().flatten())
        {
            if !seen[n as usize] {
                seen[n as usize] = true;
                queue.push_back(n);
            }
        }
    }
    seen
}

#[test]
fn carla_routes_between_reachable_lanes() {
    for (name, path) in carla_towns() {
        let g = load_net(&path).unwrap();
        let outside: Vec<LaneId> = (0..g.lanes.len() as LaneId)
            .filter(|&l| g.lane(l).junction.is_none())
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(20240617);
        let (mut pairs, mut ok, mut attempts) = (0, 0, 0);
        let mut unreachable = 0;
        while pairs < 200 && attempts < 20_000 {
            attempts += 1;
            let from = outside[rng.random_range(0..outside.len())];
            let to = outside[rng.random_range(0..outside.len())];
            if from == to {
                continue;
            }
            if !reachable(&g, from)[to as usize] {
                unreachable += 1;
                continue;
            }
            pairs += 1;
            let s_from = rng.random_range(0.0..=1.0) * g.lane(from).length();
            let s_to = rng.random_range(0.0..=1.0) * g.lane(to).length();
            let Ok(route) = g.plan_between(from, s_from, to, s_to) else {
                eprintln!(
                    "{name}: no route {} -> {}",
                    g.lane(from).name,
                    g.lane(to).name
                );
                continue;
            };
            assert_eq!(route.steps.first().unwrap().lane, from);
            assert_eq!(route.steps.last().unwrap().lane, to);
            for w in route.steps.windows(2) {
                let (a, b) = (g.lane(w[0].lane), w[1].lane);
                assert!(
                    a.successors.contains(&b)
                        || a.left_neighbour == Some(b)
                        || a.right_neighbour == Some(b),
                    "{name}: route step {} -> {} is not connected",
                    a.name,
                    g.lane(b).name
                );
            }
            assert!(route.length() > 0.0);
            ok += 1;
        }
        let rate = ok as f64 / pairs as f64;
        println!(
            "{name}: {ok}/{pairs} reachable pairs routed ({:.1} %), {unreachable} sampled pairs \
             unreachable",
            rate * 100.0
        );
        assert_eq!(pairs, 200, "{name}: too few reachable pairs");
        assert!(rate >= 0.95, "{name}: only {:.1} % routed", rate * 100.0);
    }
}

#[test]
fn carla_drivable_area() {
    let towns = carla_towns();
    let Some((name, path)) = towns.iter().find(|(n, _)| n == "Town03").or(towns.first()) else {
        return;
    };
    let g = load_net(path).unwrap();
    for l in &g.lanes {
        for s in [0.0, 0.5 * l.length(), l.length()] {
            let p = l.centre.point_at(s);
            assert!(g.is_drivable(p), "{name}: centre of {} at s={s}", l.name);
        }
    }
    let (lo, hi) = g.bounds;
    let mut off_road = 0;
    let mut y = lo.y - 60.0;
    while y < hi.y + 60.0 {
        let mut x = lo.x - 60.0;
        while x < hi.x + 60.0 {
            let p = Vec2::new(x, y);
            let near_junction = g.junctions.iter().any(|j| {
                j.polygon.iter().any(|q| q.distance(p) < 30.0)
                    || sim::geom::point_in_polygon(p, &j.polygon)
            });
            if g.lanes_within(p, 30.0).is_empty() && !near_junction {
                assert!(!g.is_drivable(p), "{name}: ({x}, {y}) is 30 m off road");
                off_road += 1;
            }
            x += 7.0;
        }
        y += 7.0;
    }
    println!("{name}: {off_road} points 30 m off road checked");
    assert!(off_road > 50);
}

#[test]
fn zero_length_route_at_a_lane_end_does_not_panic() {
    let g = parse_net(TINY, TINY_NAME).unwrap();
    let (in1, c0) = (lane_by_name(&g, "in_1"), lane_by_name(&g, ":C_0_0"));
    // From the very end of a lane to the very start of its successor: the same point.
    let r = g.plan_between(in1, 50.0, c0, 0.0).unwrap();
    assert_eq!(r.steps.len(), 2);
    assert!(r.length() > 0.0);
    let r = g.plan_between(in1, 50.0, in1, 50.0).unwrap();
    assert_eq!(r.steps.len(), 1);
}

/// An imported CARLA town runs 1000 steps with 40 vehicles and 20 walkers without a panic, a
/// deadlock (most vehicles keep moving), a red-light run or (bridges aside) a collision among
/// background vehicles.
#[test]
fn carla_traffic_runs_without_deadlock() {
    use rand::SeedableRng;
    use std::sync::Arc;
    for (name, path) in carla_towns() {
        let graph = Arc::new(sim::map::sumo::load_net(&path).expect("loads"));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let route = graph
            .random_route(&mut rng, 300.0, 1500.0, 500)
            .expect("a random route");
        let mut env = sim::Env::new(
            graph,
            sim::Scenario::new(route, sim::weather::Weather::ClearNoon, 40, 20, 3),
        );
        let follower = sim::pilot::RouteFollower::default();
        let mut moving = 0.0;
        for k in 0..1000 {
            let a = follower.drive(&env);
            if env.step(a).termination.is_some() {
                env.reset();
            }
            if k >= 800 {
                let v = &env.traffic().vehicles;
                moving += v.iter().filter(|v| v.speed > 0.5).count() as f32 / v.len() as f32;
            }
        }
        let moving = moving / 200.0;
        let contacts = env.background_contacts();
        eprintln!(
            "{name}: moving share {moving:.2}, {:?}, {:?}",
            contacts,
            env.traffic().stats
        );
        assert!(
            moving > 0.3,
            "{name}: only {moving:.2} of the vehicles keep moving"
        );
        // Town03 and Town04 have bridges: lanes on two levels cross in the 2D plane with no
        // junction between them, so vehicles passing over and under each other can touch.
        // Elsewhere background vehicles must not collide.
        assert!(
            contacts.vehicle_vehicle <= 2,
            "{name}: {} background vehicle contacts",
            contacts.vehicle_vehicle
        );
        assert_eq!(
            env.traffic().stats.red_light_runs,
            0,
            "{name}: background vehicles ran red lights"
        );
    }
}
