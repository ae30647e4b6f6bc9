//! Action noise for data collection, CILRS-style.
//!
//! Behaviour cloning from clean demonstrations never sees the states that follow its own
//! mistakes. Following CILRS and Roach's collection protocol, a share of the episodes is
//! driven with occasional perturbation windows: for 1–2 s the *executed* steer (or the
//! longitudinal command) is offset by a smooth half-sine bump, while the *label* stays the
//! expert's clean action, so the data shows how to recover. Which episodes are noisy, when a
//! window starts, how long it lasts and how strong it is all come from the expert's seeded
//! stream, so collection is reproducible.
//!
//! **Start delays** are the longitudinal counterpart for standstill, where windows do not
//! start (`min_speed`). When the expert wants to move off after standing still (a light turned
//! green, a leader moved off), a share of these starts is delayed: for 0.5–2 s the executed
//! action keeps holding the brake while the label already says "go". Without them, a cloned
//! policy that hesitates one step at a green light finds itself in a state the data only shows
//! for waiting — standing still for seconds at a green light — and keeps waiting (the inertia
//! of behaviour cloning).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::Action;

/// Noise injection settings. The default is the Roach / CILRS protocol: about 20 % of the
/// episodes get steer noise and, independently, about 20 % get longitudinal noise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseConfig {
    /// Share of episodes with steer perturbations [0–1].
    pub steer_episode_share: f32,
    /// Share of episodes with longitudinal (throttle / brake) perturbations [0–1].
    pub accel_episode_share: f32,
    /// Mean time between the end of one window and the start of the next [s].
    pub mean_interval_s: f32,
    /// Shortest perturbation window [s].
    pub window_min_s: f32,
    /// Longest perturbation window [s].
    pub window_max_s: f32,
    /// Range of the steer perturbation's peak, in steer units (sign drawn at random) [-].
    pub steer_amplitude: (f32, f32),
    /// Range of the longitudinal perturbation's peak, in accel units (sign drawn at random) [-].
    pub accel_amplitude: (f32, f32),
    /// No window starts below this speed [m/s] (noise while waiting teaches nothing).
    pub min_speed: f32,
    /// Share of the starts from standstill that are delayed, in every episode [0–1].
    pub start_delay_share: f32,
    /// Shortest and longest start delay [s].
    pub start_delay_s: (f32, f32),
}

/// Speed below which the ego stands still for start delays [m/s] (the expert's own
/// threshold for holding the brake).
const STILL: f32 = 0.05;

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            steer_episode_share: 0.2,
            accel_episode_share: 0.2,
            mean_interval_s: 8.0,
            window_min_s: 1.0,
            window_max_s: 2.0,
            steer_amplitude: (0.1, 0.3),
            accel_amplitude: (0.3, 0.7),
            min_speed: 2.0,
            start_delay_share: 0.0,
            start_delay_s: (0.5, 2.0),
        }
    }
}

/// The channel a window perturbs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Channel {
    Steer,
    Accel,
}

/// One active perturbation window.
#[derive(Clone, Copy, Debug)]
struct Window {
    channel: Channel,
    elapsed: f32,
    duration: f32,
    amplitude: f32,
}

/// Per-episode noise state.
#[derive(Clone, Debug)]
pub(crate) struct Noise {
    cfg: NoiseConfig,
    steer_on: bool,
    accel_on: bool,
    window: Option<Window>,
    /// Seconds left of the running start delay.
    delay_left: f32,
    /// Whether the start from the current standstill has been decided (delayed or not).
    start_decided: bool,
}

impl Noise {
    /// Draws which channels are noisy in this episode.
    pub fn new(cfg: NoiseConfig, rng: &mut ChaCha8Rng) -> Self {
        let steer_on = rng.random::<f32>() < cfg.steer_episode_share;
        let accel_on = rng.random::<f32>() < cfg.accel_episode_share;
        Self {
            cfg,
            steer_on,
            accel_on,
            window: None,
            delay_left: 0.0,
            start_decided: false,
        }
    }

    /// Whether any channel is noisy in this episode.
    pub fn active(&self) -> bool {
        self.steer_on || self.accel_on
    }

    /// The executed action for clean action `clean` at ego speed `speed`, advancing the
    /// window by `dt`; also whether a perturbation was applied.
    pub fn apply(
        &mut self,
        clean: Action,
        speed: f32,
        dt: f32,
        rng: &mut ChaCha8Rng,
    ) -> (Action, bool) {
        if let Some(held) = self.start_delay(clean, speed, dt, rng) {
            return (held, true);
        }
        if !self.active() {
            return (clean, false);
        }
        if self.window.is_none() {
            let start = speed >= self.cfg.min_speed
                && rng.random::<f32>() < dt / self.cfg.mean_interval_s.max(dt);
            if start {
                let channel = match (self.steer_on, self.accel_on) {
                    (true, true) => {
                        if rng.random_bool(0.5) {
                            Channel::Steer
                        } else {
                            Channel::Accel
                        }
                    }
                    (true, false) => Channel::Steer,
                    _ => Channel::Accel,
                };
                let (lo, hi) = match channel {
                    Channel::Steer => self.cfg.steer_amplitude,
                    Channel::Accel => self.cfg.accel_amplitude,
                };
                let mag = lo + (hi - lo).max(0.0) * rng.random::<f32>();
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let span = (self.cfg.window_max_s - self.cfg.window_min_s).max(0.0);
                self.window = Some(Window {
                    channel,
                    elapsed: 0.0,
                    duration: (self.cfg.window_min_s + span * rng.random::<f32>()).max(dt),
                    amplitude: sign * mag,
                });
            }
        }
        let Some(w) = self.window.as_mut() else {
            return (clean, false);
        };
        let bump = w.amplitude * (std::f32::consts::PI * (w.elapsed + dt) / w.duration).sin();
        w.elapsed += dt;
        let done = w.elapsed >= w.duration;
        let channel = w.channel;
        if done {
            self.window = None;
        }
        let mut out = clean;
        match channel {
            Channel::Steer => out.steer = (clean.steer + bump).clamp(-1.0, 1.0),
            Channel::Accel => out.accel = (clean.accel + bump).clamp(-1.0, 1.0),
        }
        (out, true)
    }

    /// The held action while a start from standstill is delayed, else None. Draws from `rng`
    /// only when `start_delay_share` is positive, so the other noise is unchanged without it.
    fn start_delay(
        &mut self,
        clean: Action,
        speed: f32,
        dt: f32,
        rng: &mut ChaCha8Rng,
    ) -> Option<Action> {
        if self.cfg.start_delay_share <= 0.0 {
            return None;
        }
        if self.delay_left > 0.0 && clean.accel > 0.0 {
            self.delay_left -= dt;
            return Some(Action::new(clean.steer, super::HOLD_BRAKE));
        }
        self.delay_left = 0.0;
        if speed >= STILL {
            self.start_decided = false;
            return None;
        }
        if clean.accel > 0.0 && !self.start_decided {
            self.start_decided = true;
            if rng.random::<f32>() < self.cfg.start_delay_share {
                let (lo, hi) = self.cfg.start_delay_s;
                self.delay_left = lo + (hi - lo).max(0.0) * rng.random::<f32>() - dt;
                return Some(Action::new(clean.steer, super::HOLD_BRAKE));
            }
        }
        None
    }
}
