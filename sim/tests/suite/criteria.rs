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
use sim::geom::{segments_intersect, Pose};
use sim::infractions::{
    Criteria, EgoSample, Infraction, InfractionKind, Monitor, Party, Termination,
};
use sim::map::town::{load_embedded, Town, EMBEDDED_TOWNS};
use sim::map::{LaneGraph, LightState, Route};
use sim::physics::BodyKind;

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

#[test]
fn crossing_a_red_stop_line_is_a_red_light_run_and_a_green_one_is_not() {
    let (map, route, line, s_line) = route_through_a_light();
    let speed = 8.0;
    // Arrive with the front bumper at the line at a time when the light is red throughout.
    let lead = (s_line - HALF_LENGTH) / speed;
    let t_red = first_time(&map, &line, lead + 1.0, |l| l == LightState::Red);
    let mut d = Drive::new(&map, &route, Criteria::default(), t_red - lead);
    d.along(0.0, s_line + 15.0, speed, 0.0);
    let reds: Vec<_> = d
        .events
        .iter()
        .filter(|e| e.kind == InfractionKind::RedLight)
        .collect();
    assert_eq!(reds.len(), 1, "{:?}", d.events);
    let mid = (line.a + line.b) / 2.0;
    assert!(
        Vec2::from(reds[0].position).distance(mid) < 2.0,
        "the run is placed at the line: {:?} vs {mid}",
        reds[0].position
    );
    assert!(
        (reds[0].time - t_red).abs() <= 0.3,
        "the run is timed at the crossing: {} vs {t_red}",
        reds[0].time
    );
    // The same drive at green: nothing.
    let t_green = first_time(&map, &line, lead + 1.0, |l| l == LightState::Green);
    let mut d = Drive::new(&map, &route, Criteria::default(), t_green - lead);
    d.along(0.0, s_line + 15.0, speed, 0.0);
    assert!(
        !d.kinds().contains(&InfractionKind::RedLight),
        "{:?}",
        d.events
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
