//! Behavioural tests of the physics world: each asserts a physical property.

use super::*;

const DT: f32 = 0.1;

fn world_with_ego(speed: f32) -> Physics {
    let mut p = Physics::new(PhysicsParams::default());
    p.spawn_ego(Pose::new(Vec2::ZERO, 0.0), speed, VehicleParams::default());
    p
}

fn ego(p: &Physics) -> EgoState {
    p.ego().expect("ego spawned")
}

fn full_throttle() -> Control {
    Control {
        throttle: 1.0,
        brake: 0.0,
        steer: 0.0,
    }
}

#[test]
fn physics_full_throttle_reaches_100_kmh_in_5_to_15_s() {
    let mut p = world_with_ego(0.0);
    let mut t = 0.0;
    while ego(&p).speed() < 100.0 / 3.6 && t < 30.0 {
        p.step(DT, full_throttle(), 1.0);
        t += DT;
    }
    println!("0-100 km/h in {t:.1} s");
    assert!((5.0..=15.0).contains(&t), "0-100 km/h took {t} s");
    // Straight line: no lateral drift.
    let s = ego(&p);
    assert!(
        s.pose.pos.y.abs() < 1e-3 && s.pose.yaw.abs() < 1e-4,
        "{s:?}"
    );
}

fn braking_distance(mu: f32) -> f32 {
    let mut p = world_with_ego(50.0 / 3.6);
    let brake = Control {
        throttle: 0.0,
        brake: 1.0,
        steer: 0.0,
    };
    for _ in 0..200 {
        p.step(DT, brake, mu);
        if ego(&p).speed() < 1e-3 {
            break;
        }
    }
    let s = ego(&p);
    assert!(s.speed() < 1e-3, "still moving: {s:?}");
    s.pose.pos.x
}

#[test]
fn physics_braking_distance_grows_on_low_friction() {
    let dry = braking_distance(1.0);
    let wet = braking_distance(0.5);
    println!("braking from 50 km/h: {dry:.2} m at mu=1, {wet:.2} m at mu=0.5");
    assert!((10.0..=20.0).contains(&dry), "dry braking distance {dry}");
    assert!(wet > dry * 1.3, "wet {wet} vs dry {dry}");
    assert!(wet < 35.0, "wet braking distance {wet}");
}

#[test]
fn physics_full_lock_turn_radius_matches_kinematic_bicycle() {
    let vp = VehicleParams::default();
    let mut p = world_with_ego(0.0);
    let target_speed = 2.5;
    let b = vp.cg_to_rear();
    let mut rear_points = Vec::new();
    for i in 0..400 {
        let v = ego(&p).local_velocity().x;
        let throttle = ((target_speed - v) * 0.5).clamp(0.0, 1.0);
        p.step(
            DT,
            Control {
                throttle,
                brake: 0.0,
                steer: 1.0,
            },
            1.0,
        );
        if i >= 200 {
            let s = ego(&p);
            rear_points.push(s.pose.to_world(Vec2::new(-b, 0.0)));
        }
    }
    let s = ego(&p);
    assert!((s.speed() - target_speed).abs() < 0.3, "not steady: {s:?}");
    // Circle fit: centre = mean of the points over many laps, radius = mean distance.
    let centre = rear_points.iter().copied().sum::<Vec2>() / rear_points.len() as f32;
    let radius =
        rear_points.iter().map(|q| q.distance(centre)).sum::<f32>() / rear_points.len() as f32;
    let spread = rear_points
        .iter()
        .map(|q| (q.distance(centre) - radius).abs())
        .fold(0.0, f32::max);
    let expected = vp.wheelbase / vp.max_steer.tan();
    println!("full-lock radius {radius:.3} m (rear axle), expected {expected:.3} m, spread {spread:.3} m");
    assert!(spread < 0.1 * radius, "not a circle: spread {spread}");
    assert!(
        (radius - expected).abs() < 0.15 * expected,
        "radius {radius} vs {expected}"
    );
    // And counter-clockwise (steer > 0 turns left).
    assert!(s.yaw_rate > 0.0);
}

#[test]
fn physics_ego_into_kinematic_vehicle_gives_one_contact() {
    let mut p = world_with_ego(5.0);
    // A parked car 15 m ahead, across the lane.
    let parked = BodyKind::Vehicle(7);
    assert!(p.add_kinematic(parked, Pose::new(Vec2::new(15.0, 0.0), 1.0), 2.4, 1.0));
    let mut contacts = Vec::new();
    for _ in 0..100 {
        // Keep pushing into it for several seconds after the impact.
        contacts.extend(p.step(DT, full_throttle(), 1.0));
    }
    println!("contacts: {contacts:?}");
    assert_eq!(contacts.len(), 1, "{contacts:?}");
    let c = contacts[0];
    assert_eq!((c.a, c.b), (BodyKind::Ego, parked));
    // The point lies between the two car centres, near the front of the ego.
    assert!(
        c.point.x > 11.0 && c.point.x < 15.0 && c.point.y.abs() < 2.0,
        "{c:?}"
    );
    // The parked car did not move (kinematic) and the ego did not pass through it.
    assert_eq!(
        p.kinematic_pose(parked),
        Some(Pose::new(Vec2::new(15.0, 0.0), 1.0))
    );
    assert!(ego(&p).pose.pos.x < 13.0, "{:?}", ego(&p));
}

#[test]
fn physics_kinematic_pairs_report_contacts_but_not_walker_pairs() {
    let mut p = Physics::new(PhysicsParams::default());
    let car = BodyKind::Vehicle(1);
    let ped = BodyKind::Walker(2);
    let ped2 = BodyKind::Walker(3);
    p.add_kinematic(car, Pose::new(Vec2::new(0.0, 0.0), 0.0), 2.4, 1.0);
    p.add_kinematic(ped, Pose::new(Vec2::new(10.0, 0.0), 0.0), 0.3, 0.3);
    p.add_kinematic(ped2, Pose::new(Vec2::new(10.0, 0.1), 0.0), 0.3, 0.3);
    let mut contacts = Vec::new();
    for k in 1..=30 {
        p.set_kinematic_target(car, Pose::new(Vec2::new(0.5 * k as f32, 0.0), 0.0));
        contacts.extend(p.step(DT, Control::default(), 1.0));
    }
    println!("contacts: {contacts:?}");
    let pairs: Vec<_> = contacts.iter().map(|c| (c.a, c.b)).collect();
    assert_eq!(pairs, vec![(car, ped), (car, ped2)]);
    assert!(
        contacts[0].point.x > 7.0 && contacts[0].point.x < 10.0,
        "{contacts:?}"
    );
}

fn scripted_run() -> Vec<u32> {
    let mut p = world_with_ego(8.0);
    for i in 0..20u32 {
        let kind = if i % 3 == 0 {
            BodyKind::Walker(i)
        } else {
            BodyKind::Vehicle(i)
        };
        p.add_kinematic(
            kind,
            Pose::new(
                Vec2::new(10.0 + 6.0 * i as f32, -4.0 + (i % 4) as f32 * 2.5),
                0.3,
            ),
            2.0,
            0.9,
        );
    }
    let mut bits = Vec::new();
    for s in 0..300u32 {
        let t = s as f32 * DT;
        for i in 0..20u32 {
            let kind = if i % 3 == 0 {
                BodyKind::Walker(i)
            } else {
                BodyKind::Vehicle(i)
            };
            let pos = Vec2::new(
                10.0 + 6.0 * i as f32 + 3.0 * (0.3 * t + i as f32).sin(),
                -4.0 + (i % 4) as f32 * 2.5,
            );
            p.set_kinematic_target(kind, Pose::new(pos, 0.3 + 0.2 * t));
        }
        let control = Control {
            throttle: 0.6,
            brake: if s % 50 < 10 { 0.5 } else { 0.0 },
            steer: (0.05 * t).sin(),
        };
        for c in p.step(DT, control, if s < 150 { 1.0 } else { 0.6 }) {
            bits.extend([c.point.x.to_bits(), c.point.y.to_bits()]);
        }
        p.digest_into(&mut |b: &[u8]| bits.push(u32::from_le_bytes([b[0], b[1], b[2], b[3]])));
    }
    bits
}

#[test]
fn physics_is_deterministic() {
    let a = scripted_run();
    let b = scripted_run();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "runs differ");
}

#[test]
fn physics_rest_without_throttle_and_braking_never_reverses() {
    let mut p = world_with_ego(0.0);
    for _ in 0..100 {
        p.step(DT, Control::default(), 1.0);
    }
    let s = ego(&p);
    assert_eq!(s.pose, Pose::new(Vec2::ZERO, 0.0), "crept: {s:?}");
    assert_eq!(s.velocity, Vec2::ZERO);
    // Steering at rest does not move the car either.
    for _ in 0..20 {
        p.step(
            DT,
            Control {
                throttle: 0.0,
                brake: 0.0,
                steer: 1.0,
            },
            1.0,
        );
    }
    assert_eq!(ego(&p).pose.pos, Vec2::ZERO);

    let mut p = world_with_ego(15.0);
    let mut max_x = f32::MIN;
    for i in 0..150 {
        let steer = if i < 20 { 0.3 } else { 0.0 };
        p.step(
            DT,
            Control {
                throttle: 0.0,
                brake: 1.0,
                steer,
            },
            0.7,
        );
        let s = ego(&p);
        assert!(
            s.local_velocity().x >= -1e-4,
            "went backwards at step {i}: {s:?}"
        );
        let along = s.pose.pos.length();
        assert!(along >= max_x - 1e-4, "moved back at step {i}");
        max_x = max_x.max(along);
    }
    assert!(ego(&p).speed() < 1e-4);
}

/// Cost of one control step with the ego among 50 vehicles and 30 walkers. Run with
/// `cargo test --release -p sim physics_step_timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn physics_step_timing() {
    for substeps in [1, 2, 3, 4] {
        let us = time_steps(PhysicsParams {
            substeps,
            ..PhysicsParams::default()
        });
        println!("physics step (ego + 80 kinematic, {substeps} substeps): {us:.1} us");
    }
}

fn time_steps(params: PhysicsParams) -> f64 {
    let mut p = Physics::new(params);
    p.spawn_ego(Pose::new(Vec2::ZERO, 0.0), 10.0, VehicleParams::default());
    for i in 0..80u32 {
        let kind = if i < 50 {
            BodyKind::Vehicle(i)
        } else {
            BodyKind::Walker(i)
        };
        let (hl, hw) = if i < 50 { (2.3, 1.0) } else { (0.3, 0.3) };
        let pos = Vec2::new(
            -200.0 + 5.0 * (i % 40) as f32,
            if i < 40 { 8.0 } else { -8.0 } + (i / 40) as f32 * 4.0,
        );
        p.add_kinematic(kind, Pose::new(pos, 0.0), hl, hw);
    }
    let steps = 5000;
    let start = std::time::Instant::now();
    for s in 0..steps {
        let t = s as f32 * DT;
        for i in 0..80u32 {
            let kind = if i < 50 {
                BodyKind::Vehicle(i)
            } else {
                BodyKind::Walker(i)
            };
            let speed = if i < 50 { 8.0 } else { 1.3 };
            let pos = Vec2::new(
                -200.0 + 5.0 * (i % 40) as f32 + speed * t,
                if i < 40 { 8.0 } else { -8.0 } + (i / 40) as f32 * 4.0,
            );
            p.set_kinematic_target(kind, Pose::new(pos, 0.0));
        }
        p.step(
            DT,
            Control {
                throttle: 0.3,
                brake: 0.0,
                steer: 0.1 * (t * 0.2).sin(),
            },
            1.0,
        );
    }
    start.elapsed().as_secs_f64() * 1e6 / steps as f64
}

fn step_steer_response(substeps: u32, mu: f32) -> EgoState {
    let mut p = Physics::new(PhysicsParams {
        substeps,
        ..PhysicsParams::default()
    });
    p.spawn_ego(Pose::new(Vec2::ZERO, 0.0), 20.0, VehicleParams::default());
    for _ in 0..30 {
        p.step(
            DT,
            Control {
                throttle: 0.3,
                brake: 0.0,
                steer: 0.15,
            },
            mu,
        );
    }
    ego(&p)
}

#[test]
fn physics_high_speed_cornering_converges_in_substeps_and_saturates() {
    let reference = step_steer_response(16, 1.0);
    let default = step_steer_response(PhysicsParams::default().substeps, 1.0);
    println!(
        "yaw rate after 3 s step steer at 20 m/s: {:.4} (default substeps) vs {:.4} (16)",
        default.yaw_rate, reference.yaw_rate
    );
    assert!(reference.yaw_rate > 0.1);
    assert!((default.yaw_rate - reference.yaw_rate).abs() < 0.03 * reference.yaw_rate);
    assert!(
        default.pose.pos.distance(reference.pose.pos) < 0.5,
        "{default:?} vs {reference:?}"
    );
    // On a slippery road the same command cannot exceed the friction limit: lateral
    // acceleration v·r stays below μ g (plus a margin for the transient), and nothing blows up.
    let slippery = step_steer_response(PhysicsParams::default().substeps, 0.3);
    let lat_acc = slippery.speed() * slippery.yaw_rate.abs();
    println!(
        "mu=0.3: speed {:.2} m/s, yaw rate {:.3} rad/s, v*r {lat_acc:.2} m/s^2",
        slippery.speed(),
        slippery.yaw_rate
    );
    assert!(
        slippery.speed().is_finite() && lat_acc < 0.3 * GRAVITY * 1.2,
        "{slippery:?}"
    );
}

#[test]
fn physics_kinematic_vehicle_pushes_braked_ego() {
    let mut p = world_with_ego(0.0);
    let pusher = BodyKind::Vehicle(3);
    // Behind the ego (rear bumper at x = −2.45), moving forward at 3 m/s.
    p.add_kinematic(pusher, Pose::new(Vec2::new(-6.0, 0.0), 0.0), 2.4, 1.0);
    let mut contacts = Vec::new();
    for k in 1..=30 {
        p.set_kinematic_target(
            pusher,
            Pose::new(Vec2::new(-6.0 + 0.3 * k as f32, 0.0), 0.0),
        );
        contacts.extend(p.step(
            DT,
            Control {
                throttle: 0.0,
                brake: 1.0,
                steer: 0.0,
            },
            1.0,
        ));
    }
    let s = ego(&p);
    println!("pushed ego: {s:?}, contacts {contacts:?}");
    assert_eq!(
        contacts.iter().map(|c| (c.a, c.b)).collect::<Vec<_>>(),
        vec![(BodyKind::Ego, pusher)]
    );
    // The pusher front is at 3.0 + 2.4 = 5.4 m: the ego's rear (x − 2.45) is no further back.
    assert!(s.pose.pos.x > 5.4 + 2.45 - 0.1, "{s:?}");
    assert!(
        s.pose.pos.y.abs() < 0.05 && s.pose.yaw.abs() < 0.02,
        "{s:?}"
    );
}

#[test]
fn physics_the_layout_stops_the_ego_reports_one_contact_and_ignores_traffic() {
    let mut p = world_with_ego(5.0);
    // A wall 10 m ahead of the ego's front, in two overlapping pieces that the front meets
    // together; a background car drives through it.
    let seg = |y0: f32, y1: f32| {
        SharedShape::polyline(vec![Vec2::new(12.45, y0), Vec2::new(12.45, y1)], None)
    };
    p.set_layout([seg(-5.0, 0.3), seg(-0.3, 5.0)]);
    let car = BodyKind::Vehicle(1);
    assert!(p.add_kinematic(car, Pose::new(Vec2::new(12.45, 20.0), 0.0), 2.4, 1.0));
    let mut contacts = Vec::new();
    for k in 1..=40 {
        p.set_kinematic_target(car, Pose::new(Vec2::new(12.45 + 0.5 * k as f32, 20.0), 0.0));
        // Hold 5 m/s.
        let control = Control {
            throttle: ((5.0 - ego(&p).speed()) * 0.5).clamp(0.0, 1.0),
            brake: 0.0,
            steer: 0.0,
        };
        contacts.extend(p.step(DT, control, 1.0).into_iter().map(|c| (k, c.a, c.b)));
    }
    assert_eq!(contacts.len(), 1, "{contacts:?}");
    let (k, a, b) = contacts[0];
    assert_eq!((a, b), (BodyKind::Ego, BodyKind::Layout));
    assert!((19..=21).contains(&k), "10 m at 5 m/s: step {k}");
    let front = ego(&p).pose.pos.x + VehicleParams::default().length / 2.0;
    assert!(front < 12.5, "the wall held the ego: front at {front}");
}
