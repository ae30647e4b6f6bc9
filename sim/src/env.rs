//! The environment: one ego on one route among background traffic, stepped at 10 Hz.
//!
//! [`Env::new`] takes a shared lane graph and a [`Scenario`] (route, weather, traffic counts,
//! seed, criteria); [`Env::reset`] rebuilds the whole world from the seed, so resetting and
//! re-creating the environment give the same episode bit for bit. [`Env::step`] applies an
//! [`Action`] (clamping anything non-finite or out of range, and counting it), advances the
//! walkers, the traffic and the physics, and returns the new state, the infraction events of
//! the step and the termination reason, if any.

use std::sync::Arc;

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::bev::{BevConfig, Observation, Observer};
use crate::geom::Pose;
use crate::infractions::{Criteria, EgoSample, Infraction, Monitor, Progress, Termination};
use crate::map::{LaneGraph, Route};
use crate::physics::{BodyKind, Contact, Control, Physics, PhysicsParams, VehicleParams};
use crate::reward::{Reward, TerminalReward};
use crate::rng::Digest;
use crate::traffic::{EgoView, Traffic};
use crate::walkers::{Walkers, WALKER_HALF_EXTENT};
use crate::weather::Weather;

/// Control period [s]: 10 Hz, as the paper's data.
pub const DT: f32 = 0.1;

/// An agent's command. Both fields in [−1, 1]; `accel` ≥ 0 is throttle, < 0 brake.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Action {
    /// Steering: +1 full right, −1 full left (CARLA's convention).
    pub steer: f32,
    /// Throttle (≥ 0) or brake (< 0).
    pub accel: f32,
}

impl Action {
    /// A new action.
    pub fn new(steer: f32, accel: f32) -> Self {
        Self { steer, accel }
    }

    /// The action made safe for the physics, and whether anything had to change: NaN becomes
    /// 0, infinities and out-of-range values are clamped to [−1, 1].
    pub fn sanitised(self) -> (Action, bool) {
        let fix = |x: f32| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
        let a = Action {
            steer: fix(self.steer),
            accel: fix(self.accel),
        };
        let changed =
            a.steer.to_bits() != self.steer.to_bits() || a.accel.to_bits() != self.accel.to_bits();
        (a, changed)
    }

    /// The `[steer, accel]` array form used everywhere outside the simulator.
    pub fn to_array(self) -> [f32; 2] {
        [self.steer, self.accel]
    }
}

/// Everything that defines an episode besides the map.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// The planned route.
    pub route: Route,
    /// Weather.
    pub weather: Weather,
    /// Number of background vehicles.
    pub vehicles: usize,
    /// Number of walkers.
    pub walkers: usize,
    /// Episode seed.
    pub seed: u64,
    /// The terminal term of the reward (Roach's RL terminal by default; evaluation uses none).
    pub terminal_reward: TerminalReward,
    /// The reward's speed cap v_max, which is also the scripted expert's top speed [m/s]
    /// (Roach's [`crate::reward::V_MAX`] = 6 by default; see [`crate::reward`]).
    pub max_speed: f32,
    /// Leaderboard criteria.
    pub criteria: Criteria,
    /// Optional step limit (None: the criteria's timeout decides).
    pub max_steps: Option<u32>,
    /// Ego vehicle parameters.
    pub vehicle: VehicleParams,
    /// Observations (BEV + measurements) to produce each step, at this BEV size; `None` (the
    /// default) for pure simulation runs.
    pub bev: Option<BevConfig>,
}

impl Scenario {
    /// A scenario with leaderboard defaults.
    pub fn new(route: Route, weather: Weather, vehicles: usize, walkers: usize, seed: u64) -> Self {
        Self {
            route,
            weather,
            vehicles,
            walkers,
            seed,
            terminal_reward: TerminalReward::default(),
            max_speed: crate::reward::V_MAX,
            criteria: Criteria::default(),
            max_steps: None,
            vehicle: VehicleParams::default(),
            bev: None,
        }
    }
}

/// The ego's state after a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoState {
    /// Pose.
    pub pose: Pose,
    /// World-frame velocity [m/s].
    pub velocity: Vec2,
    /// Speed [m/s].
    pub speed: f32,
    /// The control applied in the last step.
    pub control: Control,
}

/// What a step returns.
#[derive(Clone, Debug)]
pub struct StepResult {
    /// The ego after the step.
    pub ego: EgoState,
    /// Infraction events of this step.
    pub events: Vec<Infraction>,
    /// Why the episode ended, if it did.
    pub termination: Option<Termination>,
    /// Roach's reward of this step, term by term (see [`crate::reward`]).
    pub reward: Reward,
    /// Route progress.
    pub progress: Progress,
    /// Simulation time after the step [s].
    pub time: f32,
    /// Whether the action had to be clamped.
    pub action_clamped: bool,
    /// The observation after the step, when the scenario asks for observations.
    pub observation: Option<Observation>,
}

/// What a reset returns.
#[derive(Clone, Debug)]
pub struct ResetResult {
    /// The ego at the start.
    pub ego: EgoState,
    /// The first observation, when the scenario asks for observations.
    pub observation: Option<Observation>,
}

/// A running episode.
pub struct Env {
    map: Arc<LaneGraph>,
    scenario: Scenario,
    physics: Physics,
    traffic: Traffic,
    walkers: Walkers,
    monitor: Monitor,
    time: f32,
    steps: u32,
    clamped_actions: u32,
    last_control: Control,
    done: Option<Termination>,
    observer: Option<Observer>,
    background: BackgroundContacts,
    last_contacts: Vec<Contact>,
}

/// Per-part state digests (see [`Env::part_digests`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PartDigests {
    /// Ego pose, velocity, yaw rate, steer angle and the time.
    pub ego: u64,
    /// Every background vehicle's lane, position, speed and heading.
    pub vehicles: u64,
    /// Every walker's pose.
    pub walkers: u64,
}

/// Contacts among background actors since reset (the ego's are infractions instead).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BackgroundContacts {
    /// Vehicle–vehicle contacts.
    pub vehicle_vehicle: u32,
    /// Vehicle–walker contacts.
    pub vehicle_walker: u32,
}

impl Env {
    /// Builds the world for `scenario` on `map` and resets it.
    pub fn new(map: Arc<LaneGraph>, scenario: Scenario) -> Self {
        let monitor = Monitor::new(&scenario.route, scenario.criteria.clone());
        let traffic = Traffic::spawn(&map, 0, 0, &Weather::ClearNoon.effects(), Vec2::ZERO);
        let observer = scenario.bev.map(|c| Observer::new(&map, c));
        let mut env = Env {
            map,
            physics: Physics::new(PhysicsParams::default()),
            traffic,
            walkers: Walkers::default(),
            monitor,
            scenario,
            time: 0.0,
            steps: 0,
            clamped_actions: 0,
            last_control: Control::default(),
            done: None,
            observer,
            background: BackgroundContacts::default(),
            last_contacts: Vec::new(),
        };
        env.reset();
        env
    }

    /// Rebuilds the episode from the scenario's seed and returns the ego's first state (and
    /// the first observation, if the scenario asks for them).
    pub fn reset(&mut self) -> ResetResult {
        let sc = &self.scenario;
        let fx = sc.weather.effects();
        let start = sc.route.line.pose_at(0.0);
        self.physics = Physics::new(PhysicsParams::default());
        self.physics.spawn_ego(start, 0.0, sc.vehicle);
        self.traffic = Traffic::spawn(&self.map, sc.vehicles, sc.seed, &fx, start.pos);
        self.walkers = Walkers::spawn(&self.map, sc.walkers, sc.seed, &fx);
        for v in &self.traffic.vehicles {
            let pose = v.pose(&self.map);
            self.physics
                .add_kinematic(BodyKind::Vehicle(v.id), pose, v.half_length, v.half_width);
        }
        for w in &self.walkers.walkers {
            self.physics.add_kinematic(
                BodyKind::Walker(w.id),
                w.pose,
                WALKER_HALF_EXTENT,
                WALKER_HALF_EXTENT,
            );
        }
        self.physics.set_layout(self.map.building_line().shapes());
        self.monitor = Monitor::new(&sc.route, sc.criteria.clone());
        self.time = 0.0;
        self.steps = 0;
        self.clamped_actions = 0;
        self.last_control = Control::default();
        self.done = None;
        self.background = BackgroundContacts::default();
        if let Some(o) = self.observer.as_mut() {
            o.reset();
        }
        ResetResult {
            ego: self.ego_state(),
            observation: self.observe(),
        }
    }

    /// Advances one control step (0.1 s).
    pub fn step(&mut self, action: Action) -> StepResult {
        let (action, clamped) = action.sanitised();
        let prev_steer = -self.last_control.steer;
        if clamped {
            self.clamped_actions += 1;
        }
        // The physics steers counter-clockwise for positive input; actions use CARLA's sign.
        let control = Control {
            throttle: action.accel.max(0.0),
            brake: (-action.accel).max(0.0),
            steer: -action.steer,
        };
        let fx = self.scenario.weather.effects();
        let prev = self.physics_ego();
        let vp = self.scenario.vehicle;
        let ego_view = EgoView {
            pose: prev.pose,
            speed: prev.velocity.length(),
            half_length: vp.length / 2.0,
            half_width: vp.width / 2.0,
        };
        // Time from the step count, so it never drifts by accumulated rounding.
        let t_next = (self.steps + 1) as f32 * DT;

        self.walkers.step(&self.map, DT);
        let walker_pos = self.walkers.positions();
        self.traffic
            .step(&self.map, DT, t_next, &ego_view, &walker_pos, &fx);
        for v in &self.traffic.vehicles {
            self.physics
                .set_kinematic_target(BodyKind::Vehicle(v.id), v.pose(&self.map));
        }
        for w in &self.walkers.walkers {
            self.physics
                .set_kinematic_target(BodyKind::Walker(w.id), w.pose);
        }
        let contacts = self.physics.step(DT, control, fx.friction);
        self.time = t_next;
        self.steps += 1;
        self.last_control = control;

        for c in &contacts {
            match (c.a, c.b) {
                (BodyKind::Vehicle(_), BodyKind::Vehicle(_)) => {
                    self.background.vehicle_vehicle += 1
                }
                (BodyKind::Vehicle(_), BodyKind::Walker(_))
                | (BodyKind::Walker(_), BodyKind::Vehicle(_)) => {
                    self.background.vehicle_walker += 1
                }
                _ => {}
            }
        }
        let ego_parties: Vec<BodyKind> = contacts
            .iter()
            .filter_map(|c| match (c.a, c.b) {
                (BodyKind::Ego, other) | (other, BodyKind::Ego) => Some(other),
                _ => None,
            })
            .collect();
        self.last_contacts = contacts;
        let now = self.physics_ego();
        let sample = EgoSample {
            pose: now.pose,
            prev_pose: prev.pose,
            speed: now.velocity.length(),
            half_length: vp.length / 2.0,
            half_width: vp.width / 2.0,
            time: self.time,
            dt: DT,
        };
        let mut events = Vec::new();
        let mut termination = self.monitor.observe(
            &self.map,
            &self.scenario.route,
            &sample,
            &ego_parties,
            &mut events,
        );
        if termination.is_none() && self.scenario.max_steps.is_some_and(|m| self.steps >= m) {
            termination = Some(Termination::StepLimit);
        }
        let reward =
            crate::reward::step_reward(self, prev_steer, action.steer, termination, &events);
        if termination.is_some() {
            self.done = termination;
        }
        let observation = self.observe();
        StepResult {
            ego: self.ego_state(),
            events,
            termination,
            reward,
            progress: self.monitor.progress(),
            time: self.time,
            action_clamped: clamped,
            observation,
        }
    }

    /// Pushes the current world into the observer's history and renders the observation.
    fn observe(&mut self) -> Option<Observation> {
        let e = self.physics.ego().expect("reset always spawns the ego");
        let o = self.observer.as_mut()?;
        let obs = o.observe(
            &self.map,
            self.time,
            e.pose,
            e.velocity,
            self.last_control,
            &self.traffic,
            &self.walkers,
            &self.scenario.route,
            self.monitor.route_index(),
            self.monitor.pending_stop_sign(),
        );
        Some(obs.clone())
    }

    /// The last observation, without a copy, when the scenario asks for observations.
    pub fn observation(&self) -> Option<&Observation> {
        self.observer.as_ref().map(|o| o.current())
    }

    /// The ego's current state.
    pub fn ego_state(&self) -> EgoState {
        let e = self.physics_ego();
        EgoState {
            pose: e.pose,
            velocity: e.velocity,
            speed: e.velocity.length(),
            control: self.last_control,
        }
    }

    fn physics_ego(&self) -> crate::physics::EgoState {
        self.physics.ego().expect("reset always spawns the ego")
    }

    /// The lane graph.
    pub fn map(&self) -> &LaneGraph {
        &self.map
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Background traffic.
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    /// Walkers.
    pub fn walkers(&self) -> &Walkers {
        &self.walkers
    }

    /// The route monitor.
    pub fn monitor(&self) -> &Monitor {
        &self.monitor
    }

    /// Simulation time [s].
    pub fn time(&self) -> f32 {
        self.time
    }

    /// Steps since reset.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Actions that had to be clamped since reset.
    pub fn clamped_actions(&self) -> u32 {
        self.clamped_actions
    }

    /// Contacts among background actors since reset.
    pub fn background_contacts(&self) -> BackgroundContacts {
        self.background
    }

    /// Every physics contact that started in the last step, background ones included.
    pub fn last_contacts(&self) -> &[Contact] {
        &self.last_contacts
    }

    /// Why the episode ended, once it has.
    pub fn termination(&self) -> Option<Termination> {
        self.done
    }

    /// A digest of the whole world state: ego, vehicles, walkers, time.
    pub fn state_digest(&self) -> u64 {
        let p = self.part_digests();
        let mut d = Digest::default();
        for x in [p.ego, p.vehicles, p.walkers] {
            d.u64(x);
        }
        d.0
    }

    /// Digests of each part of the world state, so that a determinism failure names the
    /// part that diverged.
    pub fn part_digests(&self) -> PartDigests {
        let mut ego = Digest::default();
        let e = self.physics_ego();
        for x in [
            e.pose.pos.x,
            e.pose.pos.y,
            e.pose.yaw,
            e.velocity.x,
            e.velocity.y,
            e.yaw_rate,
            e.steer_angle,
            self.time,
        ] {
            ego.f32(x);
        }
        let mut vehicles = Digest::default();
        self.traffic.digest(&mut vehicles);
        let mut walkers = Digest::default();
        self.walkers.digest(&mut walkers);
        PartDigests {
            ego: ego.0,
            vehicles: vehicles.0,
            walkers: walkers.0,
        }
    }
}
