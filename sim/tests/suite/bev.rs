//! The BEV on an embedded town: observations come with every step, the ego always sits on the
//! drivable area with its route ahead, and the light channel shows a light on the way.

use std::sync::Arc;

use sim::bev::{channel, value, BevConfig};
use sim::map::town::load_embedded;
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

#[test]
fn downtown_route_observations_show_road_route_and_a_light() {
    let town = load_embedded("downtown").unwrap();
    // Route 11 meets a traffic light 33 m after its start.
    let route = town.plan(11).unwrap();
    let mut sc = Scenario::new(route, Weather::ClearNoon, 20, 10, 1);
    sc.bev = Some(BevConfig::CPU);
    let mut env = Env::new(Arc::new(town.graph.clone()), sc);
    let follower = RouteFollower::default();
    let mut saw_light = false;
    for k in 0..60 {
        let a = follower.drive(&env);
        let r = env.step(a);
        let obs = r.observation.expect("observations asked for");
        assert_eq!(
            obs.bev.at(channel::DRIVABLE, 0.0, 0.0),
            Some(value::ON),
            "step {k}"
        );
        // On the straight start the route runs under the ego; in the turn the follower cuts the
        // corner, so there only ask for the route to be in view.
        if k < 25 {
            assert_eq!(
                obs.bev.at(channel::ROUTE, 1.0, 0.0),
                Some(value::ON),
                "step {k}"
            );
        }
        assert!(
            obs.bev.channel(channel::ROUTE).iter().any(|&v| v != 0),
            "step {k}"
        );
        saw_light |= obs.bev.channel(channel::LIGHTS + 3).iter().any(|&v| v != 0);
        if r.termination.is_some() {
            break;
        }
    }
    assert!(saw_light, "the light 33 m ahead was never drawn");
}
