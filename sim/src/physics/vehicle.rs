//! The single-track (bicycle) tyre model of the ego, as a pure function of the body state.
//!
//! See the module documentation of [`crate::physics`] for the equations.

use glam::Vec2;

/// Standard gravity [m/s²].
pub const GRAVITY: f32 = 9.81;

/// Physical parameters of the ego vehicle. [`Default`] is a Lincoln MKZ-like mid-size sedan
/// (front-wheel drive, 2.0 L turbo, about 7.5 s from 0 to 100 km/h).
///
/// The centre of mass sits at the centre of the vehicle box (which is also the ego pose); the
/// front axle is `cg_to_front` ahead of it and the rear axle `wheelbase − cg_to_front` behind.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleParams {
    /// Box length, bumper to bumper [m].
    pub length: f32,
    /// Box width [m].
    pub width: f32,
    /// Distance between the axles [m].
    pub wheelbase: f32,
    /// Distance from the centre of mass forward to the front axle [m].
    pub cg_to_front: f32,
    /// Mass [kg].
    pub mass: f32,
    /// Yaw moment of inertia about the centre of mass [kg·m²].
    pub yaw_inertia: f32,
    /// Road-wheel angle at full steer command [rad].
    pub max_steer: f32,
    /// Maximum road-wheel angle rate [rad/s]; `f32::INFINITY` applies the command at once.
    pub max_steer_rate: f32,
    /// Cornering stiffness of the front axle (both tyres) [N/rad].
    pub cornering_stiffness_front: f32,
    /// Cornering stiffness of the rear axle (both tyres) [N/rad].
    pub cornering_stiffness_rear: f32,
    /// Maximum drive force at the contact patches, at full throttle and low speed [N].
    pub max_drive_force: f32,
    /// Maximum drive power at the wheels [W]; the drive force is capped at power / speed.
    pub max_power: f32,
    /// Share of the drive force on the front axle [0–1] (1 = front-wheel drive).
    pub drive_front_share: f32,
    /// Total brake force at full brake [N] (before the friction limit).
    pub max_brake_force: f32,
    /// Share of the brake force on the front axle [0–1].
    pub brake_front_share: f32,
    /// Rolling-resistance coefficient [-] (force = coefficient × weight).
    pub rolling_resistance: f32,
    /// Aerodynamic drag area C_d·A [m²] (air density 1.2 kg/m³).
    pub drag_area: f32,
    /// Speed floor used in the slip-angle denominators [m/s]: below it the tyres act as a
    /// velocity constraint (kinematic bicycle) instead of a slip-angle law.
    pub min_slip_speed: f32,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            length: 4.9,
            width: 2.1,
            wheelbase: 2.85,
            cg_to_front: 1.2,
            mass: 1850.0,
            yaw_inertia: 3500.0,
            max_steer: 0.61,
            max_steer_rate: 1.2,
            cornering_stiffness_front: 100_000.0,
            cornering_stiffness_rear: 110_000.0,
            max_drive_force: 7000.0,
            max_power: 180_000.0,
            drive_front_share: 1.0,
            max_brake_force: 15_000.0,
            brake_front_share: 0.6,
            rolling_resistance: 0.012,
            drag_area: 0.7,
            min_slip_speed: 1.5,
        }
    }
}

impl VehicleParams {
    /// Distance from the centre of mass back to the rear axle [m].
    pub fn cg_to_rear(&self) -> f32 {
        self.wheelbase - self.cg_to_front
    }

    /// Replaces non-finite or non-positive values that would break the model by the defaults,
    /// and clamps shares to [0, 1].
    pub(crate) fn sanitized(mut self) -> Self {
        let d = Self::default();
        let pos = |v: f32, dv: f32| if v.is_finite() && v > 0.0 { v } else { dv };
        let nonneg = |v: f32, dv: f32| if v.is_finite() && v >= 0.0 { v } else { dv };
        let share = |v: f32, dv: f32| if v.is_finite() { v.clamp(0.0, 1.0) } else { dv };
        self.length = pos(self.length, d.length);
        self.width = pos(self.width, d.width);
        self.wheelbase = pos(self.wheelbase, d.wheelbase);
        if !(self.cg_to_front.is_finite()
            && self.cg_to_front > 0.0
            && self.cg_to_front < self.wheelbase)
        {
            self.cg_to_front = 0.5 * self.wheelbase;
        }
        self.mass = pos(self.mass, d.mass);
        self.yaw_inertia = pos(self.yaw_inertia, d.yaw_inertia);
        self.max_steer = if self.max_steer.is_finite() {
            self.max_steer.clamp(0.0, 1.4)
        } else {
            d.max_steer
        };
        self.max_steer_rate = if self.max_steer_rate > 0.0 {
            self.max_steer_rate
        } else {
            d.max_steer_rate
        };
        self.cornering_stiffness_front =
            pos(self.cornering_stiffness_front, d.cornering_stiffness_front);
        self.cornering_stiffness_rear =
            pos(self.cornering_stiffness_rear, d.cornering_stiffness_rear);
        self.max_drive_force = nonneg(self.max_drive_force, d.max_drive_force);
        self.max_power = nonneg(self.max_power, d.max_power);
        self.drive_front_share = share(self.drive_front_share, d.drive_front_share);
        self.max_brake_force = nonneg(self.max_brake_force, d.max_brake_force);
        self.brake_front_share = share(self.brake_front_share, d.brake_front_share);
        self.rolling_resistance = nonneg(self.rolling_resistance, d.rolling_resistance);
        self.drag_area = nonneg(self.drag_area, d.drag_area);
        self.min_slip_speed = pos(self.min_slip_speed, d.min_slip_speed);
        self
    }
}

/// Body-frame resultant of the tyre, drive, brake and resistance forces for one substep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct BodyForces {
    /// Force at the centre of mass, body frame (forward, left) [N].
    pub force: Vec2,
    /// Yaw torque [N·m], counter-clockwise positive.
    pub torque: f32,
}

/// Scales `(fx, fy)` into the friction circle of radius `limit`.
fn friction_circle(fx: f32, fy: f32, limit: f32) -> (f32, f32) {
    let n2 = fx * fx + fy * fy;
    if n2 > limit * limit && n2 > 0.0 {
        let s = limit / n2.sqrt();
        (fx * s, fy * s)
    } else {
        (fx, fy)
    }
}

/// The forces for one substep of length `h` [s], from the body-frame velocity `(vx, vy)` [m/s]
/// and yaw rate `r` [rad/s] at the start of the substep, the road-wheel angle `delta` [rad],
/// the (already clamped) throttle and brake in [0, 1] and the friction coefficient `mu`.
///
/// Lateral forces are solved implicitly in `(vy, r)` (backward Euler on the linear tyre law,
/// then clamped to the friction circle); the resistive longitudinal forces (brake, rolling
/// resistance) are Coulomb-like: they never push the car past standstill.
#[allow(clippy::too_many_arguments)]
pub(crate) fn body_forces(
    p: &VehicleParams,
    vx: f32,
    vy: f32,
    r: f32,
    delta: f32,
    throttle: f32,
    brake: f32,
    mu: f32,
    h: f32,
) -> BodyForces {
    let m = p.mass;
    let iz = p.yaw_inertia;
    let a = p.cg_to_front;
    let b = p.cg_to_rear();
    let (sd, cd) = delta.sin_cos();

    // Longitudinal: drive (power-limited), then brake + rolling resistance as an implicit
    // Coulomb force that brings vx to zero at most (holds the car at standstill).
    let drive = throttle * p.max_drive_force.min(p.max_power / vx.max(1.0));
    let drag = 0.5 * 1.2 * p.drag_area * vx * vx.abs();
    let brake_max = brake * p.max_brake_force;
    let rr_max = p.rolling_resistance * m * GRAVITY;
    let resist_max = brake_max + rr_max;
    let resist = (drive - drag + m * vx / h).clamp(-resist_max, resist_max);
    let brake_share = if resist_max > 0.0 {
        brake_max / resist_max
    } else {
        0.0
    };
    let brake_force = resist * brake_share;
    let rr_force = resist - brake_force;
    let fx_front = drive * p.drive_front_share - brake_force * p.brake_front_share;
    let fx_rear = drive * (1.0 - p.drive_front_share) - brake_force * (1.0 - p.brake_front_share);

    // Lateral: linear tyres in slip-velocity form, F = −C · v_lat / max(|v_long|, v_min),
    // solved with backward Euler in (vy, r). At low speed the gains become so stiff that the
    // solution enforces v_lat = 0 on both axles: the kinematic bicycle.
    let v_long_f = vx * cd + (vy + a * r) * sd;
    let kf = p.cornering_stiffness_front / v_long_f.abs().max(p.min_slip_speed);
    let kr = p.cornering_stiffness_rear / vx.abs().max(p.min_slip_speed);
    let kfc = kf * cd * cd;
    // Unknowns vy', r'. Front lateral force: −kf (−vx sδ + cδ vy' + a cδ r').
    let a11 = m + h * (kfc + kr);
    let a12 = h * (a * kfc - b * kr + m * vx);
    let a21 = h * (a * kfc - b * kr);
    let a22 = iz + h * (a * a * kfc + b * b * kr);
    let rhs1 = m * vy + h * (fx_front * sd + kf * cd * vx * sd);
    let rhs2 = iz * r + h * a * (fx_front * sd + kf * cd * vx * sd);
    let det = a11 * a22 - a12 * a21;
    let (vy_n, r_n) = if det.is_finite() && det > 1e-6 * m * iz {
        (
            (rhs1 * a22 - a12 * rhs2) / det,
            (a11 * rhs2 - a21 * rhs1) / det,
        )
    } else {
        (vy, r)
    };
    let fy_front = -kf * (-vx * sd + cd * vy_n + a * cd * r_n);
    let fy_rear = -kr * (vy_n - b * r_n);

    // Friction circles per axle, static load split.
    let fz_front = m * GRAVITY * b / p.wheelbase;
    let fz_rear = m * GRAVITY * a / p.wheelbase;
    let (fx_front, fy_front) = friction_circle(fx_front, fy_front, mu * fz_front);
    let (fx_rear, fy_rear) = friction_circle(fx_rear, fy_rear, mu * fz_rear);

    // Front forces are in the wheel frame: rotate by δ.
    let front = Vec2::new(fx_front * cd - fy_front * sd, fx_front * sd + fy_front * cd);
    let mut fx = front.x + fx_rear - drag - rr_force;
    let fy = front.y + fy_rear;
    let torque = a * front.y - b * fy_rear;

    // No reverse: without contacts, the forces alone never take a car moving forward (or at
    // rest) backwards. Rapier integrates v' = v + h F / m; the body-frame forward speed then
    // also gains vy·r·h from the frame rotation.
    if vx >= 0.0 {
        let vx_next = vx + h * (fx / m + vy * (r + torque / iz * h));
        if vx_next < 0.0 {
            fx -= vx_next * m / h;
        }
    }
    BodyForces {
        force: Vec2::new(fx, fy),
        torque,
    }
}
