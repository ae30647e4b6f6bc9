//! Roach's measurement vector: the control as applied, a gear, and the ego-frame velocity.
//!
//! Roach feeds its policy `[throttle, steer, brake, gear / 5, v_x, v_y]`
//! (`bev_and_metrics.md` §1.9), the control being what the vehicle reports back, i.e. the last
//! applied command. Our single-track ego has no gearbox, so [`gear_for_speed`] stands in for
//! CARLA's automatic one: a stateless map from forward speed to a gear 0–5 (0 at a standstill)
//! with thresholds at typical automatic shift speeds. It is a deterministic function of the
//! speed, so it adds no information the velocity lacks, just as in Roach where the gear mostly
//! follows the speed. Velocities use CARLA's frame: `v_x` forward, `v_y` positive to the
//! **right**, matching the action's steering sign (+1 = right).

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::geom::Pose;
use crate::physics::Control;

/// Forward speeds [m/s] at which the stand-in gearbox is in gear 1, 2, …, 5 or above: gear =
/// the number of thresholds at or below |v_x|.
pub const GEAR_UPSHIFT_SPEEDS: [f32; 5] = [0.1, 6.0, 11.0, 16.0, 22.0];

/// The stand-in automatic gearbox: gear 0 (standstill) to 5 for forward speed `v_long` [m/s].
pub fn gear_for_speed(v_long: f32) -> u8 {
    let v = v_long.abs();
    GEAR_UPSHIFT_SPEEDS.iter().filter(|&&t| v >= t).count() as u8
}

/// The measurement vector in named form.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Measurements {
    /// Throttle as applied, [0, 1].
    pub throttle: f32,
    /// Steering as applied, [−1, 1], +1 = full right (the action's convention).
    pub steer: f32,
    /// Brake as applied, [0, 1].
    pub brake: f32,
    /// Gear of the stand-in gearbox, 0–5.
    pub gear: u8,
    /// Ego-frame longitudinal velocity [m/s], positive forward.
    pub v_long: f32,
    /// Ego-frame lateral velocity [m/s], positive to the right.
    pub v_lat: f32,
}

impl Measurements {
    /// The measurements for an ego at `pose` moving with world velocity `velocity` [m/s]
    /// after physics control `control` (whose steer is positive to the *left*, the physics'
    /// convention; it is flipped here).
    pub fn new(control: Control, pose: Pose, velocity: Vec2) -> Self {
        let v_long = velocity.dot(pose.forward());
        let v_lat = -velocity.dot(pose.left());
        Self {
            throttle: control.throttle,
            steer: -control.steer,
            brake: control.brake,
            gear: gear_for_speed(v_long),
            v_long,
            v_lat,
        }
    }

    /// Roach's order: `[throttle, steer, brake, gear / 5, v_x, v_y]`.
    pub fn to_array(&self) -> [f32; 6] {
        [
            self.throttle,
            self.steer,
            self.brake,
            self.gear as f32 / 5.0,
            self.v_long,
            self.v_lat,
        ]
    }
}
