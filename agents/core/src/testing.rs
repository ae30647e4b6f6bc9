//! Small synthetic datasets with a real, learnable signal, for the agents' tests (seconds on
//! 2 cores).
//!
//! Each state has a hidden target action a*(s) that the state determines; the recorded action
//! is a* plus N(0, 0.3²) noise, clipped to [−1, 1], and the reward is 1 − ‖a − a*‖², so
//! imitation and offline RL both recover a*. Episodes end in a timeout except every third,
//! which ends terminal. [`Task::biased_dataset`] records mostly poor actions instead, so that
//! only an algorithm that reads the rewards recovers a* ([`reward_check`]).
//!
//! - **BEV** ([`bev_task`]): 3×16×16 rasters; channel 0 holds a bright vertical bar at column
//!   x, channels 1–2 sparse noise; measurements (speed v ∈ [0, 1], noise).
//!   a* = (0.8·(2x/15 − 1), 0.8 − 1.6·v).
//! - **Features** ([`features_task`]): F-dim standard-normal features; a* = tanh(W f) for a
//!   fixed random W (0.5/√F scale).

use rand::Rng;

use crate::data::{BatchSource, DataSpec, Episode, InMemoryDataset, StateBatch, StateKind};
use crate::encoder::EncoderConfig;
use crate::obs::Observation;
use crate::rng::{agent_rng, standard_normal, AgentRng};

/// A synthetic task (see the module docs).
#[derive(Clone, Debug)]
pub struct Task {
    spec: DataSpec,
    weights: Vec<f32>,
}

/// BEV side of [`bev_task`] [px].
pub const BEV_SIZE: usize = 16;
/// BEV channels of [`bev_task`].
pub const BEV_CHANNELS: usize = 3;

/// The raster task.
pub fn bev_task() -> Task {
    Task {
        spec: DataSpec {
            state: StateKind::Bev {
                channels: BEV_CHANNELS,
                size: BEV_SIZE,
            },
            measurement_dim: 2,
        },
        weights: Vec::new(),
    }
}

/// The feature task with `dim`-wide features.
pub fn features_task(dim: usize) -> Task {
    let mut rng = agent_rng(0xfea7);
    let scale = 0.5 * (3.0 / dim as f32).sqrt();
    Task {
        spec: DataSpec {
            state: StateKind::Features { dim },
            measurement_dim: 1,
        },
        weights: (0..2 * dim)
            .map(|_| scale * 2.0 * (rng.random::<f32>() - 0.5) * 3f32.sqrt())
            .collect(),
    }
}

/// An encoder small enough for the raster task (16 px, 4 px patches, one merge).
pub fn tiny_encoder() -> EncoderConfig {
    EncoderConfig {
        channels: BEV_CHANNELS,
        size: BEV_SIZE,
        patch: 4,
        widths: vec![16, 16],
        image_feature: 32,
        measurement_dim: 2,
        measurement_inputs: Vec::new(),
        measurement_hidden: 16,
        feature: 32,
    }
}

impl Task {
    /// What the task's datasets serve.
    pub fn spec(&self) -> &DataSpec {
        &self.spec
    }

    /// One state into `out`; returns a*.
    fn state(&self, rng: &mut AgentRng, out: &mut StateBatch) -> [f32; 2] {
        match self.spec.state {
            StateKind::Bev { channels, size } => {
                let x = rng.random_range(0..size);
                let v: f32 = rng.random();
                let mut bev = vec![0u8; channels * size * size];
                for y in 0..size {
                    bev[y * size + x] = 255;
                }
                for p in bev[size * size..].iter_mut() {
                    if rng.random::<f32>() < 0.1 {
                        *p = 120;
                    }
                }
                out.bev.extend(bev);
                out.measurements.extend([v, standard_normal(rng)]);
                [
                    0.8 * (2.0 * x as f32 / (size - 1) as f32 - 1.0),
                    0.8 - 1.6 * v,
                ]
            }
            StateKind::Features { dim } => {
                let f: Vec<f32> = (0..dim).map(|_| standard_normal(rng)).collect();
                let mut a = [0f32; 2];
                for (k, ak) in a.iter_mut().enumerate() {
                    let w = &self.weights[k * dim..(k + 1) * dim];
                    *ak = w.iter().zip(&f).map(|(w, x)| w * x).sum::<f32>().tanh();
                }
                out.features.extend(f);
                out.measurements.push(standard_normal(rng));
                a
            }
        }
    }

    /// `episodes` episodes of `steps` steps from `seed`.
    pub fn dataset(&self, seed: u64, episodes: usize, steps: usize) -> InMemoryDataset {
        self.episodes(seed, episodes, steps, |rng, target| {
            target.map(|x| (x + 0.3 * standard_normal(rng)).clamp(-1.0, 1.0))
        })
    }

    /// `episodes` episodes of `steps` steps from `seed` whose behaviour is mostly poor: a
    /// share `good_share` of the actions is a* + N(0, 0.1²), the rest −a* + N(0, 0.1²), with the
    /// same reward 1 − ‖a − a*‖², which says which is which. Imitation learns the behaviour's
    /// mean (2·good_share − 1)·a* (see [`Task::imitation_error`]); an algorithm that uses the
    /// rewards must do better.
    pub fn biased_dataset(
        &self,
        seed: u64,
        episodes: usize,
        steps: usize,
        good_share: f32,
    ) -> InMemoryDataset {
        self.episodes(seed, episodes, steps, |rng, target| {
            let sign = if rng.random::<f32>() < good_share {
                1.0
            } else {
                -1.0
            };
            target.map(|x| (sign * x + 0.1 * standard_normal(rng)).clamp(-1.0, 1.0))
        })
    }

    /// The error (MSE to a*) of the best imitator of [`Task::biased_dataset`], the behaviour's
    /// mean (2g − 1)·a*: 4(1 − g)² times the mean square of a* (`target_mean_square`, as
    /// [`LearnCheck`] reports it), up to the clipping at ±1.
    pub fn imitation_error(good_share: f32, target_mean_square: f64) -> f64 {
        4.0 * (1.0 - good_share as f64).powi(2) * target_mean_square
    }

    /// Episodes whose actions are `act(rng, a*)`, with reward 1 − ‖a − a*‖².
    fn episodes(
        &self,
        seed: u64,
        episodes: usize,
        steps: usize,
        act: impl Fn(&mut AgentRng, [f32; 2]) -> [f32; 2],
    ) -> InMemoryDataset {
        let mut rng = agent_rng(seed);
        let eps = (0..episodes)
            .map(|e| {
                let mut ep = Episode::default();
                for t in 0..=steps {
                    let target = self.state(&mut rng, &mut ep.obs);
                    if t < steps {
                        let a = act(&mut rng, target);
                        let err: f32 = a.iter().zip(&target).map(|(a, b)| (a - b).powi(2)).sum();
                        ep.actions.extend(a);
                        ep.rewards.push(1.0 - err);
                    }
                }
                ep.terminal = e % 3 == 2;
                ep.timeout = !ep.terminal;
                ep
            })
            .collect();
        InMemoryDataset::new(self.spec.clone(), eps)
    }

    /// `n` fresh states from `seed` and their a* (n·2).
    pub fn probe(&self, seed: u64, n: usize) -> (StateBatch, Vec<f32>) {
        let mut rng = agent_rng(seed);
        let mut s = StateBatch::default();
        let mut targets = Vec::with_capacity(2 * n);
        for _ in 0..n {
            targets.extend(self.state(&mut rng, &mut s));
        }
        (s, targets)
    }

    /// The probe states as observations (raster task only).
    pub fn observations(&self, states: &StateBatch, n: usize) -> Vec<Observation> {
        let l = self.spec.state_len();
        let m = self.spec.measurement_dim;
        (0..n)
            .map(|i| Observation {
                bev: states.bev[i * l..(i + 1) * l].to_vec(),
                measurements: states.measurements[i * m..(i + 1) * m].to_vec(),
            })
            .collect()
    }
}

/// Mean squared error between actions (n, 2) and targets (n·2).
pub fn action_error(actions: &candle_core::Tensor, targets: &[f32]) -> f64 {
    let a = actions
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("actions tensor");
    a.iter()
        .zip(targets)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64
}

/// Builds a learner for a dataset from a seed.
pub type MakeLearner<'a> =
    &'a dyn Fn(&dyn crate::BatchSource, u64) -> anyhow::Result<Box<dyn crate::Learner>>;

/// The [`MakeLearner`] of a flat planner: `config`'s own learner ([`crate::FlatAgent::learner`]),
/// boxed.
pub fn flat_learner<C: crate::FlatAgent>(
    config: C,
) -> impl Fn(&dyn crate::BatchSource, u64) -> anyhow::Result<Box<dyn crate::Learner>>
where
    C::Learner: 'static,
{
    move |data, seed| Ok(Box::new(config.learner(data, seed)?))
}

/// What [`learn_check`] measured.
#[derive(Clone, Debug)]
pub struct LearnCheck {
    /// Policy error (MSE to a*) on fresh states before training.
    pub error_before: f64,
    /// The same after training.
    pub error_after: f64,
    /// Metrics averaged over the first tenth of the updates.
    pub first: crate::Metrics,
    /// Metrics averaged over the last tenth.
    pub last: crate::Metrics,
    /// The learner's weight digest at the end.
    pub digest: u64,
    /// The mean square of a* over the probe states (the error of the zero policy).
    pub target_mean_square: f64,
}

/// Trains a learner from `make` for `steps` updates of `batch` on `data` (seed `seed`) and
/// measures the policy's error on 256 fresh states of `task`, before and after.
pub fn learn_check(
    make: MakeLearner<'_>,
    task: &Task,
    data: &dyn crate::BatchSource,
    steps: usize,
    batch: usize,
    seed: u64,
) -> anyhow::Result<LearnCheck> {
    let mut learner = make(data, seed)?;
    let (probe, targets) = task.probe(seed ^ 0x9e37, 256);
    let error_before = action_error(&learner.act(&probe, 256)?, &targets);
    let mut rng = agent_rng(seed ^ 0x5eed);
    let tenth = (steps / 10).max(1);
    let (_, history) = crate::fit(
        learner.as_mut(),
        data,
        None,
        &mut rng,
        steps,
        batch,
        tenth,
        "test",
        &mut |_| {},
    )?;
    let error_after = action_error(&learner.act(&probe, 256)?, &targets);
    Ok(LearnCheck {
        error_before,
        error_after,
        first: history.first().map(|h| h.1.clone()).unwrap_or_default(),
        last: history.last().map(|h| h.1.clone()).unwrap_or_default(),
        digest: crate::learner_digest(learner.as_ref())?,
        target_mean_square: targets.iter().map(|&t| (t as f64).powi(2)).sum::<f64>()
            / targets.len().max(1) as f64,
    })
}

/// The share of good actions in [`reward_check`]'s data.
pub const REWARD_CHECK_GOOD_SHARE: f32 = 0.3;

/// The test that separates offline RL from imitation: `steps` updates of batch 64 on the
/// feature task's [`Task::biased_dataset`] (30 % good actions, 70 % their mirror image, rewards
/// that tell them apart). Returns the learn check and the error of the best imitator of those
/// data ([`Task::imitation_error`]): BC must land near it, a reward-driven algorithm well below.
pub fn reward_check(make: MakeLearner<'_>, steps: usize) -> anyhow::Result<(LearnCheck, f64)> {
    let task = features_task(16);
    let data = task.biased_dataset(11, 20, 50, REWARD_CHECK_GOOD_SHARE);
    let r = learn_check(make, &task, &data, steps, 64, 3)?;
    let imitation = Task::imitation_error(REWARD_CHECK_GOOD_SHARE, r.target_mean_square);
    Ok((r, imitation))
}

/// Updates of [`check_rewards_beat_imitation`] and [`check_imitates_poor_data`].
pub const REWARD_CHECK_STEPS: usize = 1500;

/// The reward check of every offline-RL agent: on [`reward_check`]'s mostly poor data the
/// policy must end with under half of the best imitator's error (`name` labels the message).
/// Fails for an agent that ignores the rewards (BC lands near the imitator).
pub fn check_rewards_beat_imitation(make: MakeLearner<'_>, name: &str) -> anyhow::Result<()> {
    let (r, imitation) = reward_check(make, REWARD_CHECK_STEPS)?;
    eprintln!(
        "{name} error {} against the imitator's {imitation}",
        r.error_after
    );
    anyhow::ensure!(
        r.error_after < imitation / 2.0,
        "{name} error {} against the imitator's {imitation}: the rewards were not used ({r:?})",
        r.error_after
    );
    Ok(())
}

/// The imitation side of the reward check: on the same data the policy lands within 30 % of
/// the best imitator's error (what BC must do).
pub fn check_imitates_poor_data(make: MakeLearner<'_>, name: &str) -> anyhow::Result<()> {
    let (r, imitation) = reward_check(make, REWARD_CHECK_STEPS)?;
    eprintln!(
        "{name} error {} against the imitator's {imitation}",
        r.error_after
    );
    anyhow::ensure!(
        (0.7 * imitation..1.3 * imitation).contains(&r.error_after),
        "{name} error {} against the imitator's {imitation} ({r:?})",
        r.error_after
    );
    Ok(())
}

/// Trains `alg` on `data`, saves the policy to a temporary directory, loads it back and
/// returns both policies' actions on `obs` (they must be identical), with the trained policy's
/// single-observation actions (they must equal the batched ones).
pub fn save_load_actions(
    alg: &dyn crate::Algorithm,
    data: &dyn crate::BatchSource,
    obs: &[Observation],
    seed: u64,
) -> anyhow::Result<(
    Vec<sim::env::Action>,
    Vec<sim::env::Action>,
    Vec<sim::env::Action>,
)> {
    let mut trained = alg.train(data, seed, &mut |_| {})?;
    let dir = scratch_dir(&format!("agent-test-{}-{seed}", alg.name()));
    let _ = std::fs::remove_dir_all(&dir);
    trained.policy.save(&dir)?;
    let mut loaded = alg.load(&dir)?;
    let a = trained.policy.act_batch(obs)?;
    let single = obs
        .iter()
        .map(|o| trained.policy.act(o))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let b = loaded.act_batch(obs)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok((a, b, single))
}

/// A default-preset feature source for the raster task: `episodes`×`steps` rasters, an encoder
/// pre-trained for `pretrain_steps`, its cached features.
pub fn cached_bev_features(
    seed: u64,
    episodes: usize,
    steps: usize,
    pretrain_steps: usize,
) -> anyhow::Result<crate::CachedFeatures> {
    let raw = bev_task().dataset(seed, episodes, steps);
    let cfg = crate::PretrainConfig {
        encoder: tiny_encoder(),
        steps: pretrain_steps,
        head_hidden: 32,
        reward_fit_samples: 256,
        // The task's 3-channel raster is not the simulator's BEV.
        hazard_weight: 0.0,
        ..Default::default()
    };
    let (f, _) = crate::pretrain_featuriser(&raw, &cfg, seed, &mut |_| {})?;
    crate::CachedFeatures::build(&raw, f, 128)
}

/// The reproducibility check every agent's tests run: 20 updates on the features task with
/// seed 7 twice give the same weight digest, seed 8 another.
pub fn check_same_seed_same_weights(make: MakeLearner<'_>) -> anyhow::Result<()> {
    let task = features_task(16);
    let data = task.dataset(1, 3, 40);
    let a = learn_check(make, &task, &data, 20, 64, 7)?;
    let b = learn_check(make, &task, &data, 20, 64, 7)?;
    let c = learn_check(make, &task, &data, 20, 64, 8)?;
    anyhow::ensure!(a.digest == b.digest, "same seed, different weights");
    anyhow::ensure!(a.digest != c.digest, "different seeds, same weights");
    Ok(())
}

/// The checkpoint check every agent's tests run, in both state-input modes: trained end to
/// end on the raster task (`paper`) and on cached frozen features (`default`), a saved and
/// reloaded policy acts exactly as the trained one, and one observation at a time agrees with
/// the batch (up to matmul blocking, 1e-5).
pub fn check_save_load(alg: &dyn crate::Algorithm) -> anyhow::Result<()> {
    let task = bev_task();
    let (probe, _) = task.probe(5, 8);
    let obs = task.observations(&probe, 8);
    let raw = task.dataset(2, 3, 30);
    let (a, b, single) = save_load_actions(alg, &raw, &obs, 4)?;
    anyhow::ensure!(a == b, "end to end: reloaded policy acts differently");
    for (x, y) in a.iter().zip(&single) {
        anyhow::ensure!(
            (x.steer - y.steer).abs() < 1e-5 && (x.accel - y.accel).abs() < 1e-5,
            "one observation at a time: {y:?} vs batched {x:?}"
        );
    }
    let cached = cached_bev_features(2, 3, 30, 10)?;
    let (a, b, _) = save_load_actions(alg, &cached, &obs, 4)?;
    anyhow::ensure!(a == b, "cached features: reloaded policy acts differently");
    Ok(())
}

/// The lockstep check of a stateful (hierarchical) planner: trained on `data`, its policy
/// acting for three episodes of 8, 5 and 7 steps at once (episode slots, observations from
/// `obs` in turn) gives every episode the actions that one reloaded policy per episode gives
/// it alone (up to matmul blocking, 1e-5), across skill boundaries when the skill is shorter
/// than 8 steps and with episodes that end at other times.
pub fn check_lockstep_matches_alone(
    alg: &dyn crate::Algorithm,
    data: &dyn crate::BatchSource,
    obs: &[Observation],
    seed: u64,
) -> anyhow::Result<()> {
    anyhow::ensure!(!obs.is_empty(), "no observation to act on");
    let mut trained = alg.train(data, seed, &mut |_| {})?;
    let policy = trained.policy.as_mut();
    anyhow::ensure!(
        policy.lockstep() && !policy.stateless(),
        "{} is not a stateful lockstep policy",
        alg.name()
    );
    let dir = scratch_dir(&format!("agent-lockstep-{}-{seed}", alg.name()));
    let _ = std::fs::remove_dir_all(&dir);
    policy.save(&dir)?;
    let lengths = [8usize, 5, 7];
    let ep_obs = |e: usize, t: usize| obs[(3 * e + t) % obs.len()].clone();
    let mut alone = Vec::new();
    for (e, &len) in lengths.iter().enumerate() {
        let mut p = alg.load(&dir)?;
        p.reset(e as u64);
        alone.push(
            (0..len)
                .map(|t| p.act(&ep_obs(e, t)))
                .collect::<anyhow::Result<Vec<_>>>()?,
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    policy.begin_episodes(&[0, 1, 2]);
    let mut together = vec![Vec::new(); lengths.len()];
    for t in 0..*lengths.iter().max().unwrap_or(&0) {
        let slots: Vec<usize> = (0..lengths.len()).filter(|&e| t < lengths[e]).collect();
        let o: Vec<_> = slots.iter().map(|&e| ep_obs(e, t)).collect();
        let acts = policy.act_episodes(&o, &slots)?;
        for (&e, a) in slots.iter().zip(acts) {
            together[e].push(a);
        }
    }
    for (e, (alone, together)) in alone.iter().zip(&together).enumerate() {
        anyhow::ensure!(
            alone.len() == together.len(),
            "episode {e}: {} actions alone, {} in lockstep",
            alone.len(),
            together.len()
        );
        for (t, (x, y)) in alone.iter().zip(together).enumerate() {
            anyhow::ensure!(
                (x.steer - y.steer).abs() < 1e-5 && (x.accel - y.accel).abs() < 1e-5,
                "episode {e}, step {t}: alone {x:?}, in lockstep {y:?}"
            );
        }
    }
    Ok(())
}

/// The config check every agent's tests run: the registry entry `factory` accepts the TOML
/// `good` and rejects `good` plus the unknown key `learning_rate`, naming it.
pub fn check_config_keys(
    factory: fn(&toml::Table) -> anyhow::Result<Box<dyn crate::Algorithm>>,
    good: &str,
) -> anyhow::Result<()> {
    let t: toml::Table = toml::from_str(good)?;
    factory(&t)?;
    let t: toml::Table = toml::from_str(&format!("{good}\nlearning_rate = 1"))?;
    match factory(&t) {
        Ok(_) => anyhow::bail!("an unknown key was accepted"),
        Err(e) => anyhow::ensure!(
            e.to_string().contains("learning_rate"),
            "the error does not name the key: {e}"
        ),
    }
    Ok(())
}

/// The four checks every agent's tests run, as one call ([`AgentChecks::run`]): it learns
/// (`loss` falls below 0.6 of its start over `learn_steps` updates on the feature task, and
/// the policy's error to a* below 0.3 of its start), same seed → same weights
/// ([`check_same_seed_same_weights`]), save + load → same actions ([`check_save_load`]),
/// held-out validation that changes nothing ([`check_validation_leaves_training`]) and
/// unknown config keys refused ([`check_config_keys`]).
pub struct AgentChecks<'a> {
    /// The learner of the learning and reproducibility checks.
    pub make: MakeLearner<'a>,
    /// The agent as an algorithm, for the checkpoint check.
    pub algorithm: &'a dyn crate::Algorithm,
    /// Its registry entry, for the config check.
    pub factory: fn(&toml::Table) -> anyhow::Result<Box<dyn crate::Algorithm>>,
    /// A TOML table the registry entry accepts.
    pub good_toml: &'a str,
    /// The logged metric that must fall: the agent's own objective.
    pub loss: &'a str,
    /// Updates of the learning check (batch 64).
    pub learn_steps: usize,
}

impl AgentChecks<'_> {
    /// Runs the four checks in turn; the error names the one that failed.
    pub fn run(&self) -> anyhow::Result<()> {
        use anyhow::Context;
        let task = features_task(16);
        let data = task.dataset(1, 6, 50);
        let r = learn_check(self.make, &task, &data, self.learn_steps, 64, 3)?;
        let metric = |m: &crate::Metrics| {
            m.get(self.loss)
                .copied()
                .with_context(|| format!("no logged metric {}: {m:?}", self.loss))
        };
        let (l0, l1) = (metric(&r.first)?, metric(&r.last)?);
        anyhow::ensure!(l1 < 0.6 * l0, "{} {l0} → {l1}: {r:?}", self.loss);
        anyhow::ensure!(r.error_after < 0.3 * r.error_before, "a* not learnt: {r:?}");
        check_same_seed_same_weights(self.make).context("same seed, same weights")?;
        check_save_load(self.algorithm).context("save + load")?;
        check_validation_leaves_training(self.algorithm, &[]).context("held-out validation")?;
        check_config_keys(self.factory, self.good_toml).context("config keys")
    }
}

/// The held-out check every agent's tests run: `alg` trained on cached features with a
/// held-out source acts exactly as it does trained without one (validation draws from no
/// training generator and updates nothing), and its history carries held-out metrics
/// (`val_…`) at every log step, among them at least one objective (`val_…loss`) and every
/// name in `expected`.
pub fn check_validation_leaves_training(
    alg: &dyn crate::Algorithm,
    expected: &[&str],
) -> anyhow::Result<()> {
    let task = bev_task();
    let (probe, _) = task.probe(5, 8);
    let obs = task.observations(&probe, 8);
    let train = cached_bev_features(2, 3, 30, 10)?;
    let held_out =
        crate::CachedFeatures::build(&task.dataset(9, 2, 30), train.featuriser().clone(), 128)?;
    let mut plain = alg.train(&train, 4, &mut |_| {})?;
    let mut validated = alg.train_with(&train, Some(&held_out), 4, &mut |_| {})?;
    anyhow::ensure!(
        plain.policy.act_batch(&obs)? == validated.policy.act_batch(&obs)?,
        "training with a held-out source changed the policy"
    );
    anyhow::ensure!(!validated.history.is_empty(), "no history was logged");
    let names: Vec<&String> = validated
        .history
        .iter()
        .flat_map(|(_, m)| m.keys())
        .filter(|k| k.starts_with("val_"))
        .collect();
    anyhow::ensure!(
        names.iter().any(|k| k.ends_with("loss")),
        "no held-out objective (val_…loss) in the history: {names:?}"
    );
    for want in expected {
        anyhow::ensure!(
            names.iter().any(|k| k == want),
            "no {want} in the history's held-out metrics {names:?}"
        );
    }
    for (step, m) in &validated.history {
        for (k, v) in m.iter().filter(|(k, _)| k.starts_with("val_")) {
            anyhow::ensure!(v.is_finite(), "{k} = {v} at step {step}");
        }
    }
    anyhow::ensure!(
        !plain
            .history
            .iter()
            .any(|(_, m)| m.keys().any(|k| k.starts_with("val_"))),
        "held-out metrics logged without a held-out source"
    );
    Ok(())
}

/// [`AgentChecks`] of the flat planner `C`, the one call of every flat agent's tests: learning
/// and reproducibility with `learn_config`'s learner, the checkpoint check with `config` (keep
/// it small: it trains end to end on rasters), the config check on its registry entry
/// ([`crate::flat_algorithm`]) with the schedule keys every flat config has; `loss` must fall
/// over `learn_steps` updates.
pub fn check_flat_agent<C: crate::FlatAgent + 'static>(
    config: C,
    learn_config: C,
    loss: &str,
    learn_steps: usize,
) -> anyhow::Result<()>
where
    C::Learner: 'static,
{
    AgentChecks {
        make: &flat_learner(learn_config),
        algorithm: &crate::FlatAlgorithm { config },
        factory: crate::flat_algorithm::<C>,
        good_toml: "batch = 32\nsteps = 5\nlog_every = 5",
        loss,
        learn_steps,
    }
    .run()
}

/// The synthetic skill task: episodes made of segments of `c` steps, each segment one of a
/// few known primitives (a constant action plus N(0, `noise`²) per step), so that a skill
/// model's tests can fail. States are standard-normal features that say nothing about the
/// primitive, so an action can be reconstructed only through the skill; the reward of a step
/// is the primitive's own (`rewards`), so a high level that reads returns prefers one.
#[derive(Clone, Debug)]
pub struct SkillTask {
    /// Feature width F.
    pub dim: usize,
    /// Segment (skill) length c.
    pub c: usize,
    /// The primitives' actions `[steer, accel]`.
    pub primitives: Vec<[f32; 2]>,
    /// The primitives' per-step rewards.
    pub rewards: Vec<f32>,
    /// Action noise σ.
    pub noise: f32,
}

/// Four primitives: left turn, right turn, cruise, stop; cruising pays best.
pub fn skill_task(dim: usize, c: usize) -> SkillTask {
    SkillTask {
        dim,
        c,
        primitives: vec![[-0.6, 0.2], [0.6, 0.2], [0.0, 0.7], [0.0, -0.8]],
        rewards: vec![0.2, 0.2, 1.0, 0.0],
        noise: 0.05,
    }
}

impl SkillTask {
    /// The data spec (features, one measurement).
    pub fn spec(&self) -> DataSpec {
        DataSpec {
            state: StateKind::Features { dim: self.dim },
            measurement_dim: 1,
        }
    }

    /// `episodes` episodes of `segments` segments from `seed`, with each segment's primitive
    /// (per episode, in order). Every episode ends in a timeout.
    pub fn dataset(
        &self,
        seed: u64,
        episodes: usize,
        segments: usize,
    ) -> (InMemoryDataset, Vec<Vec<usize>>) {
        let mut rng = agent_rng(seed ^ 0x5c111);
        let mut eps = Vec::new();
        let mut labels = Vec::new();
        for _ in 0..episodes {
            let mut e = Episode {
                timeout: true,
                ..Default::default()
            };
            let mut ep_labels = Vec::new();
            for _ in 0..segments {
                let k = rng.random_range(0..self.primitives.len());
                ep_labels.push(k);
                for _ in 0..self.c {
                    e.obs
                        .features
                        .extend((0..self.dim).map(|_| standard_normal(&mut rng)));
                    e.obs.measurements.push(standard_normal(&mut rng));
                    for &p in &self.primitives[k] {
                        e.actions
                            .push((p + self.noise * standard_normal(&mut rng)).clamp(-1.0, 1.0));
                    }
                    e.rewards.push(self.rewards[k]);
                }
            }
            e.obs
                .features
                .extend((0..self.dim).map(|_| standard_normal(&mut rng)));
            e.obs.measurements.push(standard_normal(&mut rng));
            eps.push(e);
            labels.push(ep_labels);
        }
        (InMemoryDataset::new(self.spec(), eps), labels)
    }

    /// The windows that cover exactly one segment (they start at a segment's first step), as
    /// window indices of `data` (made by [`SkillTask::dataset`] with these `labels`), with
    /// their primitive.
    pub fn aligned_windows(&self, labels: &[Vec<usize>]) -> (Vec<usize>, Vec<usize>) {
        let (mut idx, mut lab) = (Vec::new(), Vec::new());
        let mut offset = 0;
        for ep in labels {
            let steps = ep.len() * self.c;
            for (k, &l) in ep.iter().enumerate() {
                idx.push(offset + k * self.c);
                lab.push(l);
            }
            offset += steps + 1 - self.c;
        }
        (idx, lab)
    }
}

/// A folder under the system's temporary folder for `name`, unique to this process and this
/// call (tests of one crate run on several threads and may train one agent with one seed at
/// the same time).
fn scratch_dir(name: &str) -> std::path::PathBuf {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    std::env::temp_dir().join(format!("{name}-{}-{call}", std::process::id()))
}

/// Checks a relabelled source against its base (for the skill planners' stage 2): window j's
/// return is Σ_{t<c} `gamma_step`ᵗ r_{t₀+t} of the base's rewards (a hand computation, one
/// term a step), and with the Monte-Carlo returns the held-out critic metrics read
/// ([`crate::BatchSource::monte_carlo_returns`] at the high level's `gamma_window` = γ^c)
/// every window satisfies the semi-MDP Bellman identity G(t₀) = R(t₀) + γ^c·G(t₀ + c) with
/// the window c steps later in its episode. Errs with the first window that does not, and
/// the largest error over all windows.
pub fn check_window_returns(
    base: &dyn crate::BatchSource,
    latent: &crate::LatentDataset<'_>,
    c: usize,
    gamma_step: f64,
    gamma_window: f64,
) -> anyhow::Result<()> {
    let rewards = base.rewards();
    let starts = crate::data::window_starts(base, c);
    let returns = latent.returns();
    anyhow::ensure!(
        returns.len() == starts.len(),
        "{} window returns for {} windows",
        returns.len(),
        starts.len()
    );
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
    let mut first = None;
    let mut worst = 0f64;
    for (j, &s) in starts.iter().enumerate() {
        let want: f64 = (0..c)
            .map(|t| gamma_step.powi(t as i32) * rewards[s + t] as f64)
            .sum();
        let got = returns[j] as f64;
        worst = worst.max((got - want).abs());
        if !close(got, want) && first.is_none() {
            first = Some(format!(
                "window {j}: return {got:.4}, Σ_(t<{c}) γᵗ rₜ with γ = {gamma_step} is {want:.4}"
            ));
        }
    }
    if let Some(f) = first {
        anyhow::bail!("{f} (largest error {worst:.4})");
    }
    let g = latent.monte_carlo_returns(gamma_window);
    let mut first = None;
    let mut worst = 0f64;
    for ep in latent.episodes() {
        for j in ep.start..ep.end.saturating_sub(c) {
            let (lhs, rhs) = (
                g[j] as f64,
                returns[j] as f64 + gamma_window * g[j + c] as f64,
            );
            worst = worst.max((lhs - rhs).abs());
            if !close(lhs, rhs) && first.is_none() {
                first = Some(format!(
                    "window {j}: Monte-Carlo return {lhs:.4}, R + γ^c·G(t₀ + c) = {rhs:.4}"
                ));
            }
        }
    }
    match first {
        Some(f) => anyhow::bail!("{f} (largest error {worst:.4})"),
        None => Ok(()),
    }
}

/// The label latent A of [`label_credit_check`]'s data (`[steer, accel]`).
pub const CREDIT_LABEL_A: [f32; 2] = [0.6, 0.3];
/// The other label B of [`label_credit_check`]'s data.
pub const CREDIT_LABEL_B: [f32; 2] = [-0.6, 0.3];
/// The action executed instead of A where noise was injected in [`label_credit_check`].
pub const CREDIT_EXECUTED_C: [f32; 2] = [0.0, -0.6];

/// Whose advantage weights an actor that imitates labels: one-step episodes (each ends at an
/// absorbing terminal, so Q(s, a) is the reward of a) from states that say nothing, three
/// kinds of transitions: 10 % A executed as labelled (reward 1), 45 % labelled A but executed
/// as C (noise, reward 0), 45 % B executed as labelled (reward 0.6). A is the best action;
/// its label is mostly seen where noise spoiled its execution. Trains `make`'s learner for
/// `steps` updates of batch 64 and returns where its mean action lies on the way from B to A
/// (its steer over 256 fresh states, 0 at B, 1 at A). An AWR actor (IQL, expectile 0.7,
/// β = 3, V ≈ 0.5) whose label targets are weighted by their own advantage A(s, label) puts
/// weight ≈ 0.55·e^{1.5} on A against 0.45·e^{0.3} on B, about 0.8; weighted by the executed
/// action's, A's noisy labels get e^{−1.5} and the share falls to about 0.47.
pub fn label_credit_check(make: MakeLearner<'_>, steps: usize) -> anyhow::Result<f64> {
    let dim = 4;
    let mut rng = agent_rng(0xc4ed17);
    let mut eps = Vec::new();
    for k in 0..2000 {
        let (label, executed, reward) = match k % 20 {
            0 | 1 => (CREDIT_LABEL_A, CREDIT_LABEL_A, 1.0),
            2..=10 => (CREDIT_LABEL_A, CREDIT_EXECUTED_C, 0.0),
            _ => (CREDIT_LABEL_B, CREDIT_LABEL_B, 0.6),
        };
        eps.push(Episode {
            obs: StateBatch {
                features: (0..2 * dim).map(|_| standard_normal(&mut rng)).collect(),
                measurements: vec![0.0; 2],
                ..Default::default()
            },
            actions: label.to_vec(),
            executed: executed.to_vec(),
            rewards: vec![reward],
            terminal: true,
            timeout: false,
        });
    }
    let spec = DataSpec {
        state: StateKind::Features { dim },
        measurement_dim: 1,
    };
    let data = InMemoryDataset::new(spec, eps);
    let mut learner = make(&data, 7)?;
    crate::fit(
        learner.as_mut(),
        &data,
        None,
        &mut agent_rng(8),
        steps,
        64,
        steps,
        "credit",
        &mut |_| {},
    )?;
    let probe = StateBatch {
        features: (0..256 * dim).map(|_| standard_normal(&mut rng)).collect(),
        measurements: vec![0.0; 256],
        ..Default::default()
    };
    let a = learner.act(&probe, 256)?.to_vec2::<f32>()?;
    let steer = a.iter().map(|r| r[0] as f64).sum::<f64>() / a.len() as f64;
    let (sa, sb) = (CREDIT_LABEL_A[0] as f64, CREDIT_LABEL_B[0] as f64);
    Ok((steer - sb) / (sa - sb))
}
