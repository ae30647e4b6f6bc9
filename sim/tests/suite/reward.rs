//! Roach's reward on constructed states in a real town: the red-light and stop-sign ramps,
//! and the reward the environment reports while driving.

use std::sync::Arc;

use sim::geom::Pose;
use sim::map::{load_embedded, LaneGraph, LightState};
use sim::pilot::RouteFollowerPolicy;
use sim::policy::{Policy, PolicyInput};
use sim::reward::{detect_light, detect_stop_sign, Hazards, TerminalReward};
use sim::weather::Weather;
use sim::{Env, Scenario};

const HALF_LENGTH: f32 = 2.4;

fn straight_end(map: &LaneGraph, lane: u32, back: f32) -> bool {
    let c = &map.lane(lane).centre;
    let l = c.length();
    l > back + 4.0 && (c.heading_at(l - back - 4.0) - c.heading_at(l - 0.01)).abs() < 0.01
}

#[test]
fn red_light_seven_and_a_half_metres_ahead_halves_the_desired_speed() {
    let town = load_embedded("downtown").expect("town");
    let map = &town.graph;
    let line = map
        .stop_lines
        .iter()
        .find(|s| straight_end(map, s.lane, 10.0))
        .expect("a stop line at the end of a straight lane");
    let lane = map.lane(line.lane);
    let mid = (line.a + line.b) / 2.0;
    // The centre 7.5 m before the line (Roach's ramp reads the stop line in the ego's frame);
    // the query point 0.8 half-lengths behind it only finds the lane and gates the range.
    let s_c = lane.length() - 7.5 - lane.centre.point_at(lane.length()).distance(mid);
    let pose = lane.centre.pose_at(s_c);
    let route = map
        .plan_between(line.lane, 0.0, line.connectors[0], 1.0)
        .expect("route through the connector");
    let at = |state: LightState| {
        (0..2000)
            .map(|k| k as f32 * 0.5)
            .find(|&t| map.signal_state(line.signal, t) == state)
            .expect("the light shows this state at some time")
    };
    let d = detect_light(map, &route, &pose, HALF_LENGTH, at(LightState::Red)).expect("red");
    assert!((d - 7.5).abs() < 0.05, "distance {d}");
    let v = Hazards {
        light: Some(d),
        ..Default::default()
    }
    .desired_speed(sim::reward::V_MAX);
    assert!((v - 3.0).abs() < 0.06, "v_des {v}");
    assert_eq!(
        detect_light(map, &route, &pose, HALF_LENGTH, at(LightState::Green)),
        None
    );
    // Facing the other way: not the ego's line.
    let back = Pose::new(pose.pos, pose.yaw + std::f32::consts::PI);
    assert_eq!(
        detect_light(map, &route, &back, HALF_LENGTH, at(LightState::Red)),
        None
    );
    // The range is gated at the query point: with the centre 17 m before the line the query
    // point is 18.9 m from it, beyond Roach's 18 m, so no hazard.
    let far = lane.centre.pose_at(s_c - 9.5);
    if s_c > 9.5 {
        assert_eq!(
            detect_light(map, &route, &far, HALF_LENGTH, at(LightState::Red)),
            None
        );
    }
}

#[test]
fn targeted_stop_sign_ramps_until_completed() {
    let town = load_embedded("hamlet").expect("town");
    let map = &town.graph;
    let (id, sign) = map
        .stop_signs
        .iter()
        .enumerate()
        .find(|(_, s)| straight_end(map, s.lane, 10.0))
        .expect("a stop sign at the end of a straight lane");
    let lane = map.lane(sign.lane);
    let s0 = lane.length() - 10.0;
    let succ = lane.successors[0];
    let route = map
        .plan_between(sign.lane, s0, succ, 1.0)
        .expect("route over the sign");
    let pose = lane.centre.pose_at(s0);
    let centre = (sign.zone[0] + sign.zone[1] + sign.zone[2] + sign.zone[3]) / 4.0;
    let d = detect_stop_sign(map, &route, 0, &pose, None).expect("targeted");
    assert!((d - centre.distance(pose.pos)).abs() < 1e-4);
    let v = Hazards {
        stop_sign: Some(d),
        ..Default::default()
    }
    .desired_speed(sim::reward::V_MAX);
    assert!((v - 6.0 * (d - 5.0) / 5.0).abs() < 1e-4 && v < 6.0, "{v}");
    // A higher v_max scales the whole ramp.
    let v8 = Hazards {
        stop_sign: Some(d),
        ..Default::default()
    }
    .desired_speed(8.0);
    assert!((v8 - v * 8.0 / 6.0).abs() < 1e-4, "{v8}");
    // Once the ego has stopped there, the sign no longer counts.
    assert_eq!(
        detect_stop_sign(map, &route, 0, &pose, Some(id as u32)),
        None
    );
}

#[test]
fn env_reports_the_reward_term_by_term() {
    let town = load_embedded("hamlet").expect("town");
    let graph = Arc::new(town.graph.clone());
    let route = town.plan(0).expect("route");
    for terminal in [TerminalReward::Roach, TerminalReward::None] {
        let mut sc = Scenario::new(route.clone(), Weather::ClearNoon, 0, 0, 7);
        sc.terminal_reward = terminal;
        sc.max_steps = Some(300);
        let mut env = Env::new(graph.clone(), sc);
        let mut policy = RouteFollowerPolicy::default();
        policy.reset(7);
        let (mut ret, mut steps) = (0.0f64, 0u32);
        // Standing still at the start: v = 0 against v_des = 6 gives r_speed = 0.
        let r = env.step(sim::Action::new(0.0, 0.0));
        assert!(r.reward.speed.abs() < 1e-3, "{:?}", r.reward);
        assert!(r.reward.position > -0.05 && r.reward.rotation > -0.05);
        loop {
            let a = policy.act(&PolicyInput::new(&env));
            let r = env.step(a);
            let w = r.reward;
            let sum = w.speed + w.position + w.rotation + w.action + w.terminal;
            assert!((w.total - sum).abs() < 1e-5);
            assert!(w.total.is_finite() && w.total <= 1.0 + 1e-6);
            if r.termination.is_none() || terminal == TerminalReward::None {
                assert_eq!(w.terminal, 0.0);
            }
            ret += w.total as f64;
            steps += 1;
            if r.termination.is_some() {
                break;
            }
        }
        // The follower cruises at 8 m/s, above v_des = 6: about 1 − 2/6 per step on the line.
        let norm = ret / steps as f64;
        assert!(norm > 0.3 && norm < 0.9, "normalised reward {norm}");
    }
}
