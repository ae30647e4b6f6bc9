//! HsO-VP's skill model (paper §IV-C, eq. 2–3, Fig. 3): the two-branch VAE.
//!
//! - **Sequence encoder**: a per-step state MLP (ReLU), concatenated with aₜ, a bidirectional
//!   GRU; its summary h = concat(h_fwd at t = c−1, h_bwd at t = 0).
//! - **Discrete branch** q(y|τ): a linear head on h → K option logits; y is drawn by
//!   Gumbel-softmax at temperature 0.1, the **soft** sample by default ("approximately
//!   one-hot", the paper's words; straight-through is `straight_through = true`), optionally
//!   annealed from `temperature_start`.
//!
//!   Measured on the synthetic skill task (four primitives, 6 options, 2000 updates,
//!   `tests/skills.rs`): at the paper's β_z = 0.01 the options collapse to two (stop / the
//!   rest, purity 0.55), whatever the temperature (0.1, 0.5, 1, annealed 1 → 0.1) or soft /
//!   straight-through; the continuous branch alone carries the skill. With β_z = 1 they
//!   separate: purity 1.0 at a constant temperature 1, 0.78 annealed 1 → 0.1. At τ = 0.1
//!   the Gumbel noise, not the logits, decides the sample, and with little KL pressure on z
//!   one head can encode everything. The paper's values stay the defaults; the leaderboard's
//!   skill diagnostics say what they do on driving data.
//! - **Continuous branch** q(z|τ, y): K Gaussian heads on h ("K-ensembled FC layers", one
//!   matmul), gated by y: (μ, log σ) = Σ_k y_k (μ_k, log σ_k) (identical to gating σ for a
//!   hard y).
//! - **Priors** p(y|s₀), p(z|s₀, y): the same heads on an MLP of the single-step state f(s₀)
//!   ("the same architecture as sequence encoders except that we remove the GRU"), gated by
//!   the posterior's y sample (the KL compares the same option, eq. 3).
//! - **Decoder** π_l(a|s, z): [`SkillDecoder`], a GRU over concat(f(sₜ), z), Gaussian.
//! - **Loss** (eq. 3): −Σₜ log π_l(aₜ|sₜ, z) + β_y KL_cat(q(y|τ) ‖ p(y|s₀)) + β_z KL(q(z|τ, y) ‖
//!   p(z|s₀, y)), the categorical KL between the logits' distributions (not the sample), both
//!   averaged over windows; log σ clamped to [−10, 2] in every latent head.
//!
//! Relabelling is deterministic (algorithms.md §9.3's variant): y* = argmax q(y|τ) and z =
//! μ_{y*}(h), the same hard rule the high level acts with.
//!
//! **Held-out validation** ([`SkillLearner`]'s `validate`): on held-out windows, eq. 3's terms
//! as training computes them (`skill_nll`, `skill_kl_y`, `skill_kl_z`, and `skill_loss`, the
//! objective; training logs the same names), with the Gumbel and Gaussian noise drawn from a
//! generator seeded with a constant of its own, at the temperature of the last update; and
//! the decoder's action error with the relabelling latent (y*, μ_{y*}), `skill_action_mse`.

use agent_core::candle_core::{Device, Module, Tensor, D};
use agent_core::candle_nn::VarMap;
use agent_core::nn::{Linear, StackedGru};
use agent_core::rng::{derive_seed, gumbel_tensor, normal_tensor};
use agent_core::skills::{gaussian_split, window_actions_tensor, window_features, SkillDecoder};
use agent_core::train::scalar;
use agent_core::validation::ValidationSet;
use agent_core::{
    agent_rng, ActionSource, Activation, Adam, AgentRng, BatchSource, EncoderConfig, Metrics, Mlp,
    ParamBuilder, StateInput, WindowBatch, WindowLearner,
};
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The range of every latent head's log σ.
pub const LATENT_LOG_STD_RANGE: (f32, f32) = (-10.0, 2.0);

/// The seed of the held-out ELBO's noise (Gumbel and ε; [`SkillLearner`]'s `validate`): a
/// constant, so every log step and every training seed score the same draw, never the
/// training generator.
const VALIDATION_NOISE_SEED: u64 = 0x6873_6f76_702d_7661;

/// The skill model's hyperparameters (paper §V-A where it gives them; see the crate docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkillConfig {
    /// Skill length c (default: 10, the paper's).
    pub skill_len: usize,
    /// Discrete options K (default: 6, the paper's).
    pub options: usize,
    /// Continuous skill width d_z (default: 8; the paper gives none, OPAL's).
    pub latent_dim: usize,
    /// GRU units (default: 256; the paper gives none).
    pub gru_hidden: usize,
    /// Bidirectional GRU layers of the sequence encoder (default: 1, Fig. 3's one bi-GRU).
    pub encoder_layers: usize,
    /// Hidden widths of the per-step state MLP and the priors' trunk (default: [256, 256]).
    pub hidden: Vec<usize>,
    /// Gumbel-softmax temperature at the end of training (default: 0.1, the paper's).
    pub temperature: f64,
    /// Temperature at the start, annealed exponentially to `temperature` over `steps`
    /// (default: 0.1, the paper's constant temperature).
    pub temperature_start: f64,
    /// Straight-through Gumbel-softmax (a hard one-hot forward) instead of the soft sample
    /// (default: false; see the module docs).
    pub straight_through: bool,
    /// KL weight of the options β_y (default: 0.01, the paper's).
    pub beta_y: f64,
    /// KL weight of the continuous skill β_z (default: 0.01, the paper's).
    pub beta_z: f64,
    /// Adam learning rate (default: 1e-4, the paper's).
    pub lr: f64,
    /// Gradient updates (default: 5000; the paper's 1000 epochs in the `paper` preset).
    pub steps: usize,
    /// Windows per update (default: 64, the paper's).
    pub batch: usize,
    /// Which action the decoder reconstructs (default: label).
    pub imitate: ActionSource,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end on BEV data (`paper` preset).
    pub encoder: EncoderConfig,
}

impl Default for SkillConfig {
    fn default() -> Self {
        Self {
            skill_len: agent_core::skills::SKILL_LEN,
            options: 6,
            latent_dim: 8,
            gru_hidden: 256,
            encoder_layers: 1,
            hidden: vec![256, 256],
            temperature: 0.1,
            temperature_start: 0.1,
            straight_through: false,
            beta_y: 0.01,
            beta_z: 0.01,
            lr: 1e-4,
            steps: 5000,
            batch: 64,
            imitate: ActionSource::Label,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

/// K option logits and K Gaussian heads (n, K, 2d) of one side (posterior or prior).
#[derive(Clone, Debug)]
pub struct Branches {
    /// Option logits (n, K).
    pub logits: Tensor,
    /// Every option's (μ, log σ) before gating, (n, K, 2d).
    pub heads: Tensor,
}

/// The two-branch VAE's networks (one map, `skills.safetensors`).
#[derive(Clone, Debug)]
pub struct TwoBranchNets {
    state_mlp: Mlp,
    encoder: StackedGru,
    option_head: Linear,
    z_heads: Linear,
    prior_trunk: Mlp,
    prior_option: Linear,
    prior_z: Linear,
    decoder: SkillDecoder,
    options: usize,
    latent_dim: usize,
    gru_hidden: usize,
}

impl TwoBranchNets {
    /// The networks of `cfg` for features of width `fdim`.
    pub fn new(pb: &ParamBuilder, fdim: usize, cfg: &SkillConfig) -> Result<Self> {
        anyhow::ensure!(
            cfg.options >= 1
                && cfg.latent_dim >= 1
                && cfg.gru_hidden >= 1
                && !cfg.hidden.is_empty(),
            "options, latent_dim and gru_hidden must be at least 1 and hidden not empty"
        );
        let (k, d, h) = (cfg.options, cfg.latent_dim, cfg.gru_hidden);
        let (inner, last) = cfg.hidden.split_at(cfg.hidden.len() - 1);
        let emb = last[0];
        Ok(Self {
            state_mlp: Mlp::new(&pb.pp("state_mlp"), fdim, inner, emb, Activation::Relu)?,
            encoder: StackedGru::new(&pb.pp("encoder"), emb + 2, h, cfg.encoder_layers, true)?,
            option_head: Linear::new(&pb.pp("option_head"), 2 * h, k)?,
            z_heads: Linear::new(&pb.pp("z_heads"), 2 * h, k * 2 * d)?,
            prior_trunk: Mlp::new(&pb.pp("prior_trunk"), fdim, inner, emb, Activation::Relu)?,
            prior_option: Linear::new(&pb.pp("prior_option"), emb, k)?,
            prior_z: Linear::new(&pb.pp("prior_z"), emb, k * 2 * d)?,
            decoder: SkillDecoder::new(pb, fdim, d, h)?,
            options: k,
            latent_dim: d,
            gru_hidden: h,
        })
    }

    /// K options, d_z.
    pub fn shape(&self) -> (usize, usize) {
        (self.options, self.latent_dim)
    }

    /// The decoder.
    pub fn decoder(&self) -> &SkillDecoder {
        &self.decoder
    }

    /// q(y|τ) and the K heads of q(z|τ, ·) of windows: features (n, c, F), actions (n, c, 2).
    pub fn posterior(&self, f: &Tensor, a: &Tensor) -> agent_core::candle_core::Result<Branches> {
        let (n, c, _) = f.dims3()?;
        let emb = self.state_mlp.forward(f)?.relu()?;
        let seq = self.encoder.seq(&Tensor::cat(&[&emb, a], 2)?)?;
        let h = self.gru_hidden;
        let fwd = seq.narrow(1, c - 1, 1)?.squeeze(1)?.narrow(1, 0, h)?;
        let bwd = seq.narrow(1, 0, 1)?.squeeze(1)?.narrow(1, h, h)?;
        let summary = Tensor::cat(&[fwd, bwd], 1)?;
        Ok(Branches {
            logits: self.option_head.forward(&summary)?,
            heads: self.z_heads.forward(&summary)?.reshape((
                n,
                self.options,
                2 * self.latent_dim,
            ))?,
        })
    }

    /// p(y|s₀) and the K heads of p(z|s₀, ·) of states (n, F).
    pub fn prior(&self, f0: &Tensor) -> agent_core::candle_core::Result<Branches> {
        let n = f0.dim(0)?;
        let t = self.prior_trunk.forward(f0)?.relu()?;
        Ok(Branches {
            logits: self.prior_option.forward(&t)?,
            heads: self
                .prior_z
                .forward(&t)?
                .reshape((n, self.options, 2 * self.latent_dim))?,
        })
    }

    /// (μ, log σ) of the heads gated by options `y` (n, K): Σ_k y_k heads_k.
    pub fn gate(
        &self,
        heads: &Tensor,
        y: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Tensor)> {
        let mixed = heads.broadcast_mul(&y.unsqueeze(2)?)?.sum(1)?;
        gaussian_split(&mixed, self.latent_dim, LATENT_LOG_STD_RANGE)
    }

    /// The deterministic relabel of windows: (option y* = argmax q(y|τ) as an index, z =
    /// μ_{y*}), each row.
    pub fn relabel(
        &self,
        f: &Tensor,
        a: &Tensor,
    ) -> agent_core::candle_core::Result<(Vec<u32>, Tensor)> {
        let q = self.posterior(f, a)?;
        let y = agent_core::dist::one_hot_argmax(&q.logits)?;
        let (mu, _) = self.gate(&q.heads, &y)?;
        Ok((
            q.logits.argmax(D::Minus1)?.to_vec1::<u32>()?,
            mu.contiguous()?,
        ))
    }
}

/// The skill model's learner.
pub struct SkillLearner {
    config: SkillConfig,
    input: StateInput,
    vm: VarMap,
    nets: TwoBranchNets,
    adam: Adam,
    rng: AgentRng,
    step: usize,
}

impl SkillLearner {
    /// A fresh model for `data`, weights and noise from `seed`.
    pub fn new(config: &SkillConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 10))?;
        let vm = VarMap::new();
        let pb = ParamBuilder::new(&vm, agent_rng(derive_seed(seed, 11)), &Device::Cpu);
        let nets = TwoBranchNets::new(&pb, input.dim(), config)?;
        Ok(Self {
            adam: input.adam_with_encoder(&[&vm], config.lr)?,
            config: config.clone(),
            input,
            vm,
            nets,
            rng: agent_rng(derive_seed(seed, 12)),
            step: 0,
        })
    }

    /// The networks.
    pub fn nets(&self) -> &TwoBranchNets {
        &self.nets
    }

    /// The weights.
    pub fn weights(&self) -> &VarMap {
        &self.vm
    }

    /// The state input.
    pub fn input(&self) -> &StateInput {
        &self.input
    }

    /// Replaces the state input (a loaded model's own encoder, or its frozen features).
    pub fn set_input(&mut self, input: StateInput) {
        self.input = input;
    }

    /// Which actions the model reconstructs (and its encoder reads).
    pub fn imitate(&self) -> ActionSource {
        self.config.imitate
    }

    /// Features (n, c, F) and actions (n, c, 2) of a window batch.
    pub fn window_inputs(&self, b: &WindowBatch) -> Result<(Tensor, Tensor)> {
        Ok((
            window_features(&self.input, b)?,
            window_actions_tensor(b, self.config.imitate)?,
        ))
    }

    /// The deterministic relabel of windows (see [`TwoBranchNets::relabel`]).
    pub fn relabel(&self, b: &WindowBatch) -> Result<(Vec<u32>, Tensor)> {
        let (f, a) = self.window_inputs(b)?;
        let (y, z) = self.nets.relabel(&f.detach(), &a)?;
        Ok((y, z.detach()))
    }
}

/// The terms of eq. 3 for windows with features `f` (n, c, F) and actions `a` (n, c, 2):
/// y a Gumbel-softmax sample of q(y|τ) at `temperature`, z = μ + σ·ε of the y-gated head,
/// both noises from `rng` (Gumbel first).
struct Elbo {
    /// −Σₜ log π_l(aₜ|sₜ, z), averaged over windows.
    nll: Tensor,
    /// KL_cat(q(y|τ) ‖ p(y|s₀)), averaged over windows.
    kl_y: Tensor,
    /// KL(q(z|τ, y) ‖ p(z|s₀, y)), averaged over windows.
    kl_z: Tensor,
    /// nll + β_y·kl_y + β_z·kl_z.
    loss: Tensor,
    /// The option sample y (n, K).
    y: Tensor,
    /// The decoder's mean action at the sampled z, (n, c, 2).
    mu_a: Tensor,
}

// ALGO LOGIC: the negative ELBO (eq. 3).
fn elbo(
    nets: &TwoBranchNets,
    c: &SkillConfig,
    f: &Tensor,
    a: &Tensor,
    temperature: f64,
    rng: &mut AgentRng,
) -> Result<Elbo> {
    let q = nets.posterior(f, a)?;
    let g = gumbel_tensor(rng, q.logits.shape().clone(), &Device::Cpu)?;
    let y = agent_core::dist::gumbel_softmax(&q.logits, &g, temperature, c.straight_through)?;
    let (mu_q, ls_q) = nets.gate(&q.heads, &y)?;
    let f0 = f.narrow(1, 0, 1)?.squeeze(1)?;
    let p = nets.prior(&f0)?;
    let (mu_p, ls_p) = nets.gate(&p.heads, &y)?;
    let eps = normal_tensor(rng, mu_q.shape().clone(), &Device::Cpu)?;
    let z = (&mu_q + ls_q.exp()?.mul(&eps)?)?;
    let (mu_a, ls_a) = nets.decoder.decode(f, &z)?;
    let nll = agent_core::dist::gaussian_log_prob(a, &mu_a, &ls_a)?
        .sum(1)?
        .mean_all()?
        .neg()?;
    let kl_y = agent_core::dist::categorical_kl(&q.logits, &p.logits)?.mean_all()?;
    let kl_z = agent_core::dist::gaussian_kl(&mu_q, &ls_q, &mu_p, &ls_p)?.mean_all()?;
    let loss = ((&nll + (&kl_y * c.beta_y)?)? + (&kl_z * c.beta_z)?)?;
    Ok(Elbo {
        nll,
        kl_y,
        kl_z,
        loss,
        y,
        mu_a,
    })
}

impl SkillLearner {
    /// The Gumbel-softmax temperature of update `step` (counted from 0): `temperature_start`
    /// annealed exponentially to `temperature` over `steps`.
    pub fn temperature_at(&self, step: usize) -> f64 {
        let c = &self.config;
        let progress = (step as f64 / c.steps.max(1) as f64).min(1.0);
        c.temperature_start * (c.temperature / c.temperature_start).powf(progress)
    }
}

impl WindowLearner for SkillLearner {
    fn update(&mut self, b: &WindowBatch) -> Result<Metrics> {
        let (f, a) = self.window_inputs(b)?;
        let temperature = self.temperature_at(self.step);
        self.step += 1;
        let e = elbo(&self.nets, &self.config, &f, &a, temperature, &mut self.rng)?;
        let grads = e.loss.backward()?;
        self.adam.step(&grads)?;
        // Option usage over the batch (hard y): its entropy falls to 0 when the options
        // collapse to one.
        let usage = e.y.detach().mean(0)?.to_vec1::<f32>()?;
        let entropy: f64 = usage
            .iter()
            .filter(|&&u| u > 0.0)
            .map(|&u| -(u as f64) * (u as f64).ln())
            .sum();
        Ok(Metrics::from([
            ("skill_nll".to_string(), scalar(&e.nll)?),
            ("skill_kl_y".to_string(), scalar(&e.kl_y)?),
            ("skill_kl_z".to_string(), scalar(&e.kl_z)?),
            ("skill_loss".to_string(), scalar(&e.loss)?),
            ("skill_option_entropy".to_string(), entropy),
            ("skill_temperature".to_string(), temperature),
            (
                "skill_action_mse".to_string(),
                scalar(&agent_core::dist::mse(&e.mu_a, &a)?)?,
            ),
        ]))
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![("skills", &self.vm)])
    }

    /// On the held-out windows of length c: eq. 3's terms as training computes them
    /// (`skill_nll`, `skill_kl_y`, `skill_kl_z`, `skill_loss`, the objective) at the last
    /// update's temperature, one y and one z a window with their Gumbel and Gaussian noise
    /// drawn from a generator seeded with a constant of its own (the same draws at every
    /// call, never the training generator: an honest ELBO needs samples of q); and
    /// `skill_action_mse`, the decoder's mean action with the deterministic relabel
    /// (y* = argmax q(y|τ), z = μ_{y*}; no sampling) against the imitated actions: the
    /// reconstruction the high level's skills get (training's metric of that name reads the
    /// sampled z).
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let temperature = self.temperature_at(self.step.saturating_sub(1));
        let mut rng = agent_rng(VALIDATION_NOISE_SEED);
        validation.mean_over_windows(self.config.skill_len, &mut |b| {
            let (f, a) = self.window_inputs(b)?;
            let f = f.detach();
            let e = elbo(&self.nets, &self.config, &f, &a, temperature, &mut rng)?;
            let (_, z) = self.nets.relabel(&f, &a)?;
            let (mu, _) = self.nets.decoder.decode(&f, &z)?;
            Ok(Metrics::from([
                ("skill_nll".to_string(), scalar(&e.nll)?),
                ("skill_kl_y".to_string(), scalar(&e.kl_y)?),
                ("skill_kl_z".to_string(), scalar(&e.kl_z)?),
                ("skill_loss".to_string(), scalar(&e.loss)?),
                (
                    "skill_action_mse".to_string(),
                    scalar(&agent_core::dist::mse(&mu, &a)?)?,
                ),
            ]))
        })
    }
}
