//! A minimal route follower: pure pursuit on the route polyline and a proportional speed
//! controller. It ignores traffic, lights and signs; it exists to drive the ego through
//! performance runs, pictures and tests before (and besides) the scripted expert.

use crate::env::{Action, EgoState, Env};
use crate::geom::wrap_angle;
use crate::map::Route;
use crate::policy::{Policy, PolicyInput};

/// Pure-pursuit follower with a fixed cruise speed.
#[derive(Clone, Copy, Debug)]
pub struct RouteFollower {
    /// Cruise speed [m/s].
    pub speed: f32,
    /// Look-ahead distance at standstill [m].
    pub lookahead_base: f32,
    /// Extra look-ahead per m/s of speed [s].
    pub lookahead_gain: f32,
    /// Wheelbase used by the geometry [m].
    pub wheelbase: f32,
    /// Maximum road-wheel angle [rad] that steer = 1 means.
    pub max_steer: f32,
}

impl Default for RouteFollower {
    fn default() -> Self {
        Self {
            speed: 8.0,
            lookahead_base: 4.0,
            lookahead_gain: 0.6,
            wheelbase: 2.85,
            max_steer: 0.61,
        }
    }
}

impl RouteFollower {
    /// The action that follows `route` from `ego`, `route_index` being the furthest passed
    /// waypoint (the route monitor's).
    pub fn act(&self, route: &Route, route_index: usize, ego: &EgoState) -> Action {
        let pts = route.line.points();
        let look = self.lookahead_base + self.lookahead_gain * ego.speed;
        let mut target = pts[pts.len() - 1];
        for p in &pts[route_index.min(pts.len() - 1)..] {
            if p.distance(ego.pose.pos) >= look {
                target = *p;
                break;
            }
        }
        let local = ego.pose.to_local(target);
        let alpha = local.y.atan2(local.x);
        let dist = local.length().max(0.1);
        let delta = (2.0 * self.wheelbase * alpha.sin() / dist).atan();
        // Positive delta turns left; actions steer right for positive values.
        let steer = (-delta / self.max_steer).clamp(-1.0, 1.0);
        let heading_err = wrap_angle(alpha).abs();
        let v_target = if heading_err > 0.8 {
            self.speed * 0.4
        } else {
            self.speed
        };
        let accel = (0.5 * (v_target - ego.speed)).clamp(-1.0, 1.0);
        Action::new(steer, accel)
    }

    /// The action for `env`'s current state: [`RouteFollower::act`] on its route, its route
    /// monitor's index and its ego.
    pub fn drive(&self, env: &Env) -> Action {
        self.act(
            &env.scenario().route,
            env.monitor().route_index(),
            &env.ego_state(),
        )
    }
}

/// The route follower as a [`Policy`] (registered as `follower`): it reads the route, the
/// monitor's route index and the ego state from the privileged input. It has no randomness,
/// so `reset` does nothing. It stands in for the scripted expert in harness tests.
#[derive(Clone, Copy, Debug, Default)]
pub struct RouteFollowerPolicy {
    /// The follower's parameters.
    pub follower: RouteFollower,
}

impl Policy for RouteFollowerPolicy {
    fn name(&self) -> &str {
        "follower"
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, input: &PolicyInput<'_>) -> Action {
        self.follower.drive(input.privileged())
    }
}
