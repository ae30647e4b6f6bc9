//! Recording an episode from a running environment.

use super::{Episode, EpisodeMeta, State, Step};
use crate::bev::history::Snapshot;
use crate::env::Env;
use crate::infractions::Infraction;

/// Collects the states and steps of one episode as it is driven.
#[derive(Debug)]
pub struct EpisodeRecorder {
    states: Vec<State>,
    steps: Vec<Step>,
}

impl EpisodeRecorder {
    /// Starts recording at the environment's current (reset) state.
    pub fn start(env: &Env) -> Self {
        let mut r = Self {
            states: Vec::new(),
            steps: Vec::new(),
        };
        r.states.push(capture(env));
        r
    }

    /// Records one step (its actions and outcome) and the state after it.
    pub fn step(&mut self, env: &Env, step: Step) {
        self.steps.push(step);
        self.states.push(capture(env));
    }

    /// Steps recorded.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether no step was recorded.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The finished episode.
    pub fn finish(self, env: &Env, meta: EpisodeMeta) -> Episode {
        Episode {
            meta,
            route: env.scenario().route.line.points().to_vec(),
            states: self.states,
            steps: self.steps,
        }
    }
}

/// The infraction bit mask of [`Step::infractions`] for `events`.
pub fn infraction_bits(events: &[Infraction]) -> u8 {
    events.iter().fold(0u8, |m, e| m | (1 << (e.kind as u8)))
}

/// The state of `env` now, as the observation renderer sees it.
pub fn capture(env: &Env) -> State {
    let ego = env.ego_state();
    let mut snapshot = Snapshot::default();
    snapshot.capture(
        env.map(),
        env.time(),
        ego.pose,
        env.traffic(),
        env.walkers(),
        env.monitor().pending_stop_sign(),
    );
    State {
        ego: ego.pose,
        velocity: ego.velocity,
        control: ego.control,
        route_index: env.monitor().route_index() as u32,
        snapshot,
    }
}
