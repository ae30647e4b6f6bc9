//! The training interface: [`Algorithm`] learns from a [`BatchSource`] and returns a
//! [`LearnedPolicy`]; [`SimPolicy`] lets a learned policy drive the simulator.
//!
//! Acting and learning are separate (style §3.2): a learned policy only acts on an
//! [`Observation`] (never the privileged world state), deterministically; everything random
//! lives inside `train`, seeded. Both traits are object-safe so the benchmark can keep a
//! registry of `Box<dyn Algorithm>`.
//!
//! Configs are typed structs with paper defaults, `#[serde(default, deny_unknown_fields)]`;
//! [`config_from_toml`] parses a (partial) TOML table into one and rejects unknown keys.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use serde::de::DeserializeOwned;
use sim::env::Action;
use sim::policy::{Policy, PolicyInput};

use crate::data::BatchSource;
use crate::obs::Observation;

/// Named scalar metrics (ordered, so CSV columns are stable).
pub type Metrics = BTreeMap<String, f64>;

/// What `train` reports as it goes.
#[derive(Clone, Debug, PartialEq)]
pub struct Progress {
    /// The phase (e.g. "encoder", "critic", "skill_vae").
    pub phase: String,
    /// Updates done in this phase.
    pub step: usize,
    /// Updates this phase will do.
    pub total: usize,
    /// The latest metrics.
    pub metrics: Metrics,
}

/// A progress sink: a progress bar, a logger, or `&mut |_| {}`.
pub type ProgressFn<'a> = dyn FnMut(&Progress) + 'a;

/// The result of training.
pub struct Trained {
    /// The policy to evaluate.
    pub policy: Box<dyn LearnedPolicy>,
    /// Final metrics (losses at the end, wall time, updates).
    pub metrics: Metrics,
    /// Metrics logged during training, in order (for learning curves).
    pub history: Vec<(usize, Metrics)>,
}

/// An offline-RL algorithm with its config.
pub trait Algorithm {
    /// Stable id used in result rows and on the CLI, e.g. "iql".
    fn name(&self) -> &'static str;
    /// The config in use, as JSON (written beside every result and checkpoint).
    fn config_json(&self) -> serde_json::Value;
    /// Trains on `data` from `seed` (all randomness derives from it), reporting to `progress`.
    fn train(
        &self,
        data: &dyn BatchSource,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained>;
    /// Loads a policy saved by [`LearnedPolicy::save`].
    fn load(&self, dir: &Path) -> Result<Box<dyn LearnedPolicy>>;
}

/// A trained network that drives from observations.
pub trait LearnedPolicy: Send {
    /// The algorithm's id.
    fn name(&self) -> &str;
    /// Start of an episode: clears recurrent or high-level state; `seed` seeds anything random.
    fn reset(&mut self, seed: u64);
    /// The deterministic action for `obs`, `[steer, accel]` ∈ [−1, 1].
    fn act(&mut self, obs: &Observation) -> Result<Action>;
    /// Actions for several episodes at once (evaluation runs episodes in lockstep so the
    /// encoder sees one batch). The default loops over [`LearnedPolicy::act`].
    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Action>> {
        obs.iter().map(|o| self.act(o)).collect()
    }
    /// Writes the checkpoint (weights + config) into `dir`.
    fn save(&self, dir: &Path) -> Result<()>;
    /// Whether the policy keeps no state between calls, so one instance may act for many
    /// episodes at once (lockstep evaluation). Default: false (a policy holding a skill or a
    /// recurrent state is evaluated one episode per instance).
    fn stateless(&self) -> bool {
        false
    }
}

/// Adapts a [`LearnedPolicy`] to the simulator's [`Policy`]: `observe` renders the
/// observation from the environment (the BEV renderer and the measurement vector), and only
/// that reaches the network. An error in the network stops the car (zero steer, full brake)
/// and is kept in [`SimPolicy::errors`].
pub struct SimPolicy<P, F> {
    policy: P,
    observe: F,
    errors: Vec<String>,
}

impl<P, F> SimPolicy<P, F>
where
    P: LearnedPolicy,
    F: FnMut(&sim::env::Env) -> Observation + Send,
{
    /// Wraps `policy` with an observation function.
    pub fn new(policy: P, observe: F) -> Self {
        Self {
            policy,
            observe,
            errors: Vec::new(),
        }
    }

    /// Errors raised by the network so far.
    pub fn errors(&self) -> &[String] {
        &self.errors
    }
}

impl<P, F> Policy for SimPolicy<P, F>
where
    P: LearnedPolicy,
    F: FnMut(&sim::env::Env) -> Observation + Send,
{
    fn name(&self) -> &str {
        self.policy.name()
    }

    fn reset(&mut self, seed: u64) {
        self.policy.reset(seed);
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Action {
        let obs = (self.observe)(input.privileged());
        match self.policy.act(&obs) {
            Ok(a) => a,
            Err(e) => {
                self.errors.push(e.to_string());
                Action::new(0.0, -1.0)
            }
        }
    }
}

/// Parses a (partial) TOML table into a config: missing keys take their defaults, unknown keys
/// are an error (the config type must use `#[serde(default, deny_unknown_fields)]`).
pub fn config_from_toml<C: DeserializeOwned>(table: &toml::Table) -> Result<C> {
    Ok(C::deserialize(toml::Value::Table(table.clone()))?)
}

/// Parses TOML text into a config (see [`config_from_toml`]).
pub fn config_from_toml_str<C: DeserializeOwned>(text: &str) -> Result<C> {
    Ok(toml::from_str(text)?)
}
