//! The planners' state input: a [`Featuriser`] (BEV encoder + measurement MLP with its
//! measurement [`Normaliser`]), its pre-training for the `default` preset, the
//! [`CachedFeatures`] source that serves its frozen features, and [`StateInput`], which every
//! flat agent uses to turn a batch of states into features.
//!
//! # The two presets (DESIGN §9)
//!
//! - **`paper`**: the source serves BEV rasters ([`StateKind::Bev`]); the agent builds its own
//!   [`Featuriser`] and trains it end to end ([`StateInput::EndToEnd`]).
//! - **`default`**: [`pretrain_featuriser`] trains one encoder per dataset, it is frozen, and
//!   [`CachedFeatures::build`] encodes every state once; every planner then trains on the same
//!   cached features ([`StateInput::Cached`]) and its policy runs the frozen encoder, then its
//!   head, at evaluation ([`crate::policy::FlatPolicy`]).
//!
//! # Pre-training objective
//!
//! ```text
//! L = MSE(tanh(h_a(f(s))), a_label) + reward_weight · MSE(h_r([f(s), a]), r̃)
//!     + hazard_weight · MSE(σ(h_z(f(s))), z(s))
//! ```
//!
//! where
//! a_label is the expert's noise-free action, r̃ the reward standardised by its dataset mean
//! and std (fitted on a seeded sample of transitions), z(s) the route hazards of the state's
//! own BEV ([`sim::bev::route_hazards`]: how close the nearest vehicle, walker, red or yellow
//! stop line and green stop line on the drawn route ahead are), and h_a, h_r, h_z small MLP
//! heads that are thrown away afterwards.
//!
//! Why: behaviour cloning of the label makes the feature keep exactly what drives the expert
//! (route geometry, lights, signs, the vehicles and walkers ahead, speed), and it is the
//! cheapest supervised signal the dataset has. A feature trained on the action alone could
//! drop what value-based planners (CQL, IQL, the hierarchical agents) need but the expert's
//! action does not show, so the reward of (s, a) is predicted as well: Roach's reward depends
//! on speed against the target speed, lateral offset and hazards, which the feature must then
//! encode. Pixel reconstruction was rejected (the BEV is mostly static layout, and an image
//! decoder costs more than the encoder); contrastive objectives need augmentations that a
//! metric ego-centric raster does not have.
//!
//! The hazard term is self-supervised (z is read back from the input, nothing privileged), and
//! it is there because the action term alone left the stop decision weak: a stop line is two
//! pixels at 64 px whose value (80 / 170 / 255) is all that tells green from red, it decides
//! the action in a few per cent of the frames, and a planner cloned on features trained
//! without z braked at red lights with a fraction of the expert's force (the average of a stop
//! and a go). With z, BC's red-light runs in the training town fell from 45 to 22 over 72
//! episodes and its driving score rose from 55.0 to 60.4 (three training seeds), but only with
//! twice the steps: at the old 10,000 the two terms shared too few updates, the action error
//! rose and BC stood at green lights (measurements in `benchmark/presets/default.toml`).
//!
//! The bias this gives (the features favour
//! imitation) is shared by every planner, as the paper's "same state input for all" asks.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use candle_core::{backprop::GradStore, Device, Module, Result, Tensor};
use candle_nn::VarMap;
use sim::bev::{route_hazards, HAZARD_KINDS};

use crate::algorithm::{Metrics, ProgressFn};
use crate::data::{BatchSource, DataSpec, Episode, InMemoryDataset, StateBatch, StateKind};
use crate::encoder::{EncoderConfig, StateEncoder};
use crate::nn::{Activation, Mlp, ParamBuilder};
use crate::obs::{Normaliser, Observation};
use crate::optim::{Adam, AdamConfig};
use crate::rng::sample_indices;
use crate::rng::{agent_rng, derive_seed};

/// A BEV encoder + measurement MLP with the normaliser of its measurement input: states →
/// features f(s). Its weights live in their own [`VarMap`].
#[derive(Clone)]
pub struct Featuriser {
    config: EncoderConfig,
    normaliser: Normaliser,
    varmap: VarMap,
    net: StateEncoder,
}

/// What `encoder.json` holds beside `encoder.safetensors`.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FeaturiserFile {
    config: EncoderConfig,
    normaliser: Normaliser,
}

impl Featuriser {
    /// A new encoder of `config`, weights drawn from `seed`.
    pub fn new(config: &EncoderConfig, normaliser: Normaliser, seed: u64) -> Result<Self> {
        Self::build(config, normaliser, seed, None)
    }

    /// [`Featuriser::new`], creating at most `budget` weight values when given.
    fn build(
        config: &EncoderConfig,
        normaliser: Normaliser,
        seed: u64,
        budget: Option<usize>,
    ) -> Result<Self> {
        check_encoder_config(config)?;
        if normaliser.dim() != config.measurement_dim {
            candle_core::bail!(
                "normaliser of {} dims for an encoder reading {} measurements",
                normaliser.dim(),
                config.measurement_dim
            );
        }
        let varmap = VarMap::new();
        let mut pb = ParamBuilder::new(&varmap, agent_rng(seed), &Device::Cpu);
        if let Some(b) = budget {
            pb = pb.with_budget(b);
        }
        let net = StateEncoder::new(&pb.pp("encoder"), config)?;
        Ok(Self {
            config: config.clone(),
            normaliser,
            varmap,
            net,
        })
    }

    /// A new encoder for the BEV source `data`: `base` with the source's channels, size and
    /// measurement length, and the source's measurement normaliser.
    pub fn for_source(base: &EncoderConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let spec = data.spec();
        let StateKind::Bev { channels, size } = spec.state else {
            candle_core::bail!("an encoder needs a BEV source, this one serves features");
        };
        let config = EncoderConfig {
            channels,
            size,
            measurement_dim: spec.measurement_dim,
            ..base.clone()
        };
        Self::new(&config, data.measurement_normaliser(), seed)
    }

    /// The encoder's shape.
    pub fn config(&self) -> &EncoderConfig {
        &self.config
    }

    /// The measurement normaliser.
    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    /// The weights.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Width F of f(s).
    pub fn feature_dim(&self) -> usize {
        self.config.feature
    }

    /// f(s) of `n` states, (n, F), differentiable in the encoder's weights.
    pub fn forward(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        // Normalise all M entries (the normaliser was fitted on them), then keep the selected
        // ones; `select_measurements` checks that there are n rows of M.
        let mut rows = states.measurements.clone();
        self.normaliser.apply_in_place(&mut rows);
        let rows = self.config.select_measurements(&rows, n)?;
        let meas = Tensor::from_vec(rows, (n, self.config.measurement_width()), &Device::Cpu)?;
        self.net.forward_u8(&states.bev, &meas)
    }

    /// f(s) of `n` states with no gradient (a frozen encoder).
    pub fn encode(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        Ok(self.forward(states, n)?.detach())
    }

    /// f(s) of observations, one row each (evaluation batches episodes run in lockstep).
    pub fn encode_observations(&self, obs: &[Observation]) -> Result<Tensor> {
        let mut s = StateBatch::default();
        for o in obs {
            s.bev.extend_from_slice(&o.bev);
            s.measurements.extend_from_slice(&o.measurements);
        }
        self.encode(&s, obs.len())
    }

    /// Writes `encoder.json` (config + normaliser) and `encoder.safetensors` into `dir`.
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let file = FeaturiserFile {
            config: self.config.clone(),
            normaliser: self.normaliser.clone(),
        };
        std::fs::write(
            dir.join("encoder.json"),
            serde_json::to_string_pretty(&file)? + "\n",
        )?;
        self.varmap.save(dir.join("encoder.safetensors"))?;
        Ok(())
    }

    /// Reads a featuriser written by [`Featuriser::save`]. The config and normaliser are
    /// checked (shapes within limits; one finite std ≥ [`crate::obs::MIN_STD`] per finite
    /// mean), the network may not ask for more values than `encoder.safetensors` holds, and
    /// every weight must be finite; errors name the file.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join("encoder.json");
        let file: FeaturiserFile = crate::checkpoint::read_json(&path)?;
        check_normaliser(&file.normaliser)
            .with_context(|| format!("{}: normaliser", path.display()))?;
        let weights = dir.join("encoder.safetensors");
        let budget = crate::checkpoint::weight_budget(&weights)?;
        let mut f =
            Self::build(&file.config, file.normaliser, 0, Some(budget)).with_context(|| {
                format!(
                    "building the encoder of {} for {}",
                    path.display(),
                    weights.display()
                )
            })?;
        crate::checkpoint::load_varmap(&mut f.varmap, &weights)?;
        Ok(f)
    }
}

/// The largest BEV side an encoder may read [px] (the paper's is 192).
pub const MAX_BEV_SIZE: usize = 2048;
/// The most 2×2 merges (entries of `widths` after the stem).
pub const MAX_MERGES: usize = 8;
/// The most channels an encoder may read.
pub const MAX_CHANNELS: usize = 1024;
/// The widest layer an encoder may have (keeps the layer arithmetic far from overflow).
pub const MAX_WIDTH: usize = 1 << 20;

/// Checks what [`StateEncoder::new`] takes on trust: no zero widths, a BEV size and merge
/// count within limits (the token layout is sized by them before any weight), a patch that
/// fits. Called for every new or loaded encoder.
fn check_encoder_config(c: &EncoderConfig) -> Result<()> {
    let fail = |key: &str, what: String| candle_core::bail!("encoder config: {key}: {what}");
    if c.channels == 0 || c.channels > MAX_CHANNELS {
        return fail(
            "channels",
            format!("{} is not in 1..={MAX_CHANNELS}", c.channels),
        );
    }
    if c.size == 0 || c.size > MAX_BEV_SIZE {
        return fail("size", format!("{} is not in 1..={MAX_BEV_SIZE}", c.size));
    }
    if c.patch == 0 || c.patch > c.size {
        return fail(
            "patch",
            format!("{} is not in 1..=size ({})", c.patch, c.size),
        );
    }
    if c.widths.is_empty() || c.widths.len() > MAX_MERGES + 1 {
        return fail(
            "widths",
            format!(
                "{} entries; the stem and up to {MAX_MERGES} merges are needed",
                c.widths.len()
            ),
        );
    }
    if let Some(i) = c.widths.iter().position(|&w| w == 0 || w > MAX_WIDTH) {
        return fail(
            "widths",
            format!("entry {i} = {} is not in 1..={MAX_WIDTH}", c.widths[i]),
        );
    }
    let mut widths = vec![("image_feature", c.image_feature), ("feature", c.feature)];
    if c.measurement_width() > 0 {
        widths.push(("measurement_hidden", c.measurement_hidden));
    }
    for (key, v) in widths {
        if v == 0 || v > MAX_WIDTH {
            return fail(key, format!("{v} is not in 1..={MAX_WIDTH}"));
        }
    }
    Ok(())
}

/// A normaliser read from a file: one std per mean, all finite, std ≥ [`crate::obs::MIN_STD`].
fn check_normaliser(n: &Normaliser) -> anyhow::Result<()> {
    anyhow::ensure!(
        n.mean.len() == n.std.len(),
        "{} means but {} stds",
        n.mean.len(),
        n.std.len()
    );
    if let Some(i) = n.mean.iter().position(|m| !m.is_finite()) {
        anyhow::bail!("mean[{i}] = {} is not finite", n.mean[i]);
    }
    if let Some(i) = n
        .std
        .iter()
        .position(|s| !(s.is_finite() && *s >= crate::obs::MIN_STD))
    {
        anyhow::bail!(
            "std[{i}] = {} is not a finite number ≥ {}",
            n.std[i],
            crate::obs::MIN_STD
        );
    }
    Ok(())
}

/// How [`pretrain_featuriser`] trains the shared encoder (see the module docs).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// The encoder's shape (channels, size and measurement length come from the data).
    pub encoder: EncoderConfig,
    /// Gradient steps (default: 4000).
    pub steps: usize,
    /// Batch size (default: 64, the paper's).
    pub batch: usize,
    /// Adam learning rate (default: 3e-4; our choice for this auxiliary stage, the planners
    /// keep the paper's 1e-4).
    pub lr: f64,
    /// Hidden width of the two throw-away heads (default: 256).
    pub head_hidden: usize,
    /// Weight of the reward-prediction term (default: 1.0; 0 gives pure behaviour cloning).
    pub reward_weight: f64,
    /// Weights of the steer and accel squared errors of the action term (default: [1, 1]).
    pub action_weights: Vec<f64>,
    /// Weight of the route-hazard term (default: 1.0; 0 leaves it out): the squared error of a
    /// sigmoid head predicting [`sim::bev::route_hazards`] of the state's BEV.
    pub hazard_weight: f64,
    /// Transitions sampled to fit the reward's mean and std (default: 2048).
    pub reward_fit_samples: usize,
    /// Metrics are averaged and reported every this many steps (default: 200).
    pub log_every: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderConfig::default(),
            steps: 4000,
            batch: 64,
            lr: 3e-4,
            head_hidden: 256,
            reward_weight: 1.0,
            action_weights: vec![1.0, 1.0],
            hazard_weight: 1.0,
            reward_fit_samples: 2048,
            log_every: 200,
        }
    }
}

/// The pre-training learner: encoder + action head + reward head.
struct Pretrainer {
    featuriser: Featuriser,
    action_head: Mlp,
    reward_head: Mlp,
    hazard_head: Mlp,
    adam: Adam,
    reward_mean: f32,
    reward_std: f32,
    reward_weight: f64,
    action_weights: Vec<f64>,
    hazard_weight: f64,
}

impl Pretrainer {
    /// The route-hazard targets of the batch's BEVs, (n, [`HAZARD_KINDS`]).
    fn hazard_targets(&self, b: &crate::data::TransitionBatch) -> Result<Tensor> {
        let config = sim::bev::BevConfig::new(self.featuriser.config().size);
        let per = sim::bev::CHANNELS * config.pixels();
        let z: Vec<f32> = b
            .obs
            .bev
            .chunks_exact(per)
            .flat_map(|bev| route_hazards(bev, config))
            .collect();
        Tensor::from_vec(z, (b.len, HAZARD_KINDS), &Device::Cpu)
    }
}

impl Pretrainer {
    /// The learner of [`pretrain_featuriser`] for `data` and `config`, with the sampling
    /// generator that follows its set-up (the reward normaliser's sample is drawn from it).
    fn new(
        data: &dyn BatchSource,
        config: &PretrainConfig,
        seed: u64,
    ) -> anyhow::Result<(Self, crate::rng::AgentRng)> {
        anyhow::ensure!(
            config.action_weights.len() == crate::data::ACTION_DIM,
            "pretrain action_weights: {} values, one per action dimension (steer, accel) is needed",
            config.action_weights.len()
        );
        if config.hazard_weight > 0.0 {
            anyhow::ensure!(
                matches!(data.spec().state, StateKind::Bev { channels, size }
                    if channels == sim::bev::CHANNELS && size >= 16),
                "pretrain hazard_weight = {}: the route-hazard targets read the simulator's \
                 {}-channel BEV, this source serves {:?} (set hazard_weight = 0)",
                config.hazard_weight,
                sim::bev::CHANNELS,
                data.spec().state
            );
        }
        let featuriser = Featuriser::for_source(&config.encoder, data, derive_seed(seed, 0))?;
        let heads = VarMap::new();
        let pb = ParamBuilder::new(&heads, agent_rng(derive_seed(seed, 1)), &Device::Cpu);
        let fdim = featuriser.feature_dim();
        let h = config.head_hidden;
        let action_head = Mlp::new(&pb.pp("action"), fdim, &[h], 2, Activation::Relu)?;
        let reward_head = Mlp::new(&pb.pp("reward"), fdim + 2, &[h], 1, Activation::Relu)?;
        let hazard_head = Mlp::new(&pb.pp("hazard"), fdim, &[h], HAZARD_KINDS, Activation::Relu)?;
        let adam = Adam::over(
            &[featuriser.varmap(), &heads],
            AdamConfig {
                lr: config.lr,
                ..Default::default()
            },
        )?;
        let mut rng = agent_rng(derive_seed(seed, 2));
        let sample = data.sample_transitions(&mut rng, config.reward_fit_samples.max(2));
        let rn = Normaliser::fit(&sample.rewards, 1);
        let learner = Pretrainer {
            featuriser,
            action_head,
            reward_head,
            hazard_head,
            adam,
            reward_mean: rn.mean[0],
            reward_std: rn.std[0],
            reward_weight: config.reward_weight,
            action_weights: config.action_weights.clone(),
            hazard_weight: config.hazard_weight,
        };
        Ok((learner, rng))
    }

    /// The targets of the hazard term for batch `b` (None when the term is off).
    fn targets(&self, b: &crate::data::TransitionBatch) -> Result<Option<Tensor>> {
        (self.hazard_weight > 0.0)
            .then(|| self.hazard_targets(b))
            .transpose()
    }

    /// The objective of batch `b` (see the module docs) with the hazard targets `z` of
    /// [`Pretrainer::targets`], and its metrics; no step.
    fn loss(
        &self,
        b: &crate::data::TransitionBatch,
        z: Option<&Tensor>,
    ) -> anyhow::Result<(Tensor, Metrics)> {
        let dev = Device::Cpu;
        let f = self.featuriser.forward(&b.obs, b.len)?;
        let a = b.actions_tensor(&dev)?;
        let pred = self.action_head.forward(&f)?.tanh()?;
        let bc = crate::dist::weighted_mse(&pred, &a, &self.action_weights)?;
        // Per action dimension (steer, accel), for diagnosis; no gradient.
        let per_dim = (pred.detach() - &a)?.sqr()?.mean(0)?.to_vec1::<f32>()?;
        let bc_mse = per_dim.iter().map(|&x| x as f64).sum::<f64>() / per_dim.len() as f64;
        let r = ((b.rewards_tensor(&dev)? - self.reward_mean as f64)? / self.reward_std as f64)?;
        let r_pred = self.reward_head.forward(&Tensor::cat(&[&f, &a], 1)?)?;
        let rw = crate::dist::mse(&r_pred, &r)?;
        let mut loss = (&bc + (&rw * self.reward_weight)?)?;
        let mut m = Metrics::new();
        if let Some(z) = z {
            let z_pred = candle_nn::ops::sigmoid(&self.hazard_head.forward(&f)?)?;
            let hz = crate::dist::mse(&z_pred, z)?;
            m.insert("hazard_mse".into(), hz.to_scalar::<f32>()? as f64);
            loss = (loss + (&hz * self.hazard_weight)?)?;
        }
        m.insert("bc_mse".into(), bc_mse);
        m.insert("bc_mse_steer".into(), per_dim[0] as f64);
        m.insert("bc_mse_accel".into(), per_dim[1] as f64);
        m.insert("reward_mse".into(), rw.to_scalar::<f32>()? as f64);
        m.insert("loss".into(), loss.to_scalar::<f32>()? as f64);
        Ok((loss, m))
    }
}

/// What one half of a pre-training step produced: the gradients of its share of the
/// batch-mean loss, its metrics, and where its time went.
struct HalfStep {
    grads: GradStore,
    metrics: Metrics,
    /// Render, hazard targets, forward, backward.
    times: [Duration; 4],
}

/// Where the time of one [`Pretrainer::step`] went.
#[derive(Default)]
struct StepTimes {
    /// Render, hazard targets, forward, backward, each summed over the two halves.
    stages: [Duration; 4],
    /// The two halves side by side (wall clock).
    halves: Duration,
    /// Summing the halves' gradients.
    grad_sum: Duration,
    /// The Adam step.
    adam: Duration,
}

impl Pretrainer {
    /// The rows `idx` of `data` rendered, their loss scaled by `share` (their part of the
    /// batch) and its gradients.
    fn half_step(
        &self,
        data: &dyn BatchSource,
        idx: &[usize],
        share: f64,
    ) -> anyhow::Result<HalfStep> {
        let t0 = Instant::now();
        let b = data.transitions_without_next(idx);
        let t1 = Instant::now();
        let z = self.targets(&b)?;
        let t2 = Instant::now();
        let (loss, metrics) = self.loss(&b, z.as_ref())?;
        let t3 = Instant::now();
        let grads = (loss * share)?.backward()?;
        let t4 = Instant::now();
        Ok(HalfStep {
            grads,
            metrics,
            times: [t1 - t0, t2 - t1, t3 - t2, t4 - t3],
        })
    }

    /// One gradient step on the rows `idx` of `data`, data-parallel (see the module docs):
    /// the first ⌈n/2⌉ rows and the rest are rendered, forwarded and back-propagated side by
    /// side, each with its share of the batch-mean loss; the second half's gradients are added
    /// to the first's, then Adam steps. The metrics are the halves' weighted by their shares.
    fn step(
        &mut self,
        data: &dyn BatchSource,
        idx: &[usize],
    ) -> anyhow::Result<(Metrics, StepTimes)> {
        let n = idx.len();
        let (first, second) = idx.split_at(n.div_ceil(2));
        let share = |rows: &[usize]| rows.len() as f64 / n as f64;
        let t0 = Instant::now();
        let (a, b) = if second.is_empty() {
            (self.half_step(data, first, 1.0)?, None)
        } else {
            let this = &*self;
            let (a, b) = rayon::join(
                || this.half_step(data, first, share(first)),
                || this.half_step(data, second, share(second)),
            );
            (a?, Some(b?))
        };
        let t1 = Instant::now();
        let mut times = StepTimes {
            halves: t1 - t0,
            stages: a.times,
            ..StepTimes::default()
        };
        let mut grads = a.grads;
        let mut metrics: Metrics = a
            .metrics
            .into_iter()
            .map(|(k, v)| (k, v * share(first)))
            .collect();
        if let Some(b) = b {
            for var in self.adam.vars() {
                let sum = match (grads.get(var), b.grads.get(var)) {
                    (Some(x), Some(y)) => (x + y)?,
                    (None, Some(y)) => y.clone(),
                    _ => continue,
                };
                grads.insert(var, sum);
            }
            for (k, v) in b.metrics {
                *metrics.entry(k).or_insert(0.0) += v * share(second);
            }
            for (sum, t) in times.stages.iter_mut().zip(b.times) {
                *sum += t;
            }
        }
        let t2 = Instant::now();
        self.adam.step(&grads)?;
        times.grad_sum = t2 - t1;
        times.adam = t2.elapsed();
        Ok((metrics, times))
    }
}

/// Pre-trains one encoder on the BEV source `data` (objective in the module docs) and returns
/// it, to be frozen, with the final metrics.
pub fn pretrain_featuriser(
    data: &dyn BatchSource,
    config: &PretrainConfig,
    seed: u64,
    progress: &mut ProgressFn<'_>,
) -> anyhow::Result<(Featuriser, Metrics)> {
    pretrain_featuriser_validated(data, None, config, seed, progress)
}

/// [`pretrain_featuriser`] with the three heads' losses on the held-out BEV source
/// `validation` at every log step (`val_bc_mse`, `val_reward_mse`, `val_hazard_mse`,
/// `val_loss`; see [`crate::validation`]). The validation never changes the trained bits.
pub fn pretrain_featuriser_validated(
    data: &dyn BatchSource,
    validation: Option<&dyn BatchSource>,
    config: &PretrainConfig,
    seed: u64,
    progress: &mut ProgressFn<'_>,
) -> anyhow::Result<(Featuriser, Metrics)> {
    let (mut learner, mut rng) = Pretrainer::new(data, config, seed)?;
    let validation = validation.map(crate::validation::ValidationSet::new);
    let validate = validation.as_ref().map(|v| {
        move |l: &Pretrainer| {
            v.mean_over_states(&mut |b, _| {
                let z = l.targets(b)?;
                Ok(l.loss(b, z.as_ref())?.1)
            })
        }
    });
    let (metrics, _) = crate::train::run_learner_updates(
        &mut learner,
        config.steps,
        config.log_every,
        "encoder",
        progress,
        &mut |l| {
            let idx = sample_indices(&mut rng, data.len(), config.batch);
            Ok(l.step(data, &idx)?.0)
        },
        validate
            .as_ref()
            .map(|f| f as &dyn Fn(&Pretrainer) -> anyhow::Result<Metrics>),
    )?;
    Ok((learner.featuriser, metrics))
}

/// Where the time of one step of [`pretrain_featuriser`] goes (see [`pretrain_step_profile`]),
/// mean milliseconds per step over the timed steps. The step runs its two half-batches side
/// by side, so the stages of the halves (`sample_ms` … `backward_ms`, each the sum over both
/// halves, i.e. CPU time) add up to more than `halves_ms`, their wall clock.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PretrainProfile {
    /// Timed steps (after the warm-up).
    pub steps: usize,
    /// Transitions per step.
    pub batch: usize,
    /// The whole step (wall clock): `indices_ms + halves_ms + grad_sum_ms + adam_ms`.
    pub step_ms: f64,
    /// Images (transitions) per second over the timed steps.
    pub images_per_sec: f64,
    /// Drawing the batch's indices.
    pub indices_ms: f64,
    /// Per half, the states' BEVs rendered from the dataset, actions and rewards.
    pub sample_ms: f64,
    /// The hazard term's targets read from the halves' BEVs (0 when the term is off).
    pub targets_ms: f64,
    /// The forward passes: u8 → tokens, encoder, three heads, the losses and their metrics.
    pub forward_ms: f64,
    /// `backward` of the halves' losses.
    pub backward_ms: f64,
    /// The two halves (render to backward) side by side, wall clock.
    pub halves_ms: f64,
    /// Adding the second half's gradients to the first's.
    pub grad_sum_ms: f64,
    /// The Adam step over the encoder and the heads.
    pub adam_ms: f64,
    /// Trainable parameters (encoder and heads).
    pub parameters: usize,
}

/// Times the steps of [`pretrain_featuriser`] on `data` with `config` itself (its encoder,
/// heads, batch, targets and optimiser; the same code as the real step, cut into its stages):
/// `warmup` untimed then `steps` timed steps from `seed`.
pub fn pretrain_step_profile(
    data: &dyn BatchSource,
    config: &PretrainConfig,
    seed: u64,
    warmup: usize,
    steps: usize,
) -> anyhow::Result<PretrainProfile> {
    let (mut learner, mut rng) = Pretrainer::new(data, config, seed)?;
    let parameters = learner.adam.vars().map(|v| v.elem_count()).sum();
    // Indices, render, targets, forward, backward, halves, gradient sum, Adam.
    let mut sums = [Duration::ZERO; 8];
    for i in 0..warmup + steps {
        let t0 = Instant::now();
        let idx = sample_indices(&mut rng, data.len(), config.batch);
        let t1 = Instant::now();
        let (_, t) = learner.step(data, &idx)?;
        if i >= warmup {
            let parts = [
                t1 - t0,
                t.stages[0],
                t.stages[1],
                t.stages[2],
                t.stages[3],
                t.halves,
                t.grad_sum,
                t.adam,
            ];
            for (s, p) in sums.iter_mut().zip(parts) {
                *s += p;
            }
        }
    }
    let ms = |d: Duration| 1e3 * d.as_secs_f64() / steps.max(1) as f64;
    let (indices, halves, grad_sum, adam) = (ms(sums[0]), ms(sums[5]), ms(sums[6]), ms(sums[7]));
    let step_ms = indices + halves + grad_sum + adam;
    Ok(PretrainProfile {
        steps,
        batch: config.batch,
        step_ms,
        images_per_sec: 1e3 * config.batch as f64 / step_ms.max(1e-12),
        indices_ms: indices,
        sample_ms: ms(sums[1]),
        targets_ms: ms(sums[2]),
        forward_ms: ms(sums[3]),
        backward_ms: ms(sums[4]),
        halves_ms: halves,
        grad_sum_ms: grad_sum,
        adam_ms: adam,
        parameters,
    })
}

/// A feature source: every state of a BEV source encoded once by a frozen [`Featuriser`]
/// (raw measurements kept beside the features), in the source's order. It hands its encoder
/// to the agents ([`BatchSource::frozen_encoder`]) so their policies run it at evaluation.
pub struct CachedFeatures {
    featuriser: Featuriser,
    data: InMemoryDataset,
}

impl CachedFeatures {
    /// Encodes every state of `source` with `featuriser`, `chunk` states a forward pass.
    pub fn build(
        source: &dyn BatchSource,
        featuriser: Featuriser,
        chunk: usize,
    ) -> anyhow::Result<Self> {
        Self::build_with_progress(source, featuriser, chunk, &mut |_, _| {})
    }

    /// [`CachedFeatures::build`], telling `progress` (states encoded, states in all) after
    /// every episode.
    pub fn build_with_progress(
        source: &dyn BatchSource,
        featuriser: Featuriser,
        chunk: usize,
        progress: &mut dyn FnMut(usize, usize),
    ) -> anyhow::Result<Self> {
        let chunk = chunk.max(1);
        if !matches!(source.spec().state, StateKind::Bev { .. }) {
            anyhow::bail!("CachedFeatures encodes a BEV source, this one already serves features");
        }
        let spec = DataSpec {
            state: StateKind::Features {
                dim: featuriser.feature_dim(),
            },
            measurement_dim: source.spec().measurement_dim,
        };
        let mut episodes = Vec::new();
        let all = source.episodes();
        let total: usize = all.iter().map(|r| r.len() + 1).sum();
        let mut done = 0;
        for range in all {
            done += range.len() + 1;
            let mut ep = Episode::default();
            let idx: Vec<usize> = range.clone().collect();
            for (k, part) in idx.chunks(chunk).enumerate() {
                let b = source.transitions_without_next(part);
                let f = featuriser.encode(&b.obs, b.len)?;
                ep.obs.features.extend(f.flatten_all()?.to_vec1::<f32>()?);
                ep.obs.measurements.extend_from_slice(&b.obs.measurements);
                ep.actions.extend_from_slice(&b.actions);
                ep.executed.extend_from_slice(&b.executed);
                ep.rewards.extend_from_slice(&b.rewards);
                if (k + 1) * chunk >= idx.len() {
                    // The observation after the final step.
                    let last = b.len - 1;
                    let next = source.transitions(&part[last..]).next_obs;
                    let f = featuriser.encode(&next, 1)?;
                    ep.obs.features.extend(f.flatten_all()?.to_vec1::<f32>()?);
                    ep.obs.measurements.extend_from_slice(&next.measurements);
                    ep.terminal = b.terminals[last] > 0.5;
                    ep.timeout = b.timeouts[last] > 0.5;
                }
            }
            episodes.push(ep);
            progress(done, total);
        }
        Ok(Self {
            featuriser,
            data: InMemoryDataset::new(spec, episodes),
        })
    }

    /// The frozen encoder.
    pub fn featuriser(&self) -> &Featuriser {
        &self.featuriser
    }
}

impl BatchSource for CachedFeatures {
    fn spec(&self) -> DataSpec {
        self.data.spec()
    }
    fn len(&self) -> usize {
        self.data.len()
    }
    fn episodes(&self) -> Vec<std::ops::Range<usize>> {
        self.data.episodes()
    }
    fn transitions(&self, indices: &[usize]) -> crate::data::TransitionBatch {
        self.data.transitions(indices)
    }
    fn transitions_without_next(&self, indices: &[usize]) -> crate::data::TransitionBatch {
        self.data.transitions_without_next(indices)
    }
    fn num_windows(&self, c: usize) -> usize {
        self.data.num_windows(c)
    }
    fn windows(&self, indices: &[usize], c: usize) -> crate::data::WindowBatch {
        self.data.windows(indices, c)
    }
    fn all_measurements(&self) -> Vec<f32> {
        self.data.all_measurements()
    }
    fn rewards(&self) -> Vec<f32> {
        self.data.rewards()
    }
    fn frozen_encoder(&self) -> Option<&Featuriser> {
        Some(&self.featuriser)
    }
}

/// How an agent turns a batch of states into features during training.
#[derive(Clone)]
pub enum StateInput {
    /// Cached features (`default` preset), with the frozen encoder that made them when the
    /// source has one (a policy needs it to act on observations).
    Cached {
        /// Feature width F.
        dim: usize,
        /// The source's frozen encoder.
        featuriser: Option<Featuriser>,
    },
    /// The agent's own encoder, trained end to end (`paper` preset).
    EndToEnd(Featuriser),
}

impl StateInput {
    /// The input for `data`: cached features as they are, or a new encoder (`encoder` with the
    /// source's shapes, weights from `seed`) for a BEV source.
    pub fn for_source(data: &dyn BatchSource, encoder: &EncoderConfig, seed: u64) -> Result<Self> {
        match data.spec().state {
            StateKind::Features { dim } => Ok(StateInput::Cached {
                dim,
                featuriser: data.frozen_encoder().cloned(),
            }),
            StateKind::Bev { .. } => Ok(StateInput::EndToEnd(Featuriser::for_source(
                encoder, data, seed,
            )?)),
        }
    }

    /// Feature width F.
    pub fn dim(&self) -> usize {
        match self {
            StateInput::Cached { dim, .. } => *dim,
            StateInput::EndToEnd(f) => f.feature_dim(),
        }
    }

    /// f(s) of `n` states, (n, F): differentiable in the encoder when it is trained end to end.
    pub fn features(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        match self {
            StateInput::Cached { .. } => states.features_tensor(n, &Device::Cpu),
            StateInput::EndToEnd(f) => f.forward(states, n),
        }
    }

    /// The encoder's weights when they are trained (end to end), else `None`.
    pub fn trainable(&self) -> Option<&VarMap> {
        match self {
            StateInput::Cached { .. } => None,
            StateInput::EndToEnd(f) => Some(f.varmap()),
        }
    }

    /// Adam at learning rate `lr` over `maps` followed by the encoder's weights when they are
    /// trained: the optimiser of the loss that trains the encoder end to end.
    pub fn adam_with_encoder(&self, maps: &[&VarMap], lr: f64) -> anyhow::Result<crate::Adam> {
        let mut all = maps.to_vec();
        all.extend(self.trainable());
        Ok(crate::Adam::with_lr(&all, lr)?)
    }

    /// A learner's named weight maps: `named`, then `("encoder", …)` when the encoder is
    /// trained ([`crate::Learner::varmaps`]).
    pub fn with_encoder<'a>(
        &'a self,
        mut named: Vec<(&'a str, &'a VarMap)>,
    ) -> Vec<(&'a str, &'a VarMap)> {
        named.extend(self.trainable().map(|m| ("encoder", m)));
        named
    }

    /// The encoder a policy runs at evaluation.
    pub fn featuriser(&self) -> anyhow::Result<Featuriser> {
        match self {
            StateInput::Cached { featuriser, .. } => featuriser.clone().context(
                "this feature source has no frozen encoder: train on BEV rasters or on \
                 CachedFeatures so the policy can act on observations",
            ),
            StateInput::EndToEnd(f) => Ok(f.clone()),
        }
    }
}
