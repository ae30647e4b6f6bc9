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
    /// Trains on `data` from `seed` (all randomness derives from it), reporting to `progress`
    /// its training metrics and, when a held-out source `validation` is given (episodes no
    /// update reads), its losses on a fixed sample of it at every log step
    /// ([`crate::validation`]). The validation never changes the trained bits.
    fn train_with(
        &self,
        data: &dyn BatchSource,
        validation: Option<&dyn BatchSource>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained>;
    /// [`Algorithm::train_with`] without held-out data.
    fn train(
        &self,
        data: &dyn BatchSource,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        self.train_with(data, None, seed, progress)
    }
    /// Loads a policy saved by [`LearnedPolicy::save`].
    fn load(&self, dir: &Path) -> Result<Box<dyn LearnedPolicy>>;

    /// The data this algorithm reads besides the training towns' data (default: none): the
    /// traffic-free skill data, or the test town's transfer data in place of the training
    /// towns'. The runner serves them through [`TrainingData`] to [`Algorithm::train_on`].
    fn needs(&self) -> DataNeeds {
        DataNeeds::default()
    }

    /// Trains on every data role it [`Algorithm::needs`], sharing cached stages through
    /// `data.stages`. Default: [`Algorithm::train_with`] on `data.main`, validated on its
    /// held-out part.
    fn train_on(
        &self,
        data: &TrainingData<'_>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        self.train_with(data.main, data.validation.main, seed, progress)
    }
}

/// Which data roles an algorithm reads ([`Algorithm::needs`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DataNeeds {
    /// The traffic-free collection of the training towns (skill extraction, HsO-VP §V-A).
    pub skills: bool,
    /// Whether the downstream learner trains on the test town's `transfer` data instead of
    /// the training towns' (a transfer row: evaluated in Table II only, paper §V-D).
    pub transfer: bool,
}

/// What [`Algorithm::train_on`] reads.
pub struct TrainingData<'a> {
    /// The data the row's downstream learner trains on: the training towns', or the test
    /// town's transfer data for a transfer row.
    pub main: &'a dyn BatchSource,
    /// The training towns' data (the same as `main` unless this is a transfer row).
    pub train: &'a dyn BatchSource,
    /// The traffic-free data for skill extraction, when the algorithm needs it and the preset
    /// has it.
    pub skills: Option<&'a dyn BatchSource>,
    /// Where shared stages (a skill model several rows reuse) are cached.
    pub stages: &'a dyn StageStore,
    /// The held-out episodes of each of these roles (never read by an update).
    pub validation: HeldOut<'a>,
}

/// The held-out episodes of the data roles of [`TrainingData`] (`None` where the run holds
/// none out): what learners score at every log step ([`crate::validation`]).
#[derive(Clone, Copy, Default)]
pub struct HeldOut<'a> {
    /// The held-out part of [`TrainingData::main`]'s role.
    pub main: Option<&'a dyn BatchSource>,
    /// The held-out part of the training towns' data.
    pub train: Option<&'a dyn BatchSource>,
    /// The held-out part of the traffic-free skill data.
    pub skills: Option<&'a dyn BatchSource>,
}

/// A cache of shared training stages (a skill model trained once and read by every row that
/// shares it), keyed by the stage's name and config; the store adds what identifies the data.
pub trait StageStore: Sync {
    /// The folder of stage `name` with `key`, made by `make` (which writes into the folder it
    /// is given) if it is not there yet. Callers asking for the same stage at the same time
    /// wait for the first; a stage is written atomically, so a killed run leaves none half
    /// made.
    fn get_or_make(
        &self,
        name: &str,
        key: &serde_json::Value,
        make: &mut dyn FnMut(&Path) -> Result<()>,
    ) -> Result<std::path::PathBuf>;
}

/// A [`StageStore`] in a folder of its own (tests, one-off training): stages are shared by
/// the calls on one store, written atomically, and kept until the folder is removed.
pub struct FolderStages {
    root: std::path::PathBuf,
    lock: std::sync::Mutex<()>,
}

impl FolderStages {
    /// Stages under `root` (created when needed).
    pub fn new(root: impl Into<std::path::PathBuf>) -> Self {
        Self {
            root: root.into(),
            lock: std::sync::Mutex::new(()),
        }
    }
}

impl StageStore for FolderStages {
    fn get_or_make(
        &self,
        name: &str,
        key: &serde_json::Value,
        make: &mut dyn FnMut(&Path) -> Result<()>,
    ) -> Result<std::path::PathBuf> {
        let _held = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        let digest = crate::checkpoint::json_digest(key);
        let dir = self.root.join(format!("{name}-{digest:016x}"));
        if dir.join(STAGE_DONE).exists() {
            return Ok(dir);
        }
        let tmp = self.root.join(format!(".{name}-{digest:016x}.partial"));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        make(&tmp)?;
        std::fs::write(tmp.join(STAGE_DONE), b"")?;
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir)?;
        Ok(dir)
    }
}

/// The marker file a finished stage folder holds.
pub const STAGE_DONE: &str = "stage.done";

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
    /// recurrent state is evaluated one episode per instance, unless it implements
    /// [`LearnedPolicy::act_episodes`]).
    fn stateless(&self) -> bool {
        false
    }

    /// Whether one instance can act for many episodes at once, keeping each one's state
    /// apart ([`LearnedPolicy::begin_episodes`], [`LearnedPolicy::act_episodes`]): lockstep
    /// evaluation. Default: [`LearnedPolicy::stateless`].
    fn lockstep(&self) -> bool {
        self.stateless()
    }

    /// What the policy is doing after its last [`LearnedPolicy::act`], for captions (a
    /// hierarchical planner's current skill); `None` (the default) for none.
    fn status(&self) -> Option<String> {
        None
    }

    /// Starts one episode per seed, in slots `0..seeds.len()`, for
    /// [`LearnedPolicy::act_episodes`]. Default: [`LearnedPolicy::reset`] with the first seed
    /// (a stateless policy has nothing per episode).
    fn begin_episodes(&mut self, seeds: &[u64]) {
        self.reset(seeds.first().copied().unwrap_or(0));
    }

    /// Actions for the running episodes `slots` (each a slot of the last
    /// [`LearnedPolicy::begin_episodes`]), `obs[i]` the observation of slot `slots[i]`, in
    /// one batched call. Default: [`LearnedPolicy::act_batch`] (the state-free case).
    fn act_episodes(&mut self, obs: &[Observation], slots: &[usize]) -> Result<Vec<Action>> {
        let _ = slots;
        self.act_batch(obs)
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

    fn status(&self) -> Option<String> {
        self.policy.status()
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
