//! The scripted expert: a rule-based planner with privileged state, whose demonstrations are
//! the training data of every agent.
//!
//! Each step the expert reads the whole world through [`PolicyInput::privileged`] and
//! computes one action in four stages.
//!
//! 1. **Localisation.** The ego centre is projected on the route polyline inside a window of
//!    waypoints around a cursor that only moves along the route (see [`plan`]), giving its arc
//!    position `s`.
//! 2. **Lateral control: pure pursuit** from the rear axle (where the kinematic bicycle has no
//!    side slip) towards the route point `L = base + gain · v` ahead, `δ = atan(2 W sin α / d)`
//!    with `W` the wheelbase, `α` the bearing of the target and `d` its distance. The route
//!    polyline already blends lane changes over 12 m, so following it changes lanes; the
//!    look-ahead grows with speed, which keeps the loop stable against the steering rate limit.
//!    On a curve of radius `R` the box swept by a car whose rear axle follows the path spans
//!    `[−w/2, w/2 + r²/(2R)]` around it (`r` the distance from the rear axle to the front
//!    bumper), so the tracked path is shifted inwards by `r² κ / 4`: without it, the front
//!    outer corner leaves a 3.5 m lane in tight junction turns.
//! 3. **Target speed.** Over a horizon ahead, every waypoint caps the speed at the lane's limit
//!    and at `sqrt(a_lat / κ)` (κ the route curvature, `a_lat` capped by a share of the
//!    weather's friction); a cap `d` metres ahead allows `sqrt(v_cap² + 2 b d)` now, with `b`
//!    a comfortable planning deceleration. The least of these is the expert's own target.
//!    **The reward's desired speed caps it**: [`crate::reward::Hazards::desired_speed`] — the
//!    scenario's v_max (Roach's 6 m/s by default) and the same vehicle, walker, light and
//!    stop-sign ramps the reward reads — so the demonstrator drives at the speed its reward
//!    asks for, as Roach's expert (trained on that reward) does, and every reward-driven
//!    learner is not pulled away from it by the speed term. Three exceptions keep it a
//!    driver that finishes its routes, each documented at `reward_speed_cap`: the light ramp
//!    only where the expert's own light logic stops, a creep speed ([`RAMP_CREEP`]) into a
//!    stop-sign zone (the ramp reaches 0 before the zone), and a creep past a vehicle or
//!    walker ramp that alone has held it still for the yield patience. The cap enters the
//!    speed law only; the IDM terms keep the own target as their free speed.
//!
//!    Driving slower than the traffic needs two things the faster expert did without: a
//!    *merge check* (a faster vehicle from behind whose lane the route enters — a lane change,
//!    a merge — makes the ego wait before entering unless it is [`MERGE_MARGIN_S`] ahead of
//!    it), and a wider look at walkers heading for a crossing's mouth (they may step onto it
//!    when the ego, at walking-like speed, arrives).
//! 4. **Longitudinal control.** Hazards become obstacles `(gap, speed)` ahead of the front
//!    bumper and each gives an IDM acceleration; the command is the least of those and of a
//!    proportional speed law towards the target. The acceleration is rate limited (jerk) when
//!    it rises and when it falls gently; a hard brake applies at once. It is then mapped to
//!    throttle or brake through the vehicle's own force model (drive force and power limits,
//!    brake force, rolling resistance, drag), so the command means the same at every speed.
//!
//! **How hazards are found.**
//! - *Vehicles*: any vehicle with a box corner (or its centre) within `half width + margin`
//!   of the route polyline ahead, within a speed-dependent look-ahead: the swept corridor. This
//!   covers leaders on the route lanes, vehicles inside junctions, merging and crossing
//!   vehicles alike. Its speed along the route is its speed times the cosine of the heading
//!   difference (not below zero).
//! - *Walkers*: the walker's position now and predicted along its heading for the next few
//!   seconds; if any of them falls in a wider corridor, the walker is a standing obstacle there.
//!   A walker on a crossing of the route that is near the route or walking towards it makes
//!   the ego stop *before* the crossing: walkers do not avoid cars, and one stopped on a
//!   crossing gets walked into.
//! - *Lights*: the stop line of each junction entry on the route (the end of the approach
//!   lane) is a standing obstacle while the route's connector shows red, or yellow when the
//!   ego can still stop at a comfortable deceleration. Past the line with the nose (pushed
//!   there, or rolled), a red still holds the ego while it can stop before LB1's tail segment
//!   reaches the line, which is what the leaderboard scores as a run.
//! - *Stop signs*: an obstacle just past the line (so the ego's centre stops inside the sign's
//!   4 m zone) until the ego has stood still (below 0.05 m/s) inside the zone; then it goes.
//! - *Junction yielding*: before entering a run of connectors, the ego checks every connector
//!   that conflicts with one of them (crossing or merging, as the map derives). It waits at
//!   the entry while a vehicle is on such a connector and has not yet cleared the crossing
//!   point, or holds a reservation to enter it (background vehicles reserve before they go),
//!   and — when its own connector yields and the other has priority and is not held by its
//!   light — while a vehicle is moving towards that connector within a few seconds of it. It
//!   also waits when the exit is blocked: a slow vehicle in its corridor just past the
//!   junction, so it never stops inside a junction. A yield that has held the ego still for
//!   [`ExpertConfig::yield_patience_s`] ignores standing "approaching" vehicles, so a stalemate
//!   with traffic that waits for the ego resolves.
//!
//! **Noise.** With [`ExpertConfig::noise`] set, [`Policy::act`] returns the *executed*
//! (perturbed) action while [`Expert::label`] gives the clean one of the same step; see
//! [`noise`]. Everything random comes from the expert's stream of [`Policy::reset`]'s seed.

mod noise;
mod plan;

pub use noise::NoiseConfig;

/// The expert's command while it stands still and waits: a light brake that holds the car.
pub const HOLD_BRAKE: f32 = -0.3;

/// How far ahead in time a vehicle closing on the route from behind is checked [s].
pub const MERGE_HORIZON_S: f32 = 4.0;
/// The ego enters a faster vehicle's lane only this many seconds ahead of it [s].
pub const MERGE_MARGIN_S: f32 = 2.5;

/// The speed the expert keeps where a reward ramp would stop it short of where it must be
/// (a stop-sign zone) or for ever (a vehicle that waits for it) [m/s].
pub const RAMP_CREEP: f32 = 1.0;

use std::collections::BTreeMap;

use glam::Vec2;
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Env, DT};
use crate::geom::{box_corners, point_in_polygon, wrap_angle, Pose};
use crate::map::{LaneGraph, LaneId, StopSignId};
use crate::physics::GRAVITY;
use crate::policy::{Policy, PolicyInput};
use crate::rng::{stream, Purpose};
use crate::walkers::WalkerMode;
use noise::Noise;
use plan::{first_crossing_on, route_key, Entry, RoutePlan};

/// The id of the expert's stream among [`Purpose::External`] streams.
pub const EXPERT_STREAM_ID: u64 = 0xE4_9E27;

/// The expert's tuning. Units in brackets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertConfig {
    /// Pure-pursuit look-ahead at standstill [m].
    pub lookahead_base: f32,
    /// Extra look-ahead per m/s of speed [s].
    pub lookahead_gain: f32,
    /// Longest look-ahead [m].
    pub lookahead_max: f32,
    /// Share of the inward shift that centres the swept band of the box on the route in a
    /// curve (1: fully centred; 0: the rear axle tracks the route) [-].
    pub curve_shift: f32,
    /// The same share for right turns, where the kerb is on the inside and pure pursuit
    /// already cuts the corner [-].
    pub right_turn_shift: f32,
    /// Largest shift [m].
    pub curve_shift_max: f32,
    /// Share of the speed limit the expert targets [-].
    pub speed_factor: f32,
    /// Lateral acceleration cap in curves on a dry road [m/s²].
    pub lateral_accel: f32,
    /// The lateral cap never exceeds this share of the friction limit μ·g [-].
    pub lateral_friction_share: f32,
    /// Deceleration used to slow ahead of curves and lower limits [m/s²].
    pub plan_decel: f32,
    /// Gain of the speed law towards the target speed [1/s].
    pub speed_gain: f32,
    /// IDM maximum acceleration [m/s²].
    pub max_accel: f32,
    /// IDM comfortable deceleration [m/s²].
    pub comfort_decel: f32,
    /// Hardest deceleration asked for [m/s²] (the tyres may give less on a wet road).
    pub max_decel: f32,
    /// IDM time gap to a vehicle ahead [s].
    pub time_gap: f32,
    /// IDM standstill gap to a vehicle ahead [m].
    pub min_gap: f32,
    /// IDM standstill gap to a stop point (line, walker) [m].
    pub stop_gap: f32,
    /// IDM time gap to a stop point [s].
    pub stop_time_gap: f32,
    /// How far before a stop line the front should stop, beyond `stop_gap` [m].
    pub line_margin: f32,
    /// Rate at which the commanded acceleration may rise [m/s³].
    pub jerk: f32,
    /// Lateral margin of the vehicle corridor beyond the ego's half width [m].
    pub corridor_margin: f32,
    /// Lateral margin of the walker corridor beyond the ego's half width [m].
    pub walker_margin: f32,
    /// How far ahead a walker's path is predicted [s].
    pub walker_horizon_s: f32,
    /// A walker on a crossing of the route, walking towards the route and closer than this
    /// to it, makes the ego stop before the crossing [m].
    pub crossing_watch: f32,
    /// A walker on another path heading for a crossing of the route, closer than this to the
    /// crossing's edge (beyond half its width and the ego's half width and margin), may step
    /// onto it and makes the ego stop before the crossing too [m].
    pub crossing_mouth: f32,
    /// Hazard look-ahead at standstill [m].
    pub hazard_range: f32,
    /// Extra hazard look-ahead per m/s of speed [s].
    pub hazard_time: f32,
    /// Deceleration under which the expert stops for a yellow light [m/s²].
    pub yellow_decel: f32,
    /// Time to a conflicting priority connector under which an approaching vehicle is yielded
    /// to [s].
    pub yield_horizon_s: f32,
    /// Seconds standing at a yield after which standing "approaching" vehicles are ignored.
    pub yield_patience_s: f32,
    /// Noise injection for data collection (`None`: clean driving).
    pub noise: Option<NoiseConfig>,
    /// Hazards (vehicles, walkers, lights, stop signs, junction yields) whose gap ahead of
    /// the front bumper exceeds this are ignored [m], and so are the speed caps of curves and
    /// limits farther ahead (`None`: the expert's own horizons, up to ~80 m). Set it to what
    /// the BEV shows ahead so that a policy imitating the expert sees every cause of its
    /// braking.
    pub perception_range: Option<f32>,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            lookahead_base: 3.0,
            lookahead_gain: 0.35,
            lookahead_max: 12.0,
            curve_shift: 1.0,
            curve_shift_max: 0.45,
            right_turn_shift: 0.5,
            speed_factor: 1.0,
            lateral_accel: 2.8,
            lateral_friction_share: 0.45,
            plan_decel: 2.0,
            speed_gain: 1.5,
            max_accel: 2.0,
            comfort_decel: 3.0,
            max_decel: 8.0,
            time_gap: 1.2,
            min_gap: 3.0,
            stop_gap: 0.5,
            stop_time_gap: 0.4,
            line_margin: 0.5,
            jerk: 4.0,
            corridor_margin: 0.45,
            walker_margin: 1.2,
            walker_horizon_s: 4.0,
            crossing_watch: 8.0,
            crossing_mouth: 2.0,
            hazard_range: 25.0,
            hazard_time: 3.0,
            yellow_decel: 3.5,
            yield_horizon_s: 4.5,
            yield_patience_s: 12.0,
            noise: None,
            perception_range: None,
        }
    }
}

/// Why the expert is holding back (the nearest binding hazard of the last step).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hazard {
    /// A vehicle in the corridor, by id.
    Vehicle(u32),
    /// A walker in or entering the corridor, by id.
    Walker(u32),
    /// A red or yellow light.
    Light,
    /// A stop sign not yet stopped at.
    StopSign,
    /// Yielding at a junction to vehicle `id`.
    Yield(u32),
    /// The junction's exit is blocked.
    ExitBlocked,
}

/// What the expert did in one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertStep {
    /// The action returned by `act` and executed.
    pub executed: Action,
    /// The clean (noise-free) action: the label for learning.
    pub label: Action,
    /// Whether noise changed the action.
    pub perturbed: bool,
    /// The target speed [m/s].
    pub target_speed: f32,
    /// The binding hazard, if an obstacle limited the acceleration.
    pub hazard: Option<Hazard>,
    /// Signed distance of the ego centre from the route, positive to the left [m].
    pub cross_track: f32,
}

/// An obstacle ahead of the front bumper.
#[derive(Clone, Copy, Debug)]
struct Obstacle {
    gap: f32,
    speed: f32,
    s0: f32,
    time_gap: f32,
    hazard: Hazard,
}

/// How far before the stop line the tail's tested segment stops when the nose is already
/// over it at red [m].
const TAIL_STOP_MARGIN: f32 = 0.3;

/// Per-episode state.
#[derive(Clone, Debug, Default)]
struct Episode {
    cursor: usize,
    accel: f32,
    signs_done: Vec<StopSignId>,
    yield_wait: f32,
    /// Seconds stood still with only the reward's vehicle or walker ramp holding the ego.
    ramp_wait: f32,
}

/// The scripted expert. Implements [`Policy`]: `act` returns the executed action;
/// [`Expert::label`] and [`Expert::last_step`] give the clean label and diagnostics of the
/// same step.
pub struct Expert {
    cfg: ExpertConfig,
    seed: u64,
    rng: ChaCha8Rng,
    noise: Option<Noise>,
    plan: Option<RoutePlan>,
    crossings: BTreeMap<(LaneId, LaneId), f32>,
    ep: Episode,
    last: Option<ExpertStep>,
}

impl Default for Expert {
    fn default() -> Self {
        Self::new(ExpertConfig::default())
    }
}

impl Expert {
    /// An expert with `cfg`, reset with seed 0.
    pub fn new(cfg: ExpertConfig) -> Self {
        let mut e = Self {
            cfg,
            seed: 0,
            rng: stream(0, Purpose::External, EXPERT_STREAM_ID),
            noise: None,
            plan: None,
            crossings: BTreeMap::new(),
            ep: Episode::default(),
            last: None,
        };
        e.reset(0);
        e
    }

    /// The configuration.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    /// The seed of the last reset.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The clean (noise-free) action of the last `act`: the label to learn from. Equal to the
    /// executed action when noise is off. `None` before the first `act`.
    pub fn label(&self) -> Option<Action> {
        self.last.map(|s| s.label)
    }

    /// Everything about the last `act`: executed and clean actions, target speed, hazard.
    pub fn last_step(&self) -> Option<ExpertStep> {
        self.last
    }

    /// Whether this episode draws noise windows (decided at reset).
    pub fn noisy_episode(&self) -> bool {
        self.noise.as_ref().is_some_and(|n| n.active())
    }

    /// The clean action for the current state of `env`, with its target speed and hazard.
    fn plan_step(&mut self, env: &Env) -> (Action, f32, Option<Hazard>, f32) {
        let sc = env.scenario();
        let map = env.map();
        let key = route_key(&sc.route);
        if self.plan.as_ref().is_none_or(|p| p.key != key) {
            self.plan = Some(RoutePlan::new(map, &sc.route));
            self.crossings.clear();
            self.ep = Episode::default();
        } else if env.steps() == 0 {
            self.ep = Episode::default();
        }
        let plan = self.plan.take().expect("plan was just built");
        let out = self.drive(env, map, &plan);
        self.plan = Some(plan);
        out
    }

    fn drive(
        &mut self,
        env: &Env,
        map: &LaneGraph,
        plan: &RoutePlan,
    ) -> (Action, f32, Option<Hazard>, f32) {
        let cfg = self.cfg;
        let sc = env.scenario();
        let vp = sc.vehicle;
        let ego = env.ego_state();
        let pose = ego.pose;
        let v = ego.velocity.dot(pose.forward()).max(0.0);
        let (hl, hw) = (vp.length / 2.0, vp.width / 2.0);
        let mu = sc.weather.effects().friction;

        // 1. Localisation.
        let cur = self.ep.cursor;
        let (s_c, dist, seg) = plan.project(pose.pos, cur.saturating_sub(5), cur + 40);
        let route_left = {
            let h = plan.heading_at(s_c);
            Vec2::new(-h.sin(), h.cos())
        };
        let cross_track = dist * (pose.pos - plan.point_at(s_c)).dot(route_left).signum();
        self.ep.cursor = seg;
        let s_front = s_c + hl;

        // 2. Pure pursuit from the rear axle.
        let rear_off = vp.wheelbase - vp.cg_to_front;
        let rear = Pose::new(pose.pos - pose.forward() * rear_off, pose.yaw);
        let look = (cfg.lookahead_base + cfg.lookahead_gain * v).min(cfg.lookahead_max);
        let s_target = s_c - rear_off + look;
        let target = if s_target <= plan.length() {
            // In a curve the rear axle runs inside the box's swept band: shift the tracked
            // path inwards so the band is centred on the route. Traffic drives on the right:
            // a right turn's kerb is on the inside, so it gets a smaller share.
            let h = plan.heading_at(s_target);
            let left = Vec2::new(-h.sin(), h.cos());
            let reach = rear_off + hl;
            let k = plan.kappa_at(s_target);
            let gain = if k >= 0.0 {
                cfg.curve_shift
            } else {
                cfg.right_turn_shift
            };
            let shift =
                (gain * reach * reach / 4.0 * k).clamp(-cfg.curve_shift_max, cfg.curve_shift_max);
            plan.point_at(s_target) + left * shift
        } else {
            let h = plan.heading_at(plan.length());
            plan.point_at(plan.length()) + Vec2::new(h.cos(), h.sin()) * (s_target - plan.length())
        };
        let local = rear.to_local(target);
        let alpha = local.y.atan2(local.x);
        let d = local.length().max(1.0);
        let delta = (2.0 * vp.wheelbase * alpha.sin() / d).atan();
        let steer = (-delta / vp.max_steer).clamp(-1.0, 1.0);

        // 3. Target speed.
        let a_lat = cfg
            .lateral_accel
            .min(cfg.lateral_friction_share * mu * GRAVITY);
        let b_plan = cfg.plan_decel.min(0.35 * mu * GRAVITY);
        let mut horizon = v * v / (2.0 * b_plan) + 30.0;
        if let Some(range) = cfg.perception_range {
            // Curves beyond what the planner sees do not slow it down either.
            horizon = horizon.min(range + hl);
        }
        let i0 = plan.index_at(s_c);
        let mut v_target = f32::INFINITY;
        // The deceleration that reaches every cap ahead in time (feed-forward of the profile).
        let mut a_profile = f32::INFINITY;
        for i in i0..plan.pts.len() {
            let ahead = plan.cum[i] - s_c;
            if ahead > horizon {
                break;
            }
            let cap =
                (plan.limit[i] * cfg.speed_factor).min((a_lat / plan.kappa[i].max(1e-4)).sqrt());
            let allow = (cap * cap + 2.0 * b_plan * ahead.max(0.0)).sqrt();
            v_target = v_target.min(allow);
            if cap < v {
                let d = (ahead - hl).max(0.5);
                a_profile = a_profile.min((cap * cap - v * v) / (2.0 * d));
            }
        }
        let v_target = v_target.max(0.0);

        // 4. Hazards.
        let look_h = (cfg.hazard_range + cfg.hazard_time * v).min(90.0);
        let i1 = plan.index_at(s_c + look_h) + 1;
        let mut obstacles: Vec<Obstacle> = Vec::new();
        let veh_obs =
            self.vehicle_obstacles(env, map, plan, pose, v, s_c, s_front, hw, look_h, i0, i1);
        obstacles.extend(veh_obs.iter().copied());
        self.walker_obstacles(
            env,
            plan,
            pose,
            s_c,
            s_front,
            hw,
            look_h,
            i0,
            i1,
            &mut obstacles,
        );
        self.junction_obstacles(
            env,
            map,
            plan,
            pose,
            v,
            s_c,
            s_front,
            hl,
            &veh_obs,
            &mut obstacles,
        );

        if let Some(range) = cfg.perception_range {
            obstacles.retain(|o| o.gap <= range);
        }

        // 4b. The reward's desired speed caps the target (one definition: see the module docs).
        // The IDM terms keep the expert's own free speed: a ramp's cap enters through the speed
        // law (at most the comfortable deceleration), not as an IDM emergency brake.
        let v_goal = v_target.min(self.reward_speed_cap(env, v, &obstacles));

        // 5. Longitudinal control.
        let mut a_des = (cfg.speed_gain * (v_goal - v))
            .min(a_profile)
            .clamp(-cfg.comfort_decel, cfg.max_accel);
        let mut hazard = None;
        let v0 = v_target.max(0.5);
        for o in &obstacles {
            let a = if o.gap <= 0.05 {
                -cfg.max_decel
            } else {
                let free = 1.0 - (v / v0).powi(4);
                let s_star = o.s0
                    + (v * o.time_gap
                        + v * (v - o.speed) / (2.0 * (cfg.max_accel * cfg.comfort_decel).sqrt()))
                    .max(0.0);
                cfg.max_accel * (free - (s_star / o.gap).powi(2))
            };
            if a < a_des {
                a_des = a;
                hazard = Some(o.hazard);
            }
        }
        let a_des = a_des.max(-cfg.max_decel);
        // Near standstill the ramp starts from the holding brake (at most −0.5 m/s²) while the
        // expert waits, but from 0 once it wants to go: ramping up from the brake halves the
        // first command after a light turns green (0.07 instead of 0.14 of throttle), a
        // hesitation only the expert's internal state explains, which a cloned policy learns
        // as "stay put".
        let prev = if v < 0.2 && a_des > 0.0 {
            self.ep.accel.max(0.0)
        } else if v < 0.2 {
            self.ep.accel.max(-0.5)
        } else {
            self.ep.accel
        };
        let a_cmd = if a_des >= prev {
            a_des.min(prev + cfg.jerk * DT)
        } else if a_des < -cfg.comfort_decel {
            a_des
        } else {
            a_des.max(prev - 2.0 * cfg.jerk * DT)
        };
        self.ep.accel = a_cmd;

        if matches!(hazard, Some(Hazard::Yield(_))) && v < 0.1 {
            self.ep.yield_wait += DT;
        } else if !matches!(hazard, Some(Hazard::Yield(_))) {
            self.ep.yield_wait = 0.0;
        }

        let accel = if v < 0.05 && a_cmd <= 0.0 {
            HOLD_BRAKE
        } else {
            let roll = vp.rolling_resistance * GRAVITY;
            let drag = 0.5 * 1.2 * vp.drag_area * v * v / vp.mass;
            let need = a_cmd + roll + drag;
            if need >= 0.0 {
                let f_max = vp.max_drive_force.min(vp.max_power / v.max(1.0));
                need * vp.mass / f_max.max(1.0)
            } else {
                need * vp.mass / vp.max_brake_force.max(1.0)
            }
        };
        (
            Action::new(steer, accel.clamp(-1.0, 1.0)),
            v_goal,
            hazard,
            cross_track,
        )
    }

    /// The reward's desired speed ([`crate::reward::Hazards::desired_speed`]) as a cap on the
    /// expert's target, with three exceptions that keep the expert a driver who finishes its
    /// routes (see the module docs): the light ramp applies only where the expert's own light
    /// logic stops (a yellow it can no longer stop for is driven through, not braked into);
    /// the stop-sign ramp is floored at [`RAMP_CREEP`] until the ego's centre is in the zone
    /// (the ramp reaches 0 five metres before the zone centre, where the stop would not count);
    /// and the vehicle and walker ramps are floored at [`RAMP_CREEP`] once they alone have held
    /// the ego still for [`ExpertConfig::yield_patience_s`] (a vehicle that waits for the ego
    /// at a junction would hold it for ever). The expert's obstacles still keep it safe.
    fn reward_speed_cap(&mut self, env: &Env, v: f32, obstacles: &[Obstacle]) -> f32 {
        let v_max = env.scenario().max_speed;
        let hz = crate::reward::detect_hazards(env);
        let own_light_stop = obstacles.iter().any(|o| o.hazard == Hazard::Light);
        let only = |h: crate::reward::Hazards| h.desired_speed(v_max);
        let light = if own_light_stop {
            only(crate::reward::Hazards {
                light: hz.light,
                ..Default::default()
            })
        } else {
            v_max
        };
        let stop = only(crate::reward::Hazards {
            stop_sign: hz.stop_sign,
            ..Default::default()
        })
        .max(if hz.stop_sign.is_some() {
            RAMP_CREEP
        } else {
            0.0
        });
        let agents = only(crate::reward::Hazards {
            vehicle: hz.vehicle,
            walker: hz.walker,
            ..Default::default()
        });
        let held_by_obstacle = obstacles.iter().any(|o| o.gap < 1.0);
        if agents < 0.1 && v < 0.1 && !held_by_obstacle {
            self.ep.ramp_wait += DT;
        } else if agents >= 0.1 || v >= 0.1 {
            self.ep.ramp_wait = 0.0;
        }
        let agents = if self.ep.ramp_wait >= self.cfg.yield_patience_s {
            agents.max(RAMP_CREEP)
        } else {
            agents
        };
        v_max.min(light).min(stop).min(agents)
    }

    /// Vehicles whose box reaches into the corridor along the route ahead.
    #[allow(clippy::too_many_arguments)]
    fn vehicle_obstacles(
        &self,
        env: &Env,
        map: &LaneGraph,
        plan: &RoutePlan,
        pose: Pose,
        v: f32,
        s_c: f32,
        s_front: f32,
        hw: f32,
        look: f32,
        i0: usize,
        i1: usize,
    ) -> Vec<Obstacle> {
        let cfg = &self.cfg;
        let mut out = Vec::new();
        for veh in &env.traffic().vehicles {
            let vpose = veh.pose(map);
            if vpose.pos.distance(pose.pos) > (look + 6.0).max(veh.speed * MERGE_HORIZON_S + 10.0) {
                continue;
            }
            let corners = box_corners(&vpose, veh.half_length, veh.half_width);
            let mut best = f32::INFINITY;
            for p in corners.iter().chain(std::iter::once(&vpose.pos)) {
                let (s, d, _) = plan.project(*p, i0.saturating_sub(2), i1);
                if d < hw + cfg.corridor_margin && s > s_c + 0.5 && s < best {
                    best = s;
                }
            }
            if best.is_finite() {
                let along = veh.speed * wrap_angle(vpose.yaw - plan.heading_at(best)).cos();
                out.push(Obstacle {
                    gap: best - s_front,
                    speed: along.max(0.0),
                    s0: cfg.min_gap,
                    time_gap: cfg.time_gap,
                    hazard: Hazard::Vehicle(veh.id),
                });
            } else if let Some(gap) =
                self.merge_gap(plan, pose, v, s_c, s_front, hw, i0, i1, veh, vpose)
            {
                out.push(Obstacle {
                    gap,
                    speed: 0.0,
                    s0: cfg.stop_gap,
                    time_gap: cfg.stop_time_gap,
                    hazard: Hazard::Vehicle(veh.id),
                });
            }
        }
        out
    }

    /// A faster vehicle from behind or beside whose lane the route is about to enter (a lane
    /// change, a merge): the gap to the first route point in its path, where the ego waits,
    /// when the two would meet there within [`MERGE_HORIZON_S`]. At the reward's 6 m/s the
    /// ego is often slower than the traffic it merges into, and a vehicle closing from behind
    /// cannot be held off once the ego is in its lane. `None` once the ego's centre is in that
    /// path already (committed), or without a conflict.
    #[allow(clippy::too_many_arguments)]
    fn merge_gap(
        &self,
        plan: &RoutePlan,
        pose: Pose,
        v_ego: f32,
        s_c: f32,
        s_front: f32,
        hw: f32,
        i0: usize,
        i1: usize,
        veh: &crate::traffic::Vehicle,
        vpose: Pose,
    ) -> Option<f32> {
        let fwd = vpose.forward();
        let rel = pose.pos - vpose.pos;
        // Behind or beside the ego (ahead is the corridor's business) and faster than it.
        if rel.dot(fwd) < -veh.half_length || veh.speed < v_ego + 1.0 {
            return None;
        }
        let band = veh.half_width + hw + self.cfg.corridor_margin;
        let lateral = |p: Vec2| fwd.perp_dot(p - vpose.pos).abs();
        if lateral(pose.pos) < band - self.cfg.corridor_margin {
            return None;
        }
        // The first route point ahead in the vehicle's path, within the horizon's reach.
        let reach = veh.speed * MERGE_HORIZON_S;
        let entry = (i0..=i1.min(plan.pts.len() - 1)).find(|&i| {
            let p = plan.pts[i];
            let ahead = (p - vpose.pos).dot(fwd);
            plan.cum[i] > s_c && ahead > 0.0 && ahead < reach && lateral(p) < band
        })?;
        let s_entry = plan.cum[entry];
        // Merging into its lane, not crossing it (junction crossings are the yield logic's).
        if wrap_angle(vpose.yaw - plan.heading_at(s_entry)).abs() > 1.0 {
            return None;
        }
        // The vehicle's time to the entry against the ego's (at its speed, at least 1 m/s).
        let t_vehicle = (plan.pts[entry] - vpose.pos).dot(fwd) / veh.speed.max(0.1);
        let t_ego = (s_entry - s_c) / v_ego.max(1.0);
        // The ego needs to be well clear ahead of the vehicle when it arrives.
        (t_vehicle < t_ego + MERGE_MARGIN_S).then_some((s_entry - s_front).max(0.0))
    }

    /// Walkers in, or predicted to walk into, the corridor ahead.
    #[allow(clippy::too_many_arguments)]
    fn walker_obstacles(
        &self,
        env: &Env,
        plan: &RoutePlan,
        pose: Pose,
        s_c: f32,
        s_front: f32,
        hw: f32,
        look: f32,
        i0: usize,
        i1: usize,
        out: &mut Vec<Obstacle>,
    ) {
        let cfg = &self.cfg;
        let steps = 6;
        for w in &env.walkers().walkers {
            if w.pose.pos.distance(pose.pos) > look + 10.0 {
                continue;
            }
            let vel = w.pose.forward() * w.speed;
            let mut best = f32::INFINITY;
            for k in 0..=steps {
                let t = cfg.walker_horizon_s * k as f32 / steps as f32;
                let p = w.pose.pos + vel * t;
                let (s, d, _) = plan.project(p, i0.saturating_sub(2), i1);
                if d < hw + cfg.walker_margin && s > s_c && s < best {
                    best = s;
                }
            }
            // A walker on a crossing of the route, near the crossing point: stop before the
            // crossing rather than on it, where the walker would walk into the ego. A walker
            // on a sidewalk heading for the crossing's mouth may turn onto it (its next path
            // is its own random choice), so one within `crossing_mouth` of the crossing's
            // edge counts too: at 6 m/s the ego reaches a crossing as slowly as a walker.
            if let WalkerMode::OnPath { path, .. } = w.mode {
                for &(cp, s_x, p_x) in &plan.crossings {
                    if s_x < s_c || s_x - s_c > look {
                        continue;
                    }
                    let half = env.map().walk_paths[cp as usize].width / 2.0;
                    let d = w.pose.pos.distance(p_x);
                    let towards = (p_x - w.pose.pos).dot(w.pose.forward()) > 0.0;
                    let watch = if cp == path {
                        d < hw + cfg.walker_margin || (towards && d < cfg.crossing_watch)
                    } else {
                        towards && d < half + hw + cfg.walker_margin + cfg.crossing_mouth
                    };
                    if watch {
                        let entry = s_x - half - 1.0;
                        if entry > s_front - 0.5 {
                            best = best.min(entry);
                        }
                    }
                }
            }
            if best.is_finite() {
                out.push(Obstacle {
                    gap: best - s_front - 0.5,
                    speed: 0.0,
                    s0: cfg.min_gap,
                    time_gap: cfg.stop_time_gap,
                    hazard: Hazard::Walker(w.id),
                });
            }
        }
    }

    /// Lights, stop signs, yielding and blocked exits at the junction entries ahead.
    #[allow(clippy::too_many_arguments)]
    fn junction_obstacles(
        &mut self,
        env: &Env,
        map: &LaneGraph,
        plan: &RoutePlan,
        pose: Pose,
        v: f32,
        s_c: f32,
        s_front: f32,
        hl: f32,
        vehicles: &[Obstacle],
        out: &mut Vec<Obstacle>,
    ) {
        let cfg = self.cfg;
        let t = env.time();
        let look = (v * v / (2.0 * 2.0) + 30.0).max(40.0);
        let stop = |gap: f32, hazard: Hazard| Obstacle {
            gap,
            speed: 0.0,
            s0: cfg.stop_gap,
            time_gap: cfg.stop_time_gap,
            hazard,
        };
        let mut first_open = true;
        for e in &plan.entries {
            if e.s_exit < s_c || e.s - s_front > look {
                continue;
            }
            let line_gap = e.s - cfg.line_margin - s_front;
            // Stop sign: stop with the centre inside the zone, just past the line.
            if let Some(id) = e.stop_sign {
                let zone = &map.stop_signs[id as usize].zone;
                if !self.ep.signs_done.contains(&id) {
                    if v < 0.05 && point_in_polygon(pose.pos, zone) {
                        self.ep.signs_done.push(id);
                    } else if s_c < e.s {
                        out.push(stop(e.s + 1.0 - s_front, Hazard::StopSign));
                        return;
                    }
                }
            }
            let committed = s_front
                > e.s - cfg.line_margin * 0.5 + if e.stop_sign.is_some() { 1.5 } else { 0.0 };
            if let Some(sig) = e.signal {
                // LB1 scores a run when the segment behind the centre crosses the line at red
                // (`infractions::red_light`), so a red binds until that segment's near end
                // reaches the line: a car with its nose over the line (pushed, or rolled
                // there) waits at red if it can stop before its tail crosses.
                let tail = s_c - crate::infractions::TAIL_NEAR_SHARE * hl;
                if tail < e.s {
                    let can_stop = |gap: f32| gap > v * v / (2.0 * cfg.yellow_decel) - 0.5;
                    let (gap, must) = match map.signal_state(sig, t) {
                        crate::map::LightState::Red if s_front < e.s => (line_gap, true),
                        crate::map::LightState::Red => {
                            let gap = e.s - tail - TAIL_STOP_MARGIN;
                            (gap, can_stop(gap))
                        }
                        crate::map::LightState::Yellow if s_front < e.s => {
                            (line_gap, can_stop(line_gap))
                        }
                        _ => (line_gap, false),
                    };
                    if must {
                        out.push(stop(gap, Hazard::Light));
                        return;
                    }
                }
            }
            if committed || !first_open {
                continue;
            }
            first_open = false;
            let decide = v * v / (2.0 * cfg.comfort_decel) + 12.0;
            if line_gap > decide {
                continue;
            }
            if let Some(id) = self.junction_threat(env, map, e) {
                out.push(stop(line_gap, Hazard::Yield(id)));
                continue;
            }
            // Exit room: no slow vehicle just beyond the junction in the corridor.
            let exit_limit = e.s_exit + 2.0 * hl + 2.0 - s_front;
            if vehicles
                .iter()
                .any(|o| o.gap > line_gap + 0.5 && o.gap < exit_limit && o.speed < 1.5)
            {
                out.push(stop(line_gap, Hazard::ExitBlocked));
            }
        }
    }

    /// The first vehicle the ego must yield to before entering `e`, if any.
    fn junction_threat(&mut self, env: &Env, map: &LaneGraph, e: &Entry) -> Option<u32> {
        let cfg = self.cfg;
        let t = env.time();
        let hw = env.scenario().vehicle.width / 2.0;
        let patient = self.ep.yield_wait < cfg.yield_patience_s;
        for &mine in &e.chain {
            let ml = map.lane(mine);
            for &other in &ml.conflicts {
                if e.chain.contains(&other) {
                    continue;
                }
                let ol = map.lane(other);
                let cross = *self.crossings.entry((mine, other)).or_insert_with(|| {
                    first_crossing_on(ml.centre.points(), ol.centre.points()).unwrap_or(ol.length())
                });
                let priority_go = ol
                    .signal
                    .is_none_or(|s| !map.signal_state(s, t).must_stop());
                let yield_to_approach = ml.yields && !ol.yields && priority_go;
                for veh in &env.traffic().vehicles {
                    if veh.lane == other {
                        if veh.s - veh.half_length < cross + hw + 1.0 {
                            return Some(veh.id);
                        }
                        continue;
                    }
                    let chain = veh
                        .path
                        .iter()
                        .take_while(|l| map.lane(**l).junction.is_some());
                    let mut takes = false;
                    for l in chain {
                        if *l == other {
                            takes = true;
                            break;
                        }
                    }
                    if !takes {
                        continue;
                    }
                    let cur = map.lane(veh.lane);
                    if cur.junction.is_some() {
                        return Some(veh.id);
                    }
                    let dist = cur.length() - veh.s - veh.half_length;
                    let moving = veh.speed > 0.3;
                    if veh.reserved && dist < 15.0 && (patient || moving) {
                        return Some(veh.id);
                    }
                    if yield_to_approach && moving && dist / veh.speed < cfg.yield_horizon_s {
                        return Some(veh.id);
                    }
                }
            }
        }
        None
    }
}

impl Policy for Expert {
    fn name(&self) -> &str {
        "expert"
    }

    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.rng = stream(seed, Purpose::External, EXPERT_STREAM_ID);
        self.noise = self.cfg.noise.map(|n| Noise::new(n, &mut self.rng));
        self.ep = Episode::default();
        self.last = None;
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Action {
        let env = input.privileged();
        let (label, target_speed, hazard, cross_track) = self.plan_step(env);
        let speed = env.ego_state().speed;
        let (executed, perturbed) = match self.noise.as_mut() {
            Some(n) => n.apply(label, speed, DT, &mut self.rng),
            None => (label, false),
        };
        self.last = Some(ExpertStep {
            executed,
            label,
            perturbed,
            target_speed,
            hazard,
            cross_track,
        });
        executed
    }
}
