//! Lane-graph queries and route planning on small hand-built graphs with known answers.

use glam::Vec2;
use sim::geom::Polyline;
use sim::map::{BoundaryKind, Lane, LaneGraph, MapError, MapParts, RouteError};

fn lane(name: &str, pts: &[(f32, f32)], succ: &[u32]) -> Lane {
    Lane {
        name: name.into(),
        centre: Polyline::new(pts.iter().map(|&(x, y)| Vec2::new(x, y)).collect())
            .expect("valid test polyline"),
        width: 3.5,
        left_boundary: BoundaryKind::Solid,
        right_boundary: BoundaryKind::Solid,
        speed_limit: 13.9,
        successors: succ.to_vec(),
        predecessors: vec![],
        left_neighbour: None,
        right_neighbour: None,
        junction: None,
        signal: None,
        yields: false,
        stop_sign: None,
        conflicts: vec![],
    }
}

/// Two parallel eastbound lanes 0 (right, y = −5.25) and 1 (left, y = −1.75), 0→2 continues,
/// and a disconnected lane 3 far away.
fn graph() -> LaneGraph {
    let mut l0 = lane("r:f0", &[(0.0, -5.25), (200.0, -5.25)], &[2]);
    let mut l1 = lane("r:f1", &[(0.0, -1.75), (200.0, -1.75)], &[]);
    l0.left_boundary = BoundaryKind::Broken;
    l1.right_boundary = BoundaryKind::Broken;
    l0.left_neighbour = Some(1);
    l1.right_neighbour = Some(0);
    let l2 = lane("s:f0", &[(200.0, -5.25), (300.0, -5.25)], &[]);
    let l3 = lane("island", &[(0.0, 500.0), (100.0, 500.0)], &[]);
    LaneGraph::build(MapParts {
        name: "test".into(),
        lanes: vec![l0, l1, l2, l3],
        ..Default::default()
    })
    .expect("valid graph")
}

#[test]
fn nearest_lane_and_arc_position() {
    let g = graph();
    let hit = g
        .nearest_lane(Vec2::new(50.0, -4.0), 10.0)
        .expect("a lane nearby");
    assert_eq!(hit.lane, 0);
    assert!((hit.s - 50.0).abs() < 1e-4);
    assert!((hit.lateral - 1.25).abs() < 1e-4, "lateral {}", hit.lateral);
    let hit = g
        .nearest_lane(Vec2::new(50.0, -2.0), 10.0)
        .expect("a lane nearby");
    assert_eq!(hit.lane, 1);
    assert!(g.nearest_lane(Vec2::new(50.0, 100.0), 10.0).is_none());
    // Predecessors are derived.
    assert_eq!(g.lane(2).predecessors, vec![0]);
}

#[test]
fn drivable_area_and_radius_queries() {
    let g = graph();
    assert!(g.is_drivable(Vec2::new(10.0, -5.25)));
    assert!(g.is_drivable(Vec2::new(10.0, -0.1)));
    assert!(!g.is_drivable(Vec2::new(10.0, 0.2)));
    assert!(!g.is_drivable(Vec2::new(10.0, 30.0)));
    let near: Vec<u32> = g
        .lanes_within(Vec2::new(199.0, -4.0), 3.0)
        .iter()
        .map(|h| h.lane)
        .collect();
    assert_eq!(near, vec![0, 1, 2]);
}

#[test]
fn route_changes_lane_when_needed() {
    let g = graph();
    // From the left lane to the continuation of the right lane: one lane change.
    let r = g
        .plan_route(Vec2::new(10.0, -1.75), 0.0, Vec2::new(280.0, -5.25))
        .expect("route plans");
    let lanes: Vec<u32> = r.steps.iter().map(|s| s.lane).collect();
    assert_eq!(lanes, vec![1, 0, 2]);
    assert!((r.length() - 270.0).abs() < 2.0, "length {}", r.length());
    // 1 m vertices.
    for w in r.line.points().windows(2) {
        assert!(w[0].distance(w[1]) <= 1.01);
    }
    // The route ends on the right lane.
    let end = *r.line.points().last().unwrap();
    assert!((end - Vec2::new(280.0, -5.25)).length() < 0.1);
}

#[test]
fn unreachable_and_off_map_routes_are_clear_errors() {
    let g = graph();
    let e = g
        .plan_route(Vec2::new(10.0, -5.25), 0.0, Vec2::new(50.0, 500.0))
        .unwrap_err();
    assert_eq!(
        e,
        RouteError::Unreachable {
            from: "r:f0".into(),
            to: "island".into()
        }
    );
    assert!(e
        .to_string()
        .contains("no lane path leads from lane 'r:f0' to lane 'island'"));
    let e = g
        .plan_route(Vec2::new(10.0, 40.0), 0.0, Vec2::new(50.0, -5.25))
        .unwrap_err();
    assert!(
        matches!(e, RouteError::OffMap { which: "start", .. }),
        "{e}"
    );
    // Driving against the lane direction does not snap onto it.
    let e = g
        .plan_route(
            Vec2::new(10.0, -5.25),
            std::f32::consts::PI,
            Vec2::new(50.0, -5.25),
        )
        .unwrap_err();
    assert!(
        matches!(e, RouteError::OffMap { which: "start", .. }),
        "{e}"
    );
}

#[test]
fn bad_parts_are_refused() {
    let mut l = lane("bad", &[(0.0, 0.0), (10.0, 0.0)], &[7]);
    let e = LaneGraph::build(MapParts {
        name: "t".into(),
        lanes: vec![l.clone()],
        ..Default::default()
    })
    .unwrap_err();
    assert!(matches!(e, MapError::BadReference { id: 7, .. }), "{e}");
    l.successors.clear();
    l.width = 0.0;
    let e = LaneGraph::build(MapParts {
        name: "t".into(),
        lanes: vec![l],
        ..Default::default()
    })
    .unwrap_err();
    assert!(e.to_string().contains("lane 'bad': width 0"), "{e}");
    let e = LaneGraph::build(MapParts {
        name: "t".into(),
        ..Default::default()
    })
    .unwrap_err();
    assert_eq!(e, MapError::Empty("t".into()));
    assert!(
        Polyline::new(vec![Vec2::ZERO]).is_none(),
        "a lane with one point is not a polyline"
    );
}

#[test]
fn the_building_line_runs_a_sidewalk_beyond_the_road_edges() {
    let g = graph();
    let reach = sim::layout::SIDEWALK_REACH;
    assert_eq!(reach, 2.5, "1.5 m gap and half of a 2 m sidewalk");
    let line = g.building_line();
    // One loop round the road (y from −7 to 0, x from 0 to 300), one round the island lane.
    assert_eq!(line.loops().len(), 2, "{line:?}");
    for l in line.loops() {
        assert_eq!(l.first(), l.last(), "loops are closed");
    }
    // Along the two-lane part: 2.5 m beyond both edges, to a few centimetres.
    let (north, south) = (reach, -7.0 - reach);
    for p in line.loops().iter().flatten() {
        if (5.0..195.0).contains(&p.x) && p.y < 100.0 {
            assert!(
                (p.y - north).abs() < 0.03 || (p.y - south).abs() < 0.03,
                "a building line point at {p}"
            );
        }
    }
    // Parry ray casts from the road's middle meet it there, and at the rounded end, 4.25 m
    // from lane 2's end point (300, −5.25).
    let mid = Vec2::new(100.0, -3.5);
    let cast = |dir: Vec2| line.cast(mid, dir, 400.0).expect("the ray meets the line");
    assert!((cast(Vec2::Y) - (north - mid.y)).abs() < 0.03);
    assert!((cast(-Vec2::Y) - (mid.y - south)).abs() < 0.03);
    let end = 300.0 + ((1.75 + reach).powi(2) - 1.75f32.powi(2)).sqrt();
    assert!(
        (cast(Vec2::X) - (end - 100.0)).abs() < 0.05,
        "{}",
        cast(Vec2::X)
    );
    // The same map gives the same line, bit for bit.
    assert_eq!(graph().building_line().loops(), line.loops());
}
