//! # OPAL: offline primitive discovery, with IQL over the latent skills
//!
//! Ajay, Kumar, Agrawal, Levine, Nachum, "OPAL: Offline Primitive Discovery for Accelerating
//! Offline Reinforcement Learning", ICLR 2021 (arXiv 2010.13611); the sizes of the
//! third-party `hij0527/OPAL-PyTorch` (`models/network.py`, `params.py`); algorithms.md §8;
//! HsO-VP §V-A/§V-C (OPAL is its method with a vanilla VAE in place of the two-branch one).
//!
//! **Stage 1, the skill model** (a β-VAE over c-step windows τ of the traffic-free data,
//! HsO-VP §V-A), trained once per training seed and shared by OPAL and OPAL Tran. through the
//! runner's stage cache ([`agent_core::StageStore`]):
//!
//! - encoder q(z|τ): a per-step state MLP (ReLU), concatenated with aₜ, a bidirectional GRU
//!   (`encoder_layers` layers), its summary concat(h_fwd at t = c−1, h_bwd at t = 0) (both
//!   halves have read the whole window; algorithms.md §8.3's pitfall), a linear head → (μ_z,
//!   log σ_z), log σ clamped to [−10, 2];
//! - prior ρ(z|s₀): an MLP → (μ, log σ), trained through the KL, as OPAL's;
//! - decoder π(a|s, z): a GRU over concat(f(sₜ), z) from a zero state, a linear head →
//!   (μ_a, log σ_a), Gaussian;
//! - loss: −mean_τ Σₜ log π(aₜ|sₜ, z) + β·KL(q(z|τ) ‖ ρ(z|s₀)), z = μ_z + σ_z·ε (ε from the
//!   agent's seeded generator).
//!
//! **Stage 2, the high level.** Every window of the row's training data (with traffic,
//! unfiltered; the test town's transfer data for OPAL Tran.) is relabelled with the
//! posterior mean z = μ_z(τ), giving (s₀, z, Σ_{t<c} γᵗ rₜ, s_c, done)
//! ([`agent_core::relabel`], [`SkillLearner::relabel`]): the window's return with the
//! per-step γ, two latents a window (of its executed actions, which the critic scores, and of
//! its labels, which the actor imitates; [`agent_core::skills`] says why); IQL ([`agent_iql`],
//! the same learner as the flat row) learns a latent policy π(z|s) on them with an unbounded
//! Gaussian actor and γ^c for bootstrapping.
//!
//! **Acting** ([`agent_core::SkillPolicy`]): every c steps z = mean π(z|s); in between the
//! decoder acts with a = clip(μ_a(sₜ, z, hₜ), −1, 1), its hidden state restarting from zeros
//! with each skill as it does in training.
//!
//! Choices and their sources (the HsO-VP paper gives OPAL no settings):
//!
//! 1. **High-level algorithm: IQL by default, OPAL's CQL as `high_level = "cql"`.** HsO-VP
//!    says its method with a vanilla VAE "degenerates into OPAL" (§V-C), which reads as the
//!    same downstream (IQL); the comparison with HsO-VP then isolates the skill model. OPAL's
//!    own paper runs CQL on the latents (in the relabelled latents' box, as the third-party
//!    code); it is one key away, but at ~10 updates/s on 2 cores it does not fit the default
//!    preset's hour.
//! 2. **Decoder: a GRU** (the and HsO-VP's decoder, which OPAL then shares by §V-C);
//!    OPAL's third-party code uses an MLP π(a|s, z).
//! 3. d_z = 8, c = 10, β = 0.1, lr 1e-3 for the skill model (OPAL's reference); batch 64 (the
//!    paper's, OPAL's 50); hidden 200 for the MLPs and GRUs (OPAL's). One bidirectional layer
//!    instead of OPAL's 4 and `skill_steps` updates instead of 100 epochs: the CPU budget
//!    (presets say how many; `paper` raises both).
//! 4. Relabel with the posterior mean (the third-party `encode`); no decoder fine-tune
//!    (OPAL's optional step, HsO-VP's eq. 4 is the HsO-VP row's own).
//! 5. γ_high = γ^c = 0.99¹⁰ (the semi-MDP-consistent discount, algorithms.md §8.2) for the
//!    bootstrap, one a window; the window's return discounts its steps by the per-step
//!    γ = γ_high^(1/c) = 0.99 ([`agent_core::skills::step_gamma`]), derived from the one key
//!    `high.gamma` rather than a second key that could disagree with it: the held-out
//!    Monte-Carlo return the critic is scored against derives it the same way.
//! 6. The high level's IQL imitates the label latent, weighted by that latent's own advantage
//!    (`advantage_of_imitated = true`), so its AWR target and weight are of one action
//!    ([`agent_core::skills`] says why the label's).
//! 7. In the `paper` preset (BEV rasters) the skill model trains its own encoder end to end,
//!    which is then frozen: the high level trains on its cached features and the policy runs
//!    it, so both levels read the same feature, as in the `default` preset.
//!
//! Logged metrics: the skill model's (`skill_nll`, `skill_kl`, `skill_loss` = NLL + β·KL,
//! `skill_action_mse`), then the high level's IQL (or CQL) metrics; the history holds both
//! phases' curves, the skill model's first.
//!
//! **Held-out validation** ([`agent_core::validation`]). With held-out episodes
//! ([`agent_core::HeldOut`]) both stages score them at every log step, beside their training
//! metrics: the skill model, on the held-out traffic-free windows, reports its negative ELBO
//! term by term (`val_skill_nll`, `val_skill_kl`, `val_skill_loss`), the same estimator as
//! training (one z = μ_z + σ_z·ε a window) with ε from a constant-seeded generator of its own,
//! and the decoder's action error with the posterior mean, the relabelling latent
//! (`val_skill_action_mse`); the high level, on the held-out windows of the row's data
//! relabelled by the same encoder, reports its learner's validation (IQL: the actor's latent
//! error, the critic's TD error and its gap to the semi-MDP Monte-Carlo return). A VAE's
//! training loss cannot tell reconstruction from memorisation, and a high level's cannot say
//! whether its latent policy and values hold on episodes it did not see; the held-out curves
//! can. Validation draws from no training generator and writes no weight: a run trains to the
//! same bits with or without it (tested).

use std::path::{Path, PathBuf};

use agent_core::candle_core::{Device, Module, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::checkpoint::{load_config, load_parts, weight_budget};
use agent_core::nn::{Linear, StackedGru};
use agent_core::rng::{derive_seed, normal_tensor};
use agent_core::skills::{
    gaussian_split, window_actions_tensor, window_features, HighChoice, HighLevelFn, LowLevelFn,
    SkillDecoder,
};
use agent_core::train::scalar;
use agent_core::validation::ValidationSet;
use agent_core::{
    agent_rng, config_from_toml, fit, fit_windows, relabel, ActionSource, Activation, Adam,
    AgentRng, Algorithm, BatchSource, DataNeeds, EncoderConfig, Featuriser, LatentDataset,
    LearnedPolicy, Metrics, Mlp, ParamBuilder, ProgressFn, SkillEmbedding, SkillPolicy, SkillShape,
    StageStore, StateInput, Trained, TrainingData, WindowBatch, WindowLearner,
};
use agent_cql::CqlConfig;
use agent_iql::{Actor, ActorMean, IqlConfig, IqlLearner};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "opal";
/// The transfer row's id (Table II only).
pub const TRANSFER_NAME: &str = "opal_tran";

/// The range of the posterior's and prior's log σ (OPAL's third-party clamp).
pub const LATENT_LOG_STD_RANGE: (f32, f32) = (-10.0, 2.0);
/// Windows per forward pass when relabelling.
const RELABEL_CHUNK: usize = 512;
/// The seed of the held-out ELBO's noise ε ([`SkillLearner`]'s `validate`): a constant, so
/// every log step and every training seed score the same draw, never the training generator.
const VALIDATION_NOISE_SEED: u64 = 0x6f70_616c_2d76_616c;

/// OPAL's hyperparameters (see the module docs for the sources).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpalConfig {
    /// Skill length c in steps (default: 10, the paper's).
    pub skill_len: usize,
    /// Latent width d_z (default: 8, OPAL's).
    pub latent_dim: usize,
    /// Hidden units of every GRU (default: 200, OPAL's).
    pub gru_hidden: usize,
    /// Bidirectional GRU layers of the skill encoder (default: 1; OPAL's reference 4).
    pub encoder_layers: usize,
    /// Hidden widths of the encoder's per-step state MLP and of the prior (default:
    /// [200, 200], OPAL's).
    pub hidden: Vec<usize>,
    /// KL weight β (default: 0.1, OPAL's reference).
    pub beta: f64,
    /// Adam learning rate of the skill model (default: 1e-3, OPAL's reference).
    pub skill_lr: f64,
    /// Gradient updates of the skill model (default: 5000).
    pub skill_steps: usize,
    /// Which action the decoder reconstructs (default: label; see agent-core's `ActionSource`).
    pub imitate: ActionSource,
    /// Windows per skill update and transitions per high-level update (default: 64).
    pub batch: usize,
    /// High-level IQL updates (default: 20000); also its actor's cosine decay length.
    pub steps: usize,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The high level's offline RL: `iql` (HsO-VP's downstream, the default) or `cql` (OPAL's
    /// own, with the relabelled latents' box for its proposals; ~10× slower an update).
    pub high_level: HighLevel,
    /// The high level's keys (agent-iql's `IqlConfig` or agent-cql's `CqlConfig`) over OPAL's
    /// defaults for it: `gamma` = 0.99^c (its discount a window, the bootstrap's; the window
    /// returns discount each step by its c-th root, 0.99) and, for IQL, `actor_mean` =
    /// "linear" and `advantage_of_imitated` = true (the label latent it imitates weighted by
    /// its own advantage); its `steps`, `batch` and `log_every` are the ones above.
    pub high: toml::Table,
    /// The encoder trained end to end on BEV data (`paper` preset).
    pub encoder: EncoderConfig,
}

impl Default for OpalConfig {
    fn default() -> Self {
        Self {
            skill_len: agent_core::skills::SKILL_LEN,
            latent_dim: 8,
            gru_hidden: 200,
            encoder_layers: 1,
            hidden: vec![200, 200],
            beta: 0.1,
            skill_lr: 1e-3,
            skill_steps: 5000,
            imitate: ActionSource::Label,
            batch: 64,
            steps: 20_000,
            log_every: 500,
            high_level: HighLevel::Iql,
            high: toml::Table::new(),
            encoder: EncoderConfig::default(),
        }
    }
}

/// The high level's algorithm ([`OpalConfig::high_level`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighLevel {
    /// IQL with an unbounded Gaussian actor.
    #[default]
    Iql,
    /// CQL with a tanh-Gaussian actor mapped onto the latents' box.
    Cql,
}

/// The high level's resolved config.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HighConfig {
    /// IQL.
    Iql(IqlConfig),
    /// CQL, with the latent box its actor was trained in (filled in by training).
    Cql {
        /// The CQL config.
        config: CqlConfig,
        /// Per latent dimension (lo, hi).
        bounds: Vec<(f32, f32)>,
    },
}

impl HighConfig {
    /// Its discount γ^c, one a window (a high-level step).
    pub fn gamma(&self) -> f64 {
        match self {
            HighConfig::Iql(c) => c.gamma,
            HighConfig::Cql { config, .. } => config.gamma,
        }
    }
}

/// `base` with the keys of `over` on top, parsed back (unknown keys are an error).
fn overlay<C: Serialize + serde::de::DeserializeOwned>(base: &C, over: &toml::Table) -> Result<C> {
    let mut table: toml::Table = toml::Table::try_from(base)?;
    for (k, v) in over {
        table.insert(k.clone(), v.clone());
    }
    config_from_toml(&table).context("[agents.opal.high]")
}

impl OpalConfig {
    /// The high level's resolved config: OPAL's defaults for it, the `high` keys over them,
    /// and this config's `steps`, `batch` and `log_every`.
    pub fn high_config(&self) -> Result<HighConfig> {
        let gamma = 0.99f64.powi(self.skill_len as i32);
        Ok(match self.high_level {
            HighLevel::Iql => {
                let base = IqlConfig {
                    gamma,
                    actor_mean: ActorMean::Linear,
                    advantage_of_imitated: true,
                    ..IqlConfig::default()
                };
                let mut cfg = overlay(&base, &self.high)?;
                cfg.steps = self.steps;
                cfg.batch = self.batch;
                cfg.log_every = self.log_every;
                HighConfig::Iql(cfg)
            }
            HighLevel::Cql => {
                let base = CqlConfig {
                    gamma,
                    ..CqlConfig::default()
                };
                let mut cfg = overlay(&base, &self.high)?;
                cfg.steps = self.steps;
                cfg.batch = self.batch;
                cfg.log_every = self.log_every;
                HighConfig::Cql {
                    config: cfg,
                    bounds: Vec::new(),
                }
            }
        })
    }

    /// What identifies the skill model (the stage key): every key the skill stage reads.
    fn skill_key(&self, seed: u64) -> serde_json::Value {
        serde_json::json!({
            "skill_len": self.skill_len, "latent_dim": self.latent_dim,
            "gru_hidden": self.gru_hidden, "encoder_layers": self.encoder_layers,
            "hidden": self.hidden, "beta": self.beta, "skill_lr": self.skill_lr,
            "skill_steps": self.skill_steps, "imitate": self.imitate, "batch": self.batch,
            "log_every": self.log_every, "encoder": self.encoder, "seed": seed,
        })
    }

    fn check(&self) -> Result<()> {
        anyhow::ensure!(self.skill_len >= 1, "skill_len must be at least 1");
        anyhow::ensure!(
            self.latent_dim >= 1 && self.gru_hidden >= 1,
            "latent_dim and gru_hidden must be at least 1"
        );
        anyhow::ensure!(
            self.encoder_layers >= 1,
            "encoder_layers must be at least 1"
        );
        anyhow::ensure!(self.batch >= 1, "batch must be at least 1");
        anyhow::ensure!(
            self.beta.is_finite() && self.beta >= 0.0,
            "beta must be finite and non-negative"
        );
        self.high_config().map(|_| ())
    }
}

// ALGO LOGIC: networks.

/// The skill model's networks (variables in one map, `skills.safetensors`).
#[derive(Clone, Debug)]
pub struct SkillNets {
    state_mlp: Mlp,
    encoder: StackedGru,
    posterior: Linear,
    prior: Mlp,
    decoder: SkillDecoder,
    latent_dim: usize,
    gru_hidden: usize,
}

impl SkillNets {
    /// The networks of `cfg` for features of width `fdim`.
    pub fn new(pb: &ParamBuilder, fdim: usize, cfg: &OpalConfig) -> Result<Self> {
        let (d, h) = (cfg.latent_dim, cfg.gru_hidden);
        let emb = *cfg.hidden.last().unwrap_or(&fdim);
        let (inner, last) = cfg.hidden.split_at(cfg.hidden.len().saturating_sub(1));
        let state_mlp = if last.is_empty() {
            Mlp::new(&pb.pp("state_mlp"), fdim, &[], fdim, Activation::Relu)?
        } else {
            Mlp::new(&pb.pp("state_mlp"), fdim, inner, last[0], Activation::Relu)?
        };
        Ok(Self {
            state_mlp,
            encoder: StackedGru::new(&pb.pp("encoder"), emb + 2, h, cfg.encoder_layers, true)?,
            posterior: Linear::new(&pb.pp("posterior"), 2 * h, 2 * d)?,
            prior: Mlp::new(&pb.pp("prior"), fdim, &cfg.hidden, 2 * d, Activation::Relu)?,
            decoder: SkillDecoder::new(pb, fdim, d, h)?,
            latent_dim: d,
            gru_hidden: h,
        })
    }

    /// q(z|τ) of windows with features (n, c, F) and actions (n, c, 2): (μ_z, log σ_z).
    pub fn posterior(
        &self,
        f: &Tensor,
        a: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Tensor)> {
        let (_, c, _) = f.dims3()?;
        let emb = self.state_mlp.forward(f)?.relu()?;
        let seq = self.encoder.seq(&Tensor::cat(&[&emb, a], 2)?)?;
        let h = self.gru_hidden;
        let fwd = seq.narrow(1, c - 1, 1)?.squeeze(1)?.narrow(1, 0, h)?;
        let bwd = seq.narrow(1, 0, 1)?.squeeze(1)?.narrow(1, h, h)?;
        let out = self.posterior.forward(&Tensor::cat(&[fwd, bwd], 1)?)?;
        gaussian_split(&out, self.latent_dim, LATENT_LOG_STD_RANGE)
    }

    /// ρ(z|s₀) of features (n, F): (μ, log σ).
    pub fn prior(&self, f0: &Tensor) -> agent_core::candle_core::Result<(Tensor, Tensor)> {
        gaussian_split(
            &self.prior.forward(f0)?,
            self.latent_dim,
            LATENT_LOG_STD_RANGE,
        )
    }

    /// π(a|s, z) over whole windows ([`SkillDecoder::decode`]).
    pub fn decode(
        &self,
        f: &Tensor,
        z: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Tensor)> {
        self.decoder.decode(f, z)
    }

    /// One decoder step for acting ([`SkillDecoder::step`]).
    pub fn decode_step(
        &self,
        f: &Tensor,
        z: &Tensor,
        h: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Tensor)> {
        self.decoder.step(f, z, h)
    }
}

/// The skill model's learner: its networks, state input and optimiser.
pub struct SkillLearner {
    config: OpalConfig,
    input: StateInput,
    vm: VarMap,
    nets: SkillNets,
    adam: Adam,
    rng: agent_core::AgentRng,
}

impl SkillLearner {
    /// A fresh skill model for `data` (its windows), weights and noise from `seed`.
    pub fn new(config: &OpalConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 10))?;
        let vm = VarMap::new();
        let pb = ParamBuilder::new(&vm, agent_rng(derive_seed(seed, 11)), &Device::Cpu);
        let nets = SkillNets::new(&pb, input.dim(), config)?;
        Ok(Self {
            adam: input.adam_with_encoder(&[&vm], config.skill_lr)?,
            config: config.clone(),
            input,
            vm,
            nets,
            rng: agent_rng(derive_seed(seed, 12)),
        })
    }

    /// The networks.
    pub fn nets(&self) -> &SkillNets {
        &self.nets
    }

    /// The posterior mean of windows (n, d): the relabelling latent.
    pub fn encode_mean(&self, b: &WindowBatch) -> Result<Tensor> {
        let f = window_features(&self.input, b)?.detach();
        let a = window_actions_tensor(b, self.config.imitate)?;
        Ok(self.nets.posterior(&f, &a)?.0.detach())
    }

    /// Stage 2's relabelling of every window of `data` with the posterior mean, for the high
    /// level `high` ([`agent_core::relabel`]): the window returns discount each step by the
    /// per-step γ, `high`'s γ^c to the 1/c ([`agent_core::skills::step_gamma`]).
    pub fn relabel<'a>(
        &self,
        data: &'a dyn BatchSource,
        high: &HighConfig,
    ) -> Result<LatentDataset<'a>> {
        let c = self.config.skill_len;
        let gamma = agent_core::skills::step_gamma(high.gamma(), c) as f32;
        relabel(data, c, gamma, RELABEL_CHUNK, &mut |b| self.encode_mean(b))
    }
}

/// The terms of the negative ELBO of windows with features `f` (n, c, F) and actions `a`
/// (n, c, 2), one z = μ_z + σ_z·ε a window with ε from `rng`.
struct Elbo {
    /// −Σₜ log π(aₜ|sₜ, z), averaged over windows.
    nll: Tensor,
    /// KL(q(z|τ) ‖ ρ(z|s₀)), averaged over windows.
    kl: Tensor,
    /// nll + β·kl.
    loss: Tensor,
    /// The decoder's mean action at the sampled z, (n, c, 2).
    mu_a: Tensor,
    /// The posterior mean μ_z, (n, d).
    mu_q: Tensor,
}

// ALGO LOGIC: the β-VAE objective.
fn elbo(nets: &SkillNets, beta: f64, f: &Tensor, a: &Tensor, rng: &mut AgentRng) -> Result<Elbo> {
    let (mu_q, log_std_q) = nets.posterior(f, a)?;
    let eps = normal_tensor(rng, mu_q.shape().clone(), &Device::Cpu)?;
    let z = (&mu_q + log_std_q.exp()?.mul(&eps)?)?;
    let f0 = f.narrow(1, 0, 1)?.squeeze(1)?;
    let (mu_p, log_std_p) = nets.prior(&f0)?;
    let (mu_a, log_std_a) = nets.decode(f, &z)?;
    // −Σₜ log π(aₜ|sₜ, z), averaged over windows.
    let nll = agent_core::dist::gaussian_log_prob(a, &mu_a, &log_std_a)?
        .sum(1)?
        .mean_all()?
        .neg()?;
    let kl = agent_core::dist::gaussian_kl(&mu_q, &log_std_q, &mu_p, &log_std_p)?.mean_all()?;
    let loss = (&nll + (&kl * beta)?)?;
    Ok(Elbo {
        nll,
        kl,
        loss,
        mu_a,
        mu_q,
    })
}

impl WindowLearner for SkillLearner {
    fn update(&mut self, b: &WindowBatch) -> Result<Metrics> {
        let f = window_features(&self.input, b)?;
        let a = window_actions_tensor(b, self.config.imitate)?;
        let e = elbo(&self.nets, self.config.beta, &f, &a, &mut self.rng)?;
        let grads = e.loss.backward()?;
        self.adam.step(&grads)?;
        Ok(Metrics::from([
            ("skill_nll".to_string(), scalar(&e.nll)?),
            ("skill_kl".to_string(), scalar(&e.kl)?),
            ("skill_loss".to_string(), scalar(&e.loss)?),
            (
                "skill_action_mse".to_string(),
                scalar(&agent_core::dist::mse(&e.mu_a, &a)?)?,
            ),
        ]))
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![("skills", &self.vm)])
    }

    /// On the held-out windows of length c: the negative ELBO's terms as training computes
    /// them (`skill_nll`, `skill_kl`, `skill_loss` = NLL + β·KL, the objective), one sampled z
    /// a window with ε drawn from a generator seeded with a constant of its own (the same
    /// draw at every call, never the training generator: an honest ELBO needs a sample of
    /// q(z|τ)); and `skill_action_mse`, the decoder's mean action with the posterior mean
    /// z = μ_z (the relabelling latent, no sampling) against the imitated actions. Unlike the
    /// training metric of that name, which reads the sampled z, it is the reconstruction the
    /// high level's skills get.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let mut rng = agent_rng(VALIDATION_NOISE_SEED);
        validation.mean_over_windows(self.config.skill_len, &mut |b| {
            let f = window_features(&self.input, b)?.detach();
            let a = window_actions_tensor(b, self.config.imitate)?;
            let e = elbo(&self.nets, self.config.beta, &f, &a, &mut rng)?;
            let (mu_mean, _) = self.nets.decode(&f, &e.mu_q)?;
            Ok(Metrics::from([
                ("skill_nll".to_string(), scalar(&e.nll)?),
                ("skill_kl".to_string(), scalar(&e.kl)?),
                ("skill_loss".to_string(), scalar(&e.loss)?),
                (
                    "skill_action_mse".to_string(),
                    scalar(&agent_core::dist::mse(&mu_mean, &a)?)?,
                ),
            ]))
        })
    }
}

/// What a checkpoint's `config.json` holds: the config and the high level's resolved IQL.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Saved {
    opal: OpalConfig,
    high: HighConfig,
}

/// OPAL (or OPAL Tran.) as an [`Algorithm`].
#[derive(Clone, Debug)]
pub struct Opal {
    /// The config.
    pub config: OpalConfig,
    /// Whether the high level trains on the test town's transfer data (OPAL Tran.).
    pub transfer: bool,
}

/// The high level at evaluation: its actor's deterministic latent.
fn high_fn(actor: HighActor) -> HighLevelFn {
    match actor {
        HighActor::Iql(a) => Box::new(move |f| a.mean(f).map(HighChoice::from)),
        HighActor::Cql(a) => Box::new(move |f| a.mode(f).map(HighChoice::from)),
    }
}

/// A trained high level's actor.
enum HighActor {
    Iql(Actor),
    Cql(agent_cql::Actor),
}

fn policy_from(
    name: &'static str,
    featuriser: Featuriser,
    saved: &Saved,
    nets: SkillNets,
    skills_vm: VarMap,
    actor: HighActor,
    actor_vm: VarMap,
) -> Result<SkillPolicy> {
    let shape = SkillShape {
        skill_len: saved.opal.skill_len,
        latent_dim: saved.opal.latent_dim,
        hidden_dim: saved.opal.gru_hidden,
    };
    let high = high_fn(actor);
    let low: LowLevelFn = Box::new(move |f, z, h| nets.decode_step(f, z, h));
    Ok(SkillPolicy::new(
        name,
        featuriser,
        shape,
        high,
        low,
        vec![("skills".into(), skills_vm), ("high".into(), actor_vm)],
        serde_json::to_value(saved)?,
    ))
}

impl Opal {
    fn id(&self) -> &'static str {
        if self.transfer {
            TRANSFER_NAME
        } else {
            NAME
        }
    }

    /// Trains the skill model on `skills` (stage 1) into `dir`, scored on the held-out
    /// windows of `held_out` at every log step when given.
    fn train_skills(
        &self,
        skills: &dyn BatchSource,
        held_out: Option<&dyn BatchSource>,
        seed: u64,
        dir: &Path,
        progress: &mut ProgressFn<'_>,
    ) -> Result<()> {
        let c = &self.config;
        let mut learner = SkillLearner::new(c, skills, seed)?;
        let mut rng = agent_rng(derive_seed(seed, 13));
        let validation = held_out.map(ValidationSet::new);
        let (metrics, history) = fit_windows(
            &mut learner,
            skills,
            validation.as_ref(),
            &mut rng,
            c.skill_steps,
            c.batch,
            c.skill_len,
            c.log_every,
            "skills",
            progress,
        )?;
        agent_core::skills::save_skill_stage(
            dir,
            c,
            &learner.vm,
            &learner.input,
            &metrics,
            &history,
        )
    }

    /// Stage 1, shared with every row of the same skill config and seed: its folder in
    /// `stages`, trained on `skills` (validated on `held_out`) first if it is not there.
    /// The key does not name the held-out data: they change no weight, and the store's key
    /// names the data (the held-out split included).
    fn skill_stage(
        &self,
        skills: &dyn BatchSource,
        held_out: Option<&dyn BatchSource>,
        stages: &dyn StageStore,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<PathBuf> {
        stages.get_or_make("opal-skills", &self.config.skill_key(seed), &mut |dir| {
            self.train_skills(skills, held_out, seed, dir, progress)
        })
    }

    /// The skill model saved in `dir`, for data of feature width `fdim` (or its own encoder).
    fn load_skills(&self, dir: &Path, data: &dyn BatchSource) -> Result<(SkillLearner, Metrics)> {
        let mut learner = SkillLearner::new(&self.config, data, 0)?;
        let mut vm = learner.vm.clone();
        load_parts(dir, &mut [("skills", &mut vm)])?;
        if let StateInput::EndToEnd(_) = learner.input {
            learner.input = StateInput::EndToEnd(Featuriser::load(&dir.join("encoder"))?);
        }
        let metrics: Metrics = agent_core::checkpoint::read_json(&dir.join("metrics.json"))?;
        Ok((learner, metrics))
    }
}

impl Algorithm for Opal {
    fn name(&self) -> &'static str {
        self.id()
    }

    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).expect("config serialises")
    }

    /// Trains on `data` alone: its windows serve as the skill data and as the high level's,
    /// and `validation`'s as the held-out part of both.
    fn train_with(
        &self,
        data: &dyn BatchSource,
        validation: Option<&dyn BatchSource>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        agent_core::skills::train_on_one_source(self, data, validation, seed, progress)
    }

    fn needs(&self) -> DataNeeds {
        DataNeeds {
            skills: true,
            transfer: self.transfer,
        }
    }

    fn train_on(
        &self,
        data: &TrainingData<'_>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        let c = &self.config;
        let skills = data.skills.context(
            "OPAL extracts its skills from the traffic-free data: add towns with role = \"skills\" to the preset's [[data.towns]]",
        )?;
        let dir = self.skill_stage(skills, data.validation.skills, data.stages, seed, progress)?;
        let (mut skill, skill_metrics) = self
            .load_skills(&dir, skills)
            .with_context(|| format!("loading the skill model in {}", dir.display()))?;
        // Stage 2: relabel the row's data (and its held-out episodes), IQL on the latents.
        let (encoded, encoded_held_out);
        let (main, held_out): (&dyn BatchSource, Option<&dyn BatchSource>) =
            match skill.input.clone() {
                StateInput::EndToEnd(f) => {
                    // BEV data: the skill model's encoder, frozen, makes the high level's
                    // features, and the skill model reads them from now on.
                    (encoded, encoded_held_out) =
                        agent_core::skills::encode_with(&f, data.main, data.validation.main)?;
                    skill.input = StateInput::Cached {
                        dim: f.feature_dim(),
                        featuriser: Some(f),
                    };
                    (
                        &encoded,
                        encoded_held_out.as_ref().map(|v| v as &dyn BatchSource),
                    )
                }
                StateInput::Cached { .. } => (data.main, data.validation.main),
            };
        let mut high_cfg = c.high_config()?;
        let latent = skill.relabel(main, &high_cfg)?;
        // The held-out windows, relabelled as the training windows are (none without a
        // window of c steps).
        let held_out_latent = held_out
            .filter(|v| v.num_windows(c.skill_len) > 0)
            .map(|v| skill.relabel(v, &high_cfg))
            .transpose()?;
        let validation = held_out_latent
            .as_ref()
            .map(|l| ValidationSet::new(l as &dyn BatchSource));
        let mut rng = agent_rng(derive_seed(seed, 21));
        let learner_seed = derive_seed(seed, 20);
        let (mut metrics, high_history, actor, actor_vm) = match &mut high_cfg {
            HighConfig::Iql(cfg) => {
                let mut learner = IqlLearner::new(cfg, &latent, learner_seed)?;
                let (m, h) = fit(
                    &mut learner,
                    &latent,
                    validation.as_ref(),
                    &mut rng,
                    cfg.steps,
                    cfg.batch,
                    cfg.log_every,
                    "high",
                    progress,
                )?;
                let actor = HighActor::Iql(learner.actor().clone());
                (m, h, actor, learner.actor_weights().clone())
            }
            HighConfig::Cql { config, bounds } => {
                *bounds = latent.action_bounds().unwrap_or_default();
                let mut learner = agent_cql::CqlLearner::new(config, &latent, learner_seed)?;
                let (m, h) = fit(
                    &mut learner,
                    &latent,
                    validation.as_ref(),
                    &mut rng,
                    config.steps,
                    config.batch,
                    config.log_every,
                    "high",
                    progress,
                )?;
                let actor = HighActor::Cql(learner.actor().clone());
                (m, h, actor, learner.actor_weights().clone())
            }
        };
        for (k, v) in &skill_metrics {
            if k.starts_with("skill_") || k.starts_with("val_skill_") {
                metrics.insert(k.clone(), *v);
            }
        }
        metrics.insert("windows".into(), latent.len() as f64);
        if let Some(l) = &held_out_latent {
            metrics.insert("val_windows".into(), l.len() as f64);
        }
        // The row's learning curve: the skill model's, then the high level's.
        let mut history = agent_core::checkpoint::read_history(&dir)?;
        history.extend(high_history);
        let featuriser = main
            .frozen_encoder()
            .cloned()
            .context("the high level's data have no frozen encoder for the policy to run")?;
        let saved = Saved {
            opal: c.clone(),
            high: high_cfg,
        };
        let policy = policy_from(
            self.id(),
            featuriser,
            &saved,
            skill.nets.clone(),
            skill.vm.clone(),
            actor,
            actor_vm,
        )?;
        Ok(Trained {
            policy: Box::new(policy),
            metrics,
            history,
        })
    }

    fn load(&self, dir: &Path) -> Result<Box<dyn LearnedPolicy>> {
        let saved: Saved = load_config(dir)?;
        let featuriser = Featuriser::load(&dir.join("encoder"))?;
        let fdim = featuriser.feature_dim();
        let dev = Device::Cpu;
        let mut skills_vm = VarMap::new();
        let pb = ParamBuilder::new(&skills_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&dir.join("skills.safetensors"))?);
        let nets = SkillNets::new(&pb, fdim, &saved.opal).with_context(|| {
            format!(
                "building the skill model of {} for {}",
                dir.join(agent_core::checkpoint::CONFIG_FILE).display(),
                dir.join("skills.safetensors").display()
            )
        })?;
        let mut actor_vm = VarMap::new();
        let apb = ParamBuilder::new(&actor_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&dir.join("high.safetensors"))?);
        let d = saved.opal.latent_dim;
        let actor = match &saved.high {
            HighConfig::Iql(cfg) => Actor::new(&apb, fdim, d, cfg).map(HighActor::Iql),
            HighConfig::Cql { config, bounds } => {
                anyhow::ensure!(
                    bounds.len() == d,
                    "{}: high.bounds: {} latent bounds for latents of width {d}",
                    dir.join(agent_core::checkpoint::CONFIG_FILE).display(),
                    bounds.len()
                );
                agent_cql::Actor::new(&apb, fdim, d, Some(bounds), config).map(HighActor::Cql)
            }
        }
        .with_context(|| {
            format!(
                "building the high level of {} for {}",
                dir.join(agent_core::checkpoint::CONFIG_FILE).display(),
                dir.join("high.safetensors").display()
            )
        })?;
        load_parts(
            dir,
            &mut [("skills", &mut skills_vm), ("high", &mut actor_vm)],
        )?;
        Ok(Box::new(policy_from(
            self.id(),
            featuriser,
            &saved,
            nets,
            skills_vm,
            actor,
            actor_vm,
        )?))
    }
}

fn configured(cfg: &toml::Table, transfer: bool) -> Result<Box<dyn Algorithm>> {
    let config: OpalConfig = config_from_toml(cfg)?;
    config.check()?;
    Ok(Box::new(Opal { config, transfer }))
}

/// The registry entry of OPAL: `cfg` is a partial TOML table (unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, false)
}

/// The registry entry of OPAL Tran.: the skill model of the training towns relabels the test
/// town's transfer data, and the high level trains on those (Table II only, paper §V-D).
pub fn transfer_algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, true)
}

/// The skill analysis' view of OPAL's skill model of training seed `seed` (the shared stage
/// its rows trained on `skills`, made here if the cache lacks it): the posterior mean of each
/// window at `windows` (the relabelling latent) and, per dimension, the KL of the posterior to
/// the prior.
pub fn skill_embedding(
    cfg: &toml::Table,
    skills: &dyn BatchSource,
    stages: &dyn StageStore,
    seed: u64,
    windows: &[usize],
) -> Result<SkillEmbedding> {
    let config: OpalConfig = config_from_toml(cfg)?;
    config.check()?;
    let opal = Opal {
        config,
        transfer: false,
    };
    let dir = opal.skill_stage(skills, None, stages, seed, &mut |_| {})?;
    let (skill, _) = opal
        .load_skills(&dir, skills)
        .with_context(|| format!("loading the skill model in {}", dir.display()))?;
    let d = opal.config.latent_dim;
    agent_core::embed_windows(skills, windows, opal.config.skill_len, 512, &mut |b| {
        let f = window_features(&skill.input, b)?.detach();
        let a = window_actions_tensor(b, skill.config.imitate)?;
        let (mu_q, log_std_q) = skill.nets.posterior(&f, &a)?;
        let (mu_p, log_std_p) = skill.nets.prior(&f.narrow(1, 0, 1)?.squeeze(1)?)?;
        Ok(SkillEmbedding {
            z: mu_q.flatten_all()?.to_vec1::<f32>()?,
            dim: d,
            options: None,
            kl_per_dim: agent_core::skills::mean_kl_per_dim(&mu_q, &log_std_q, &mu_p, &log_std_p)?,
            kl_options: None,
        })
    })
}
