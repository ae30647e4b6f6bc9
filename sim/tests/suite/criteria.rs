//! Every leaderboard criterion fires when it should, at a known place and time.
//!
//! The expert's tests show that a good driver commits no infraction; they would pass just as
//! well if a criterion never fired. Here each one is produced on purpose by a synthetic ego
//! fed straight to the [`Monitor`] (poses along an embedded town's evaluation route, so the map
//! is real and the positions are known to the metre), and checked for its kind, time,
//! position and party, and for what must *not* fire beside it. Vehicle and layout contacts,
//! route deviation, blocking and the timeout are also driven through the whole `Env` in
//! `env.rs`.

use glam::Vec2;
use sim::geom::{segments_intersect, wrap_angle, Pose};
use sim::infractions::{
    Criteria, EgoSample, Infraction, InfractionKind, Monitor, Party, Termination, TAIL_NEAR_SHARE,
};
use sim::map::town::{load_embedded, Town, EMBEDDED_TOWNS};
use sim::map::{LaneGraph, LightState, Route};
use sim::physics::{BodyKind, Control, Physics, PhysicsParams, VehicleParams};

/// The ego's half extents [m] (the simulator's car).
const HALF_LENGTH: f32 = 2.4;
const HALF_WIDTH: f32 = 1.0;
const DT: f32 = 0.1;

/// A synthetic drive along `route`: one monitor, poses given per step.
struct Drive<'a> {
    map: &'a LaneGraph,
    route: &'a Route,
    monitor: Monitor,
    pose: Pose,
    time: f32,
    events: Vec<Infraction>,
    ended: Option<Termination>,
}

impl<'a> Drive<'a> {
    fn new(map: &'a LaneGraph, route: &'a Route, criteria: Criteria, start_time: f32) -> Self {
        Self {
            map,
            route,
            monitor: Monitor::new(route, criteria),
            pose: route.line.pose_at(0.0),
            time: start_time,
            events: Vec::new(),
            ended: None,
        }
    }

    /// One step to `pose` at `speed`, with these new contacts.
    fn step(&mut self, pose: Pose, speed: f32, contacts: &[BodyKind]) -> Vec<Infraction> {
        self.time += DT;
        let ego = EgoSample {
            pose,
            prev_pose: self.pose,
            speed,
            half_length: HALF_LENGTH,
            half_width: HALF_WIDTH,
            time: self.time,
            dt: DT,
        };
        let before = self.events.len();
        let end = self
            .monitor
            .observe(self.map, self.route, &ego, contacts, &mut self.events);
        self.ended = self.ended.or(end);
        self.pose = pose;
        self.events[before..].to_vec()
    }

    /// Drives along the route from the current arc length to `s1` at `speed` (m/s), `offset`
    /// metres to the left of the route, heading along it.
    fn along(&mut self, s0: f32, s1: f32, speed: f32, offset: f32) {
        let mut s = s0;
        while s < s1 && self.ended.is_none() {
            s = (s + speed * DT).min(s1);
            let p = self.route.line.pose_at(s);
            let pose = Pose::new(p.pos + p.left() * offset, p.yaw);
            self.step(pose, speed, &[]);
        }
    }

    fn kinds(&self) -> Vec<InfractionKind> {
        self.events.iter().map(|e| e.kind).collect()
    }
}

fn towns() -> Vec<(&'static str, Town)> {
    EMBEDDED_TOWNS
        .iter()
        .map(|n| (*n, load_embedded(n).expect("embedded towns load")))
        .collect()
}

/// Arc length on `route` where it crosses the segment a–b, if it does.
fn crossing(route: &Route, a: Vec2, b: Vec2) -> Option<f32> {
    let pts = route.line.points();
    let mut s = 0.0;
    for w in pts.windows(2) {
        if segments_intersect(w[0], w[1], a, b) {
            // Where on w[0]–w[1] the line a–b cuts it.
            let (d, e) = (w[1] - w[0], b - a);
            let t = (a - w[0]).perp_dot(e) / d.perp_dot(e);
            return Some(s + t * d.length());
        }
        s += w[0].distance(w[1]);
    }
    None
}

/// A route of an embedded town that crosses a signalled stop line of its own lane, with the
/// arc length of the crossing (the first one), well after the start.
fn route_through_a_light() -> (LaneGraph, Route, sim::map::StopLine, f32) {
    for (_, town) in towns() {
        for i in 0..town.routes.len() {
            let route = town.plan(i).expect("routes plan");
            let first = town
                .graph
                .stop_lines
                .iter()
                .filter(|l| route.contains_lane(l.lane))
                .filter_map(|l| crossing(&route, l.a, l.b).map(|s| (l.clone(), s)))
                .filter(|(_, s)| *s > 40.0)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((line, s)) = first {
                // Only one line on that lane: the crossing decides at once.
                let lines = town
                    .graph
                    .stop_lines
                    .iter()
                    .filter(|l| l.lane == line.lane)
                    .count();
                if lines == 1 {
                    return (town.graph, route, line, s);
                }
            }
        }
    }
    panic!("no embedded route crosses a single stop line");
}

/// The first time ≥ `from` at which `f(state)` holds for a whole second.
fn first_time(
    map: &LaneGraph,
    line: &sim::map::StopLine,
    from: f32,
    f: fn(LightState) -> bool,
) -> f32 {
    let mut t = from;
    loop {
        if (0..=10).all(|k| f(map.signal_state(line.signal, t + k as f32 * 0.1))) {
            return t;
        }
        t += 0.1;
        assert!(t < from + 600.0, "no such phase within 10 min");
    }
}

#[test]
fn walker_contacts_are_collisions_naming_the_walker_once_per_encounter() {
    let town = load_embedded("downtown").unwrap();
    let route = town.plan(0).unwrap();
    let mut d = Drive::new(&town.graph, &route, Criteria::default(), 0.0);
    d.along(0.0, 20.0, 5.0, 0.0);
    assert!(d.events.is_empty(), "{:?}", d.events);
    let at = route.line.pose_at(20.5);
    let hit = d.step(at, 5.0, &[BodyKind::Walker(7)]);
    assert_eq!(hit.len(), 1, "{hit:?}");
    let e = hit[0];
    assert_eq!(e.kind, InfractionKind::CollisionWalker);
    assert_eq!(e.other, Some(Party::Walker(7)));
    assert!((e.time - d.time).abs() < 1e-6);
    assert!(Vec2::from(e.position).distance(at.pos) < 1e-4);
    // The same walker again within 5 s: the same collision (LB1's de-duplication).
    let again = d.step(route.line.pose_at(21.0), 5.0, &[BodyKind::Walker(7)]);
    assert!(again.is_empty(), "{again:?}");
    // A vehicle contact is its own kind, naming the vehicle, 8 m further on.
    d.along(21.0, 29.0, 5.0, 0.0);
    let v = d.step(route.line.pose_at(29.5), 5.0, &[BodyKind::Vehicle(3)]);
    assert_eq!(v.len(), 1);
    assert_eq!(v[0].kind, InfractionKind::CollisionVehicle);
    assert_eq!(v[0].other, Some(Party::Vehicle(3)));
    assert_eq!(
        d.ended, None,
        "collisions do not end a route under LB1's rules"
    );
    // With terminate_on_collision (data collection), a contact ends the episode.
    let criteria = Criteria {
        terminate_on_collision: true,
        ..Criteria::default()
    };
    let mut d = Drive::new(&town.graph, &route, criteria, 0.0);
    d.along(0.0, 10.0, 5.0, 0.0);
    d.step(route.line.pose_at(10.5), 5.0, &[BodyKind::Walker(2)]);
    assert_eq!(d.ended, Some(Termination::Collision));
}

/// The first time ≥ `from` (on the 0.1 s grid) at which the light turns from yellow to red.
fn yellow_to_red(map: &LaneGraph, line: &sim::map::StopLine, from: f32) -> f32 {
    let mut t = from;
    loop {
        let state = |t: f32| map.signal_state(line.signal, t);
        if state(t - 0.1) == LightState::Yellow && state(t) == LightState::Red {
            return t;
        }
        t += 0.1;
        assert!(t < from + 600.0, "no yellow-to-red change within 10 min");
    }
}

/// Arc length of the ego centre when LB1's tail segment (its near end 0.8 half lengths
/// behind the centre) reaches the stop line at `s_line`.
fn tail_at_line(s_line: f32) -> f32 {
    s_line + TAIL_NEAR_SHARE * HALF_LENGTH
}

fn red_runs(d: &Drive) -> Vec<Infraction> {
    d.events
        .iter()
        .filter(|e| e.kind == InfractionKind::RedLight)
        .copied()
        .collect()
}

#[test]
fn the_tail_segment_crossing_a_red_stop_line_is_a_run_at_that_step() {
    let (map, route, line, s_line) = route_through_a_light();
    let speed = 8.0;
    // Arrive with the tail's near end at the line 0.35 s into a second that is red throughout.
    let lead = tail_at_line(s_line) / speed;
    let t_red = first_time(&map, &line, lead + 1.0, |l| l == LightState::Red);
    let t_cross = t_red + 0.35;
    let mut d = Drive::new(&map, &route, Criteria::default(), t_cross - lead);
    d.along(0.0, s_line + 15.0, speed, 0.0);
    let reds = red_runs(&d);
    assert_eq!(reds.len(), 1, "one run, counted once: {:?}", d.events);
    let mid = (line.a + line.b) / 2.0;
    assert!(
        Vec2::from(reds[0].position).distance(mid) < 1e-3,
        "the run is placed at the light's stop line: {:?} vs {mid}",
        reds[0].position
    );
    assert!(
        reds[0].time >= t_cross - 1e-3 && reds[0].time < t_cross + 0.1 + 1e-3,
        "the run is the step in which the tail reaches the line: {} vs {t_cross}",
        reds[0].time
    );
    // The same drive at green: nothing.
    let t_green = first_time(&map, &line, lead + 1.0, |l| l == LightState::Green);
    let mut d = Drive::new(&map, &route, Criteria::default(), t_green + 0.35 - lead);
    d.along(0.0, s_line + 15.0, speed, 0.0);
    assert!(red_runs(&d).is_empty(), "{:?}", d.events);
}

#[test]
fn stopping_with_the_nose_over_a_red_line_is_not_a_run() {
    let (map, route, line, s_line) = route_through_a_light();
    let speed = 5.0;
    // The front bumper crosses the line at red and stops 1.5 m past it (the old front-sweep
    // rule's run); the tail's near end stays 2.8 m before it while the ego stands out the red.
    let stop = s_line - HALF_LENGTH + 1.5;
    let lead = (s_line - HALF_LENGTH) / speed;
    let t_red = first_time(&map, &line, lead + 1.0, |l| l == LightState::Red);
    let t_front = t_red + 0.1;
    let mut d = Drive::new(&map, &route, Criteria::default(), t_front - lead);
    d.along(0.0, stop, speed, 0.0);
    assert_eq!(map.signal_state(line.signal, t_front), LightState::Red);
    assert!(
        crossing(&route, line.a, line.b).is_some_and(|s| s < stop + HALF_LENGTH),
        "the nose is over the line"
    );
    let mut standing = 0;
    while map.signal_state(line.signal, d.time + DT) == LightState::Red {
        d.step(route.line.pose_at(stop), 0.0, &[]);
        standing += 1;
    }
    assert!(standing >= 10, "stood {standing} steps at red");
    assert!(red_runs(&d).is_empty(), "{:?}", d.events);
}

#[test]
fn entering_on_late_yellow_and_crossing_at_red_is_a_run() {
    let (map, route, line, s_line) = route_through_a_light();
    let speed = 8.0;
    // The front bumper crosses the line 0.15 s before the light turns red; the tail's near
    // end, 1.8 half lengths further back, crosses 0.55 s later, at red.
    let t_change = yellow_to_red(&map, &line, 60.0);
    let t_front = t_change - 0.15;
    let lead = (s_line - HALF_LENGTH) / speed;
    let mut d = Drive::new(&map, &route, Criteria::default(), t_front - lead);
    d.along(0.0, s_line + 15.0, speed, 0.0);
    assert_eq!(
        map.signal_state(line.signal, t_front),
        LightState::Yellow,
        "the ego enters on yellow"
    );
    let t_tail = t_front + (1.0 + TAIL_NEAR_SHARE) * HALF_LENGTH / speed;
    let reds = red_runs(&d);
    assert_eq!(reds.len(), 1, "{:?}", d.events);
    assert!(
        (reds[0].time - t_tail).abs() <= 0.1 + 1e-3,
        "counted when the tail crosses: {} vs {t_tail}",
        reds[0].time
    );
}

/// A route through a stop sign's zone, with the arc length where it enters the zone.
fn route_through_a_stop_sign() -> (LaneGraph, Route, f32, f32) {
    for (_, town) in towns() {
        for i in 0..town.routes.len() {
            let route = town.plan(i).expect("routes plan");
            for sign in &town.graph.stop_signs {
                if !route.contains_lane(sign.lane) {
                    continue;
                }
                let inside =
                    |s: f32| sim::geom::point_in_polygon(route.line.point_at(s), &sign.zone);
                let mut s = 30.0;
                while s < route.length() && !inside(s) {
                    s += 0.25;
                }
                if s >= route.length() {
                    continue;
                }
                let enter = s;
                while s < route.length() && inside(s) {
                    s += 0.25;
                }
                if s < route.length() {
                    return (town.graph.clone(), route, enter, s);
                }
            }
        }
    }
    panic!("no embedded route passes a stop sign");
}

#[test]
fn passing_a_stop_sign_without_stopping_is_a_run_and_stopping_is_not() {
    let (map, route, enter, leave) = route_through_a_stop_sign();
    // Rolling through at 4 m/s: a run, when the ego leaves the zone.
    let mut d = Drive::new(&map, &route, Criteria::default(), 0.0);
    d.along(0.0, leave + 10.0, 4.0, 0.0);
    let runs: Vec<_> = d
        .events
        .iter()
        .filter(|e| e.kind == InfractionKind::StopSign)
        .collect();
    assert_eq!(runs.len(), 1, "{:?}", d.events);
    let p = Vec2::from(runs[0].position);
    let exit = route.line.point_at(leave);
    assert!(
        p.distance(exit) < 0.8,
        "the run is placed where the ego leaves the zone: {p} vs {exit}"
    );
    // The same with a full stop inside the zone: no run.
    let mut d = Drive::new(&map, &route, Criteria::default(), 0.0);
    let stop_at = (enter + leave) / 2.0;
    d.along(0.0, stop_at, 4.0, 0.0);
    for _ in 0..5 {
        d.step(route.line.pose_at(stop_at), 0.0, &[]);
    }
    d.along(stop_at, leave + 10.0, 4.0, 0.0);
    assert!(
        !d.kinds().contains(&InfractionKind::StopSign),
        "{:?}",
        d.events
    );
}

/// A stretch of `route` from arc length `s0` on, `len` metres long, outside every junction.
fn straight_stretch(map: &LaneGraph, route: &Route, len: f32) -> f32 {
    let outside = |s: f32| {
        let p = route.line.point_at(s);
        !map.junctions
            .iter()
            .any(|j| sim::geom::point_in_polygon(p, &j.polygon))
            && map
                .nearest_lane(p, 3.0)
                .is_some_and(|h| map.lane(h.lane).junction.is_none())
    };
    let mut s0 = 10.0;
    while s0 + len < route.length() {
        if (0..=(len as usize)).all(|k| outside(s0 + k as f32)) {
            return s0;
        }
        s0 += 1.0;
    }
    panic!("no {len} m stretch outside junctions");
}

#[test]
fn progress_off_the_lanes_counts_as_outside_route_lanes() {
    let town = load_embedded("downtown").unwrap();
    let route = town.plan(0).unwrap();
    let s0 = straight_stretch(&town.graph, &route, 25.0);
    // On the route: nothing outside.
    let mut d = Drive::new(&town.graph, &route, Criteria::default(), 0.0);
    d.along(0.0, s0 + 25.0, 5.0, 0.0);
    assert_eq!(d.monitor.progress().outside_lanes_m, 0.0);
    // 20 m driven 9 m to the right of the route's centre line (beyond half a lane + 1.3 m of
    // every lane, or on no lane at all): about 20 m outside, nothing else.
    let mut d = Drive::new(&town.graph, &route, Criteria::default(), 0.0);
    d.along(0.0, s0, 5.0, 0.0);
    let lateral = -9.0;
    let far = |s: f32| {
        let p = route.line.pose_at(s);
        p.pos + p.left() * lateral
    };
    let lanes_far = (0..=20).all(|k| {
        town.graph
            .nearest_lane(far(s0 + 2.0 + k as f32), 30.0)
            .is_none_or(|h| h.distance > town.graph.lane(h.lane).width / 2.0 + 1.3)
    });
    if lanes_far {
        d.along(s0, s0 + 2.0, 5.0, lateral / 2.0);
        d.along(s0 + 2.0, s0 + 22.0, 5.0, lateral);
        let outside = d.monitor.progress().outside_lanes_m;
        assert!(
            (18.0..=23.0).contains(&outside),
            "about 20 m outside the lanes, got {outside}"
        );
    } else {
        panic!("the test's stretch has a lane 9 m to the right: pick another route");
    }
}

#[test]
fn progress_against_the_lane_direction_counts_as_outside_route_lanes() {
    // On a two-way road: drive the route's direction on the lane of the other direction.
    for (_, town) in towns() {
        let map = &town.graph;
        for i in 0..town.routes.len() {
            let route = town.plan(i).unwrap();
            let Ok(s0) = std::panic::catch_unwind(|| straight_stretch(map, &route, 25.0)) else {
                continue;
            };
            // The opposite lane beside the route's lane over the whole stretch, at one offset.
            let opposite = |s: f32| {
                let p = route.line.pose_at(s);
                map.nearest_lane_aligned(
                    p.pos + p.left() * 3.5,
                    p.yaw + std::f32::consts::PI,
                    0.3,
                    1.0,
                )
            };
            if !(0..=20).all(|k| opposite(s0 + 2.0 + k as f32).is_some()) {
                continue;
            }
            let mut d = Drive::new(map, &route, Criteria::default(), 0.0);
            d.along(0.0, s0, 5.0, 0.0);
            d.along(s0, s0 + 2.0, 5.0, 1.75);
            d.along(s0 + 2.0, s0 + 22.0, 5.0, 3.5);
            let outside = d.monitor.progress().outside_lanes_m;
            assert!(
                (18.0..=23.0).contains(&outside),
                "about 20 m against the lane, got {outside}"
            );
            assert!(
                !d.kinds().contains(&InfractionKind::CollisionLayout),
                "the other lane is drivable: {:?}",
                d.events
            );
            return;
        }
    }
    panic!("no embedded route runs beside an opposite lane");
}

/// The ego in the physics world with the town's building line, from `start` at `speed`,
/// wheels straight and the throttle holding the speed, watched by a monitor on `route`
/// through the physics' own contact events. Returns the events and the pose after each step.
fn physics_drive(
    map: &LaneGraph,
    route: &Route,
    start: Pose,
    speed: f32,
    steps: usize,
) -> (Vec<Infraction>, Monitor, Vec<(f32, Pose)>) {
    let mut physics = Physics::new(PhysicsParams::default());
    physics.spawn_ego(start, speed, VehicleParams::default());
    assert!(!map.building_line().loops().is_empty());
    physics.set_layout(map.building_line().shapes());
    let mut monitor = Monitor::new(route, Criteria::default());
    let (mut events, mut poses) = (Vec::new(), Vec::new());
    let mut prev = start;
    for k in 1..=steps {
        let v = physics.ego().unwrap().speed();
        let control = Control {
            throttle: ((speed - v) * 0.5).clamp(0.0, 1.0),
            brake: 0.0,
            steer: 0.0,
        };
        let parties: Vec<BodyKind> = physics
            .step(DT, control, 1.0)
            .iter()
            .filter(|c| c.a == BodyKind::Ego)
            .map(|c| c.b)
            .collect();
        let now = physics.ego().unwrap();
        let time = k as f32 * DT;
        let ego = EgoSample {
            pose: now.pose,
            prev_pose: prev,
            speed: now.speed(),
            half_length: HALF_LENGTH,
            half_width: HALF_WIDTH,
            time,
            dt: DT,
        };
        monitor.observe(map, route, &ego, &parties, &mut events);
        poses.push((time, now.pose));
        prev = now.pose;
    }
    (events, monitor, poses)
}

/// A straight 40 m stretch of a downtown route with the building line to its right at one
/// distance: (the map, a route from the stretch's start, the start pose, that distance).
fn beside_a_building_line() -> (LaneGraph, Route, Pose, f32) {
    let town = load_embedded("downtown").unwrap();
    let map = town.graph.clone();
    for i in 0..town.routes.len() {
        let planned = town.plan(i).unwrap();
        let Ok(s0) = std::panic::catch_unwind(|| straight_stretch(&map, &planned, 40.0)) else {
            continue;
        };
        let right = |s: f32| {
            let p = planned.line.pose_at(s);
            map.building_line().cast(p.pos, -p.left(), 20.0)
        };
        let Some(d0) = right(s0) else { continue };
        let straight = (0..=40).all(|k| {
            let p = planned.line.pose_at(s0 + k as f32);
            (wrap_angle(p.yaw - planned.line.pose_at(s0).yaw)).abs() < 1e-3
                && right(s0 + k as f32).is_some_and(|d| (d - d0).abs() < 0.05)
        });
        if straight {
            let start = planned.line.pose_at(s0);
            let goal = planned.line.point_at(s0 + 40.0);
            let route = map.plan_route(start.pos, start.yaw, goal).unwrap();
            return (map, route, start, d0);
        }
    }
    panic!("no straight downtown stretch beside a building line");
}

#[test]
fn crossing_the_building_line_is_a_layout_contact_where_and_when_it_is_reached() {
    let (map, route, road, d_line) = beside_a_building_line();
    let start = road;
    // Head 20° to the right of the lane at 6 m/s, across the lanes and the sidewalk.
    let heading = start.yaw - 20f32.to_radians();
    let start = Pose::new(start.pos, heading);
    let speed = 6.0;
    // Where the box first meets the line, by parry ray casts from its corners.
    let dir = start.forward();
    let reach = sim::geom::box_corners(&start, HALF_LENGTH, HALF_WIDTH)
        .iter()
        .filter_map(|c| map.building_line().cast(*c, dir, 60.0))
        .fold(f32::INFINITY, f32::min);
    assert!(
        reach.is_finite() && reach > 5.0,
        "the line is {reach} m ahead"
    );
    let t_reach = reach / speed;
    let (events, _, poses) = physics_drive(&map, &route, start, speed, 60);
    let layout: Vec<_> = events
        .iter()
        .filter(|e| e.kind == InfractionKind::CollisionLayout)
        .collect();
    assert_eq!(layout.len(), 1, "{events:?}");
    let e = layout[0];
    assert_eq!(e.other, Some(Party::Layout));
    assert!(
        e.time >= t_reach - 0.05 && e.time <= t_reach + 0.15,
        "the contact at {} s, the line reached at {t_reach} s",
        e.time
    );
    let expected = start.pos + dir * reach;
    assert!(
        Vec2::from(e.position).distance(expected) < speed * DT + 0.2,
        "the contact at {:?}, expected about {expected}",
        e.position
    );
    // Lanes and sidewalk before it were no collision; after it the wall held the ego.
    assert!(
        events.iter().all(|e| !matches!(
            e.kind,
            InfractionKind::CollisionVehicle | InfractionKind::CollisionWalker
        )),
        "{events:?}"
    );
    let right = -road.left();
    let deepest = poses
        .iter()
        .flat_map(|(_, p)| sim::geom::box_corners(p, HALF_LENGTH, HALF_WIDTH))
        .map(|c| (c - road.pos).dot(right))
        .fold(f32::NEG_INFINITY, f32::max);
    assert!(
        deepest < d_line + 0.1,
        "a corner got {deepest} m right of the road's start, the line is at {d_line} m"
    );
}

#[test]
fn driving_on_the_sidewalk_is_outside_the_lanes_but_no_layout_contact() {
    let (map, route, start, d_line) = beside_a_building_line();
    // The ego's outer side 0.1 m short of the building line, along the road for 30 m.
    let offset = d_line - HALF_WIDTH - 0.1;
    let on_walk = Pose::new(start.pos - start.left() * offset, start.yaw);
    let hit = map.nearest_lane(on_walk.pos, 30.0).unwrap();
    assert!(
        hit.distance > map.lane(hit.lane).width / 2.0 + 1.3,
        "the ego centre is off every lane: {} m from '{}'",
        hit.distance,
        map.lane(hit.lane).name
    );
    assert!(
        !map.is_drivable(on_walk.pos),
        "the ego is on the sidewalk, off the road"
    );
    let (events, monitor, _) = physics_drive(&map, &route, on_walk, 5.0, 60);
    assert!(
        !events
            .iter()
            .any(|e| e.kind == InfractionKind::CollisionLayout),
        "{events:?}"
    );
    let p = monitor.progress();
    let share = p.outside_lanes_m / (p.completion / 100.0 * p.route_length);
    assert!(p.outside_lanes_m > 25.0 && share > 0.95, "{p:?}");
    // Control: 0.2 m further out the same drive scrapes the building line at once.
    let beyond = Pose::new(on_walk.pos - start.left() * 0.2, start.yaw);
    let (events, _, _) = physics_drive(&map, &route, beyond, 5.0, 10);
    let layout: Vec<_> = events
        .iter()
        .filter(|e| e.kind == InfractionKind::CollisionLayout)
        .collect();
    assert!(
        layout.len() == 1 && layout[0].time <= 0.1 + 1e-3,
        "{events:?}"
    );
}
