//! Pixel tests of the BEV layout on a hand-built map.
//!
//! The map: two eastbound lanes (A right, B left; y = 0 and 3.5 m, 3.5 m wide) from x = −100 to
//! 100 m, a signalled junction from x = 100 to 120 m whose two connectors have opposite lights
//! (link 0 green / yellow / red while link 1 is red / red / green), and two lanes on to
//! x = 250 m. Outer edges are solid, the line between A and B is broken.

use std::sync::Arc;

use glam::Vec2;

use super::*;
use crate::geom::{Polyline, Pose};
use crate::map::{
    BoundaryKind, Junction, JunctionControl, Lane, LaneGraph, LightGroup, LightState, MapParts,
    Phase, SignalLink,
};
use crate::physics::Control;

fn lane(name: &str, a: Vec2, b: Vec2, left: BoundaryKind, right: BoundaryKind) -> Lane {
    Lane {
        name: name.into(),
        centre: Polyline::new(vec![a, b]).unwrap(),
        width: 3.5,
        left_boundary: left,
        right_boundary: right,
        speed_limit: 10.0,
        successors: vec![],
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

fn test_map() -> Arc<LaneGraph> {
    use BoundaryKind::*;
    let v = Vec2::new;
    let mut lanes = vec![
        lane("A", v(-100.0, 0.0), v(100.0, 0.0), Broken, Solid),
        lane("B", v(-100.0, 3.5), v(100.0, 3.5), Solid, Broken),
        lane("D", v(120.0, 0.0), v(250.0, 0.0), Broken, Solid),
        lane("E", v(120.0, 3.5), v(250.0, 3.5), Solid, Broken),
        lane("C0", v(100.0, 0.0), v(120.0, 0.0), None, None),
        lane("C1", v(100.0, 3.5), v(120.0, 3.5), None, None),
    ];
    lanes[0].successors = vec![4];
    lanes[0].left_neighbour = Some(1);
    lanes[1].successors = vec![5];
    lanes[1].right_neighbour = Some(0);
    lanes[2].left_neighbour = Some(3);
    lanes[3].right_neighbour = Some(2);
    for (k, succ) in [(4usize, 2u32), (5, 3)] {
        lanes[k].junction = Some(0);
        lanes[k].successors = vec![succ];
        lanes[k].signal = Some(SignalLink {
            group: 0,
            link: k - 4,
        });
    }
    let phase = |d: f32, a: LightState, b: LightState| Phase {
        duration: d,
        states: vec![a, b],
    };
    let parts = MapParts {
        name: "bev-test".into(),
        lanes,
        junctions: vec![Junction {
            name: "J".into(),
            polygon: vec![
                v(100.0, -1.75),
                v(120.0, -1.75),
                v(120.0, 5.25),
                v(100.0, 5.25),
            ],
            connectors: vec![4, 5],
            control: JunctionControl::TrafficLight,
        }],
        light_groups: vec![LightGroup {
            name: "L".into(),
            phases: vec![
                phase(10.0, LightState::Green, LightState::Red),
                phase(3.0, LightState::Yellow, LightState::Red),
                phase(10.0, LightState::Red, LightState::Green),
            ],
            offset: 0.0,
        }],
        stop_signs: vec![],
        walk_paths: vec![],
    };
    Arc::new(LaneGraph::build(parts).unwrap())
}

const SIZES: [BevConfig; 2] = [BevConfig::PAPER, BevConfig::CPU];

/// A point `f` ahead and `r` to the right of `ego`, in the world.
fn ego_point(ego: Pose, f: f32, r: f32) -> Vec2 {
    ego.to_world(Vec2::new(f, -r))
}

/// Renders one frame with the snapshot filled by `fill` and no route.
fn render_one(
    map: &Arc<LaneGraph>,
    cfg: BevConfig,
    ego: Pose,
    fill: impl FnOnce(&mut Snapshot),
) -> Bev {
    let mut r = BevRenderer::new(map, cfg);
    fill(r.push());
    let mut bev = Bev::new(cfg);
    r.render_with_route(ego, &[], &mut bev);
    bev
}

/// Set pixels of a channel as (col, row).
fn set_pixels(bev: &Bev, c: usize) -> Vec<(usize, usize)> {
    let n = bev.config().size;
    (0..n * n)
        .filter(|&k| bev.channel(c)[k] != 0)
        .map(|k| (k % n, k / n))
        .collect()
}

/// Mean (col, row) of a channel's set pixels, in integer pixel indices.
fn centroid(bev: &Bev, c: usize) -> Vec2 {
    let px = set_pixels(bev, c);
    assert!(!px.is_empty(), "channel {c} is empty");
    let s = px
        .iter()
        .fold(Vec2::ZERO, |a, &(x, y)| a + Vec2::new(x as f32, y as f32));
    s / px.len() as f32
}

#[test]
fn vehicle_lands_where_the_layout_predicts() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(-50.0, 0.4), 0.4);
        let at = ego_point(ego, 10.0, 3.0);
        let bev = render_one(&map, cfg, ego, |s| {
            s.add_vehicle(ego.pos, Pose::new(at, ego.yaw), 2.3, 1.0)
        });
        // The reference's warp, with its 191/192 factor (integer pixel indices).
        let (w, h) = (cfg.size as f32, cfg.size as f32);
        let s = cfg.px_per_m();
        let u = (w / 2.0 + 3.0 * s) * (w - 1.0) / w;
        let v = (h - 1.0) - (cfg.bottom_px() + 10.0 * s) * (h - 1.0) / h;
        let c = centroid(&bev, channel::VEHICLES + 3);
        assert!(
            (c.x - u).abs() <= 1.0 && (c.y - v).abs() <= 1.0,
            "size {}: centroid {c}, layout ({u}, {v})",
            cfg.size
        );
        // Its extent: 4.6 m along the rows (forward), 2 m across.
        let px = set_pixels(&bev, channel::VEHICLES + 3);
        let rows =
            px.iter().map(|p| p.1).max().unwrap() - px.iter().map(|p| p.1).min().unwrap() + 1;
        let cols =
            px.iter().map(|p| p.0).max().unwrap() - px.iter().map(|p| p.0).min().unwrap() + 1;
        assert!((rows as f32 - 4.6 * s).abs() <= 1.0, "{rows} rows");
        assert!((cols as f32 - 2.0 * s).abs() <= 1.0, "{cols} columns");
        // One frame pushed: every history channel repeats it.
        for k in 0..3 {
            assert_eq!(
                bev.channel(channel::VEHICLES + k),
                bev.channel(channel::VEHICLES + 3)
            );
        }
    }
}

#[test]
fn walker_boxes_are_twice_their_size_and_at_least_1_6_m() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(-50.0, 0.0), 0.0);
        let s = cfg.px_per_m();
        let bev = render_one(&map, cfg, ego, |snap| {
            snap.add_walker(ego.pos, Pose::new(ego_point(ego, 12.0, 6.0), 0.0), 0.6, 0.6);
            snap.add_walker(
                ego.pos,
                Pose::new(ego_point(ego, 12.0, -6.0), 0.0),
                0.25,
                0.25,
            );
        });
        let px = set_pixels(&bev, channel::WALKERS + 3);
        let extent = |right: bool| {
            let mine: Vec<_> = px
                .iter()
                .filter(|p| (p.0 as f32 > cfg.size as f32 / 2.0) == right)
                .collect();
            let cols = mine.iter().map(|p| p.0).max().unwrap()
                - mine.iter().map(|p| p.0).min().unwrap()
                + 1;
            let rows = mine.iter().map(|p| p.1).max().unwrap()
                - mine.iter().map(|p| p.1).min().unwrap()
                + 1;
            (cols as f32, rows as f32)
        };
        let (c, r) = extent(true);
        assert!(
            (c - 2.4 * s).abs() <= 1.0 && (r - 2.4 * s).abs() <= 1.0,
            "size {}: 1.2 m walker drawn {c}×{r} px",
            cfg.size
        );
        let (c, r) = extent(false);
        assert!(
            (c - 1.6 * s).abs() <= 1.0 && (r - 1.6 * s).abs() <= 1.0,
            "size {}: 0.5 m walker drawn {c}×{r} px",
            cfg.size
        );
        assert!(set_pixels(&bev, channel::VEHICLES + 3).is_empty());
    }
}

#[test]
fn stop_lines_read_their_light_and_the_stop_sign_reads_255() {
    let map = test_map();
    assert_eq!(map.stop_lines.len(), 2);
    for cfg in SIZES {
        // 15 m before the stop lines of lanes A (r = 0) and B (r = −3.5).
        let ego = Pose::new(Vec2::new(85.0, 0.0), 0.0);
        let look = |t: f32| render_one(&map, cfg, ego, |s| s.add_lights(&map, ego.pos, t));
        let ch = channel::LIGHTS + 3;
        let bev = look(0.0);
        assert_eq!(
            bev.at(ch, 15.0, 0.0),
            Some(value::GREEN),
            "size {}",
            cfg.size
        );
        assert_eq!(bev.at(ch, 15.0, -3.5), Some(value::RED));
        assert_eq!(
            bev.at(ch, 15.0, 0.4 * 3.5 + 0.5),
            Some(0),
            "the line spans ±0.4 lane width"
        );
        assert_eq!(bev.at(ch, 17.0, 0.0), Some(0), "1.2 m thick");
        let bev = look(11.0);
        assert_eq!(bev.at(ch, 15.0, 0.0), Some(value::YELLOW));
        let bev = look(15.0);
        assert_eq!(bev.at(ch, 15.0, 0.0), Some(value::RED));
        assert_eq!(bev.at(ch, 15.0, -3.5), Some(value::GREEN));
        // Lights more than 50 m away are not captured.
        let mut far = Snapshot::default();
        far.add_lights(&map, Vec2::new(45.0, 0.0), 0.0);
        assert!(far.lights.is_empty());
        // The stop sign: its zone made square, 255.
        let zone = [
            ego_point(ego, 5.0, 1.0),
            ego_point(ego, 9.0, 1.0),
            ego_point(ego, 9.0, 3.0),
            ego_point(ego, 5.0, 3.0),
        ];
        let bev = render_one(&map, cfg, ego, |s| {
            s.stop_sign = Some(history::square_zone(&zone))
        });
        assert_eq!(bev.at(ch, 7.0, 2.0), Some(value::STOP));
        assert_eq!(
            bev.at(ch, 7.0, 0.3),
            Some(value::STOP),
            "made square: 4 m wide"
        );
        assert_eq!(bev.at(ch, 7.0, -0.6), Some(0));
    }
}

/// Values of channel `c` along the row `f` metres ahead, for lateral offsets in [r0, r1].
fn row_values(bev: &Bev, c: usize, f: f32, r0: f32, r1: f32) -> Vec<u8> {
    let s = bev.config().px_per_m();
    let steps = ((r1 - r0) * s).ceil() as usize;
    (0..=steps)
        .filter_map(|k| bev.at(c, f, r0 + k as f32 / s))
        .collect()
}

#[test]
fn lane_boundaries_read_120_broken_and_255_solid() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(0.0, 0.0), 0.0);
        let bev = render_one(&map, cfg, ego, |_| {});
        // The broken line between A and B is at y = 1.75 (the ego's left), the solid edge at −1.75.
        let broken = row_values(&bev, channel::LANES, 5.0, -2.25, -1.25);
        assert!(
            broken.contains(&value::BROKEN) && !broken.contains(&value::ON),
            "size {}: {broken:?}",
            cfg.size
        );
        let solid = row_values(&bev, channel::LANES, 5.0, 1.25, 2.25);
        assert!(
            solid.contains(&value::ON) && !solid.contains(&value::BROKEN),
            "{solid:?}"
        );
        let solid_far = row_values(&bev, channel::LANES, 5.0, -5.75, -4.75);
        assert!(
            solid_far.contains(&value::ON),
            "B's left edge: {solid_far:?}"
        );
        assert_eq!(bev.at(channel::LANES, 5.0, 0.0), Some(0));
        assert_eq!(bev.at(channel::DRIVABLE, 5.0, 0.0), Some(value::ON));
        assert_eq!(bev.at(channel::DRIVABLE, 5.0, -3.5), Some(value::ON));
        assert_eq!(bev.at(channel::DRIVABLE, 5.0, 4.0), Some(0), "off the road");
        // Lines are thin: Roach's 1 px plus the bilinear widening.
        let lit = row_values(&bev, channel::LANES, 5.0, 0.5, 3.0)
            .iter()
            .filter(|&&x| x != 0)
            .count();
        assert!((1..=3).contains(&lit), "{lit} px of line");
    }
}

#[test]
fn static_layers_follow_the_ego_heading() {
    let map = test_map();
    for cfg in SIZES {
        // Facing north on lane A: the road crosses the view left to right.
        let ego = Pose::new(Vec2::new(0.0, 0.0), std::f32::consts::FRAC_PI_2);
        let bev = render_one(&map, cfg, ego, |_| {});
        assert_eq!(
            bev.at(channel::DRIVABLE, 3.0, -15.0),
            Some(value::ON),
            "size {}",
            cfg.size
        );
        assert_eq!(bev.at(channel::DRIVABLE, 3.0, 15.0), Some(value::ON));
        assert_eq!(bev.at(channel::DRIVABLE, 10.0, 0.0), Some(0));
        assert_eq!(bev.at(channel::DRIVABLE, -4.0, 0.0), Some(0));
        let s = cfg.px_per_m();
        let column: Vec<u8> = (0..=(s as usize + 2))
            .filter_map(|k| bev.at(channel::LANES, 1.25 + k as f32 / s, 10.0))
            .collect();
        assert!(column.contains(&value::BROKEN), "{column:?}");
    }
}

#[test]
fn no_lane_lines_inside_junctions() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(95.0, 1.75), 0.0);
        let bev = render_one(&map, cfg, ego, |_| {});
        // The junction spans f ∈ [5, 25], r ∈ [−3.5, 3.5].
        let s = cfg.px_per_m();
        let mut checked = 0;
        let mut f = 6.5;
        while f <= 23.5 {
            for v in row_values(&bev, channel::LANES, f, -6.0, 6.0) {
                assert_eq!(
                    v, 0,
                    "size {}: a lane line {f} m ahead, inside the junction",
                    cfg.size
                );
                checked += 1;
            }
            assert_eq!(bev.at(channel::DRIVABLE, f, 0.0), Some(value::ON));
            f += 1.0 / s;
        }
        assert!(checked > 100);
        // Before the junction the lines are there.
        assert_eq!(
            row_values(&bev, channel::LANES, 2.0, 3.0, 4.0).iter().max(),
            Some(&value::ON)
        );
        assert_eq!(
            row_values(&bev, channel::LANES, 27.0, 3.0, 4.0)
                .iter()
                .max(),
            Some(&value::ON),
            "after it too"
        );
    }
}

#[test]
fn route_covers_the_next_80_m_and_nothing_behind() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(-40.0, 1.0), 0.3);
        // In the ego frame (f, r): a spiral of 80 m, then 20 m more that must not be drawn.
        let corners = [
            (0.0, 0.0),
            (25.0, 0.0),
            (25.0, 12.0),
            (5.0, 12.0),
            (5.0, -11.0),
            (25.0, -11.0),
        ];
        let coarse =
            Polyline::new(corners.iter().map(|&(f, r)| ego_point(ego, f, r)).collect()).unwrap();
        let line = Polyline::new(coarse.resample(1.0)).unwrap();
        assert!((line.length() - 100.0).abs() < 1e-3);
        let mut r = BevRenderer::new(&map, cfg);
        r.push();
        let mut bev = Bev::new(cfg);
        r.render(ego, &line, 0, &mut bev);
        let local = |s: f32| {
            let p = ego.to_local(line.point_at(s));
            (p.x, -p.y)
        };
        for k in 1..80 {
            let (f, rr) = local(k as f32);
            assert_eq!(
                bev.at(channel::ROUTE, f, rr),
                Some(value::ON),
                "size {}: route {k} m ahead",
                cfg.size
            );
        }
        for k in 83..100 {
            let (f, rr) = local(k as f32);
            assert_eq!(
                bev.at(channel::ROUTE, f, rr),
                Some(0),
                "size {}: route {k} m ahead is past 80 m",
                cfg.size
            );
        }
        // Nothing in the rows behind the ego centre.
        let n = cfg.size;
        let ego_row = (n as f32 - cfg.bottom_px()) as usize;
        for row in ego_row + 1..n {
            assert!(
                bev.channel(channel::ROUTE)[row * n..(row + 1) * n]
                    .iter()
                    .all(|&x| x == 0),
                "row {row}"
            );
        }
    }
}

#[test]
fn history_shows_a_moving_vehicle_oldest_first_and_a_parked_one_in_place() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(-60.0, 0.0), 0.0);
        let mut r = BevRenderer::new(&map, cfg);
        let mut bev = Bev::new(cfg);
        // 10 m/s along the ego's heading, from 3 m ahead; a step is 1 m.
        for k in 0..16 {
            let car = Pose::new(ego_point(ego, 3.0 + k as f32, 3.5), 0.0);
            r.push().add_vehicle(ego.pos, car, 2.3, 1.0);
            if k == 2 {
                r.render_with_route(ego, &[], &mut bev);
                // Three snapshots: the first three channels repeat the oldest, the last is now.
                let c: Vec<Vec2> = (0..4)
                    .map(|i| centroid(&bev, channel::VEHICLES + i))
                    .collect();
                assert_eq!(c[0], c[1]);
                assert_eq!(c[1], c[2]);
                assert!(
                    (c[2].y - c[3].y - 2.0 * cfg.px_per_m()).abs() <= 1.0,
                    "{c:?}"
                );
            }
        }
        r.render_with_route(ego, &[], &mut bev);
        let rows: Vec<f32> = (0..4)
            .map(|i| centroid(&bev, channel::VEHICLES + i).y)
            .collect();
        for w in rows.windows(2) {
            // 5 steps = 5 m further ahead each, i.e. higher up the image.
            assert!(
                (w[0] - w[1] - 5.0 * cfg.px_per_m()).abs() <= 1.0,
                "size {}: rows {rows:?}",
                cfg.size
            );
        }
        // A parked car seen from an ego that drives: re-projected with the current pose, all four
        // frames put it in one place.
        let mut r = BevRenderer::new(&map, cfg);
        let parked = Pose::new(Vec2::new(-30.0, 3.5), 0.0);
        for k in 0..16 {
            let e = Pose::new(Vec2::new(-60.0 + k as f32, 0.0), 0.02 * k as f32);
            r.push().add_vehicle(e.pos, parked, 2.3, 1.0);
            r.render_with_route(e, &[], &mut bev);
        }
        for i in 0..3 {
            assert_eq!(
                bev.channel(channel::VEHICLES + i),
                bev.channel(channel::VEHICLES + 3),
                "size {}",
                cfg.size
            );
        }
    }
}

#[test]
fn ego_pixels_are_empty_in_every_actor_channel() {
    let map = test_map();
    for cfg in SIZES {
        let ego = Pose::new(Vec2::new(-20.0, 0.0), 0.1);
        let (hl, hw) = (2.45, 1.05);
        let mut r = BevRenderer::new(&map, cfg);
        for k in 0..16 {
            let snap = r.push();
            // The ego itself in the list (Roach's level boxes include it) and its neighbours.
            snap.add_vehicle(
                ego.pos,
                Pose::new(ego.pos + Vec2::new(0.3, -0.2), ego.yaw),
                hl,
                hw,
            );
            snap.add_vehicle(
                ego.pos,
                Pose::new(ego_point(ego, 6.0, 0.0), ego.yaw),
                hl,
                hw,
            );
            snap.add_vehicle(
                ego.pos,
                Pose::new(ego_point(ego, -6.5 + 0.1 * k as f32, 0.0), ego.yaw),
                hl,
                hw,
            );
            snap.add_walker(
                ego.pos,
                Pose::new(ego_point(ego, 0.0, 2.0 + 0.01 * k as f32), 0.0),
                0.25,
                0.25,
            );
        }
        let mut bev = Bev::new(cfg);
        r.render_with_route(ego, &[], &mut bev);
        let s = cfg.px_per_m();
        let mut inside = 0;
        for c in channel::VEHICLES..channel::LIGHTS {
            assert!(
                !set_pixels(&bev, c).is_empty(),
                "channel {c} shows the neighbours"
            );
            let mut f = -hl;
            while f <= hl {
                let mut rr = -hw;
                while rr <= hw {
                    assert_eq!(
                        bev.at(c, f, rr),
                        Some(0),
                        "size {}: channel {c} at ego ({f}, {rr})",
                        cfg.size
                    );
                    inside += 1;
                    rr += 0.5 / s;
                }
                f += 0.5 / s;
            }
        }
        assert!(inside > 100);
    }
}

/// A fixed scene: ego 12 m before the junction on lane A at t = 11 s (yellow for A), three
/// vehicles and two walkers, one vehicle driving ahead, a route through the junction.
fn golden_scene(cfg: BevConfig) -> Bev {
    let map = test_map();
    let route = map
        .plan_route(Vec2::new(-90.0, 0.0), 0.0, Vec2::new(200.0, 0.0))
        .unwrap();
    let mut r = BevRenderer::new(&map, cfg);
    let mut bev = Bev::new(cfg);
    let mut ego = Pose::default();
    for k in 0..18 {
        let t = 9.3 + 0.1 * k as f32;
        ego = Pose::new(Vec2::new(80.0 + 0.6 * k as f32, 0.2), 0.03);
        let snap = r.push();
        snap.add_vehicle(
            ego.pos,
            Pose::new(Vec2::new(95.0 + 0.8 * k as f32, 0.1), 0.0),
            2.3,
            1.0,
        );
        snap.add_vehicle(ego.pos, Pose::new(Vec2::new(75.0, 3.6), 0.05), 2.0, 0.9);
        snap.add_vehicle(
            ego.pos,
            Pose::new(Vec2::new(110.0, 12.0 - 0.9 * k as f32), -1.5),
            2.4,
            1.1,
        );
        snap.add_walker(
            ego.pos,
            Pose::new(Vec2::new(101.0, -4.0 + 0.13 * k as f32), 1.57),
            0.25,
            0.25,
        );
        snap.add_walker(ego.pos, Pose::new(Vec2::new(88.0, -3.0), 0.0), 0.25, 0.25);
        snap.add_lights(&map, ego.pos, t);
    }
    let idx = route.line.project(ego.pos).s as usize;
    r.render(ego, &route.line, idx, &mut bev);
    bev
}

#[test]
fn golden_digests_pin_every_channel() {
    const GOLDEN_192: [u64; CHANNELS] = [
        0x3a2ed0648bc9913d,
        0x50e12d68f1bc296a,
        0xa0d74d7437fc61d1,
        0x4604ae59c42dda7f,
        0xd0f5571f85fb0073,
        0xa15b0e0d82faafeb,
        0x4413643c461720fe,
        0x234cd27cd58c1392,
        0xb2ad7fa4aa4c6e6f,
        0x82b96e486de27862,
        0x6c9f5b452ab2a82f,
        0xb06c0776c6e1001,
        0xd8192e3c2e99cd31,
        0xd8192e3c2e99cd31,
        0xd8192e3c2e99cd31,
    ];
    const GOLDEN_64: [u64; CHANNELS] = [
        0x555a88c1ba725438,
        0x12dead7cf15a90da,
        0x2ebcec55a9e116bd,
        0x1c8184b8f2f26e6a,
        0xe67ad9994c9f0169,
        0x5616b1ac1542339b,
        0x2bed988d6b98a1e8,
        0x5c2b3f14b5d642c0,
        0x9e746db48c8f3dbd,
        0x26d68e64d7d3afba,
        0x9dc795b8578547a1,
        0xeca4a16c16f0133d,
        0x55ade1dba666f1c7,
        0x55ade1dba666f1c7,
        0x55ade1dba666f1c7,
    ];
    for (cfg, golden) in [(BevConfig::PAPER, GOLDEN_192), (BevConfig::CPU, GOLDEN_64)] {
        let bev = golden_scene(cfg);
        assert_eq!(bev, golden_scene(cfg), "rendering is deterministic");
        let d = bev.channel_digests();
        let wrong: Vec<usize> = (0..CHANNELS).filter(|&c| d[c] != golden[c]).collect();
        assert!(
            wrong.is_empty(),
            "size {}: channels {wrong:?} changed; digests now {d:#x?}",
            cfg.size
        );
    }
}

#[test]
fn measurements_follow_roach_order_and_signs() {
    let pose = Pose::new(Vec2::ZERO, std::f32::consts::FRAC_PI_2);
    // Heading north at 8 m/s while sliding east (to the ego's right) at 0.5 m/s.
    let m = Measurements::new(
        Control {
            throttle: 0.4,
            brake: 0.0,
            steer: -0.25,
        },
        pose,
        Vec2::new(0.5, 8.0),
    );
    let a = m.to_array();
    assert!(
        (a[4] - 8.0).abs() < 1e-5 && (a[5] - 0.5).abs() < 1e-5,
        "{a:?}"
    );
    assert_eq!(a[0], 0.4);
    assert_eq!(
        a[1], 0.25,
        "physics steer −0.25 (right) is action steer +0.25"
    );
    assert_eq!(a[2], 0.0);
    assert_eq!(m.gear, 2);
    assert!((a[3] - 0.4).abs() < 1e-6);
    assert_eq!(gear_for_speed(0.0), 0);
    assert_eq!(gear_for_speed(3.0), 1);
    assert_eq!(gear_for_speed(30.0), 5);
}

#[test]
fn rgb_render_paints_the_palette_and_the_ego() {
    let map = test_map();
    let cfg = BevConfig::PAPER;
    let ego = Pose::new(Vec2::new(85.0, 0.0), 0.0);
    let bev = render_one(&map, cfg, ego, |s| {
        s.add_lights(&map, ego.pos, 0.0);
        s.add_vehicle(ego.pos, Pose::new(ego_point(ego, 8.0, -3.5), 0.0), 2.3, 1.0);
        let zone = [5.0, 9.0].map(|f| ego_point(ego, f, 3.0));
        s.stop_sign = Some(history::square_zone(&[
            zone[0],
            zone[1],
            ego_point(ego, 9.0, 5.0),
            ego_point(ego, 5.0, 5.0),
        ]));
    });
    let img = to_rgb(&bev, Some(Vec2::new(2.45, 1.05)));
    let px = |f: f32, r: f32| {
        let (c, row) = cfg.pixel_of(f, r).unwrap();
        let k = (row * cfg.size + c) * 3;
        [img[k], img[k + 1], img[k + 2]]
    };
    assert_eq!(px(0.0, 0.0), rgb::colour::EGO);
    assert_eq!(
        px(15.0, 0.0),
        rgb::colour::GREEN,
        "the current frame is not tinted"
    );
    assert_eq!(px(15.0, -3.5), rgb::colour::RED);
    assert_eq!(px(8.0, -3.5), rgb::colour::VEHICLE);
    // The stop sign reads 255 like the red light, but is painted in its own colour.
    assert_eq!(bev.at(channel::LIGHTS + 3, 7.0, 4.0), Some(value::STOP));
    assert_eq!(px(7.0, 4.0), rgb::colour::STOP);
    assert_eq!(px(5.0, 0.0), rgb::colour::ROAD);
    assert_eq!(px(5.0, 10.0), rgb::colour::BACKGROUND);
    assert_eq!(rgb::tint([0, 0, 255], 0.6), [153, 153, 255]);
}

#[test]
fn env_returns_observations_only_when_asked() {
    use crate::weather::Weather;
    use crate::{Action, Env, Scenario};
    let map = test_map();
    let route = map
        .plan_route(Vec2::new(-90.0, 0.0), 0.0, Vec2::new(200.0, 0.0))
        .unwrap();
    let plain = Scenario::new(route.clone(), Weather::ClearNoon, 0, 0, 3);
    let mut env = Env::new(map.clone(), plain.clone());
    assert!(env.reset().observation.is_none());
    assert!(env.step(Action::new(0.0, 0.5)).observation.is_none());

    let mut sc = plain;
    sc.bev = Some(BevConfig::CPU);
    let mut env = Env::new(map, sc);
    let first = env.reset().observation.expect("asked for observations");
    assert_eq!(first.bev.shape(), [CHANNELS, 64, 64]);
    assert_eq!(first.bev.at(channel::DRIVABLE, 0.0, 0.0), Some(value::ON));
    assert_eq!(first.bev.at(channel::ROUTE, 10.0, 0.0), Some(value::ON));
    assert_eq!(first.measurements, Measurements::default());
    let mut last = None;
    for _ in 0..20 {
        last = env.step(Action::new(0.0, 1.0)).observation;
    }
    let obs = last.unwrap();
    assert_eq!(&obs, env.observation().unwrap());
    assert_eq!(obs.measurements.throttle, 1.0);
    assert!(
        obs.measurements.v_long > 1.0 && obs.measurements.v_lat.abs() < 0.1,
        "{:?}",
        obs.measurements
    );
    assert_eq!(obs.bev.at(channel::ROUTE, 10.0, 0.0), Some(value::ON));
    // A reset starts the history again and gives the same first frame.
    let again = env.reset().observation.unwrap();
    assert_eq!(again, first);
}

/// Writes the golden scene as PPM pictures into `$BEV_DUMP_DIR` for a person to look at
/// (`cargo test --release -p sim dump_golden -- --ignored`).
#[test]
#[ignore]
fn dump_golden_scene_pictures() {
    let dir = std::env::var("BEV_DUMP_DIR")
        .unwrap_or_else(|_| std::env::temp_dir().display().to_string());
    for cfg in SIZES {
        let bev = golden_scene(cfg);
        let img = to_rgb(&bev, Some(Vec2::new(2.45, 1.05)));
        let mut out = format!("P6 {} {} 255\n", cfg.size, cfg.size).into_bytes();
        out.extend_from_slice(&img);
        std::fs::write(format!("{dir}/bev_golden_{}.ppm", cfg.size), out).unwrap();
    }
}
