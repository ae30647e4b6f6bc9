//! # MARWIL: monotonic advantage re-weighted imitation learning
//!
//! Wang et al., "Exponentially Weighted Imitation Learning for Batched Historical Data",
//! NeurIPS 2018; reference implementation RLlib (`ray-project/ray:rllib/algorithms/marwil/`
//! `marwil.py@00e8819`, `torch/marwil_torch_learner.py@234e7bd`; algorithms.md §4).
//!
//! Networks: a diagonal-Gaussian policy π_θ(a|s) (MLP 256-256 → mean and log σ, unsquashed,
//! RLlib's default continuous distribution) and a separate value net V_φ(s)
//! (`vf_share_layers = False`). One combined loss, one optimiser, per batch:
//!
//! 1. R_t = Σ_{k<T−t} γᵏ r_{t+k} + γ^{T−t}·sg(V(s_T)) for a truncated (timeout) episode, no
//!    bootstrap after a terminal; Â = R_t − V(s_t);
//! 2. L_V = ½ mean(Â²);
//! 3. c² ← c² + ρ·(sg(mean(Â²)) − c²), **before** it is used (RLlib's moving average of the
//!    squared advantage norm; ρ = 1e-8, c²₀ = 100);
//! 4. w = min(exp(β·sg(Â)/(√c² + 1e-8)), `weight_cap`);
//! 5. L_π = −mean(w · (log π(a|s) + κ·mean_d log σ_d)), κ = `bc_logstd_coeff` = 0;
//! 6. L = L_π + `vf_coeff`·L_V. With β = 0 it is BC by maximum likelihood (no value loss).
//!
//! Evaluation acts with the mean, clipped to [−1, 1].
//!
//! Logged metrics: `policy_loss`, `vf_loss`, `total_loss`, `adv_mean`, `adv_sq_norm` (c²),
//! `weight_mean`, `weight_max`, `log_std_mean`, `grad_norm`.
//!
//! Implementation details:
//! 1. Returns: the discounted Monte-Carlo sum is computed once per episode; the bootstrap term
//!    of a truncated episode uses the *current* V at every batch (the new API stack's GAE
//!    connector with λ = 1 recomputes it with the current V).
//! 2. The weight cap (default 100, IQL's `EXP_ADV_MAX`) is our addition, which algorithms.md
//!    §4 advises: with ρ = 1e-8 the normaliser stays ≈ 100, so √c² ≈ 10 is a constant scale
//!    and returns of O(100) would overflow exp in f32.
//! 3. β = 1 (RLlib's default; its new stack rejects β ∉ [0, 1]); lr 1e-4 (RLlib's and the
//!    paper's), batch 64 (the paper's; RLlib trains on 2000).
//! 4. log σ is clamped to [−20, 2] (the shared Gaussian head).
//! 5. With an end-to-end encoder (`paper` preset) the encoder is trained by the combined loss.

use agent_core::candle_core::{Device, Module, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::rng::derive_seed;
use agent_core::train::scalar;
use agent_core::{
    agent_rng, flat_algorithm, Activation, Adam, Algorithm, BatchSource, EncoderConfig, FlatAgent,
    FlatAlgorithm, GaussianHead, HeadFn, Learner, Metrics, Mlp, ParamBuilder, PolicyParts,
    StateBatch, StateInput, TransitionBatch, ValidationSet,
};
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "marwil";

/// MARWIL's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MarwilConfig {
    /// Adam learning rate (default: 1e-4, the paper's and RLlib's).
    pub lr: f64,
    /// Transitions per update (default: 64, the paper's).
    pub batch: usize,
    /// Gradient updates (default: 20000).
    pub steps: usize,
    /// Discount γ of the returns (default: 0.99).
    pub gamma: f64,
    /// Inverse temperature β of the advantage weights (default: 1.0, RLlib's); 0 gives BC.
    pub beta: f64,
    /// Cap on the weights w (default: 100.0, IQL's `EXP_ADV_MAX`; see the module docs).
    pub weight_cap: f64,
    /// Weight of the value loss (default: 1.0, RLlib's `vf_coeff`).
    pub vf_coeff: f64,
    /// Coefficient κ of the mean log σ bonus in the policy loss (default: 0.0, RLlib's
    /// `bc_logstd_coeff`).
    pub bc_logstd_coeff: f64,
    /// Update rate ρ of the squared-advantage moving average (default: 1e-8, RLlib's
    /// `moving_average_sqd_adv_norm_update_rate`).
    pub moving_average_rate: f64,
    /// Initial squared-advantage norm c²₀ (default: 100.0, RLlib's
    /// `moving_average_sqd_adv_norm_start`).
    pub moving_average_start: f64,
    /// Hidden widths of the policy and value MLPs (default: [256, 256], RLlib's fcnet).
    pub hidden: Vec<usize>,
    /// Global-norm gradient clip (default: none, RLlib's `grad_clip`).
    pub grad_clip: Option<f64>,
    /// Which action the policy imitates: `label` (the expert's noise-free action) or
    /// `executed` (what was applied where noise was injected) (default: label; see the
    /// module docs).
    pub imitate: agent_core::ActionSource,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end on BEV data (default: `EncoderConfig::default()`).
    pub encoder: EncoderConfig,
}

impl Default for MarwilConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            batch: 64,
            steps: 20_000,
            gamma: 0.99,
            beta: 1.0,
            weight_cap: 100.0,
            vf_coeff: 1.0,
            bc_logstd_coeff: 0.0,
            moving_average_rate: 1e-8,
            moving_average_start: 100.0,
            hidden: vec![256, 256],
            grad_clip: None,
            imitate: agent_core::ActionSource::Label,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

// ALGO LOGIC: losses.

/// RLlib's moving average of the squared advantage norm: c² ← c² + ρ·(mean(Â²) − c²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SquaredAdvantageNorm {
    /// The current c².
    pub value: f64,
    /// The update rate ρ.
    pub rate: f64,
}

impl SquaredAdvantageNorm {
    /// Folds in a batch's mean squared advantage and returns the new c².
    pub fn update(&mut self, mean_sq_adv: f64) -> f64 {
        self.value += self.rate * (mean_sq_adv - self.value);
        self.value
    }
}

/// MARWIL's weights min(exp(β·Â/(√c² + 1e-8)), cap), detached, same shape as `adv`.
pub fn marwil_weights(
    adv: &Tensor,
    beta: f64,
    sq_norm: f64,
    cap: f64,
) -> agent_core::candle_core::Result<Tensor> {
    agent_core::dist::capped_exp_weights(adv, beta / (sq_norm.sqrt() + 1e-8), cap)
}

/// Discounted returns of one episode's rewards: Σ_{k<T−t} γᵏ r_{t+k}, and the bootstrap
/// factor γ^{T−t} of V(s_T) (0 after a terminal).
pub fn episode_returns(rewards: &[f32], gamma: f64, terminal: bool) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let mut ret = vec![0f32; n];
    let mut pow = vec![0f32; n];
    let (mut acc, mut p) = (0f64, 1f64);
    for t in (0..n).rev() {
        acc = rewards[t] as f64 + gamma * acc;
        p *= gamma;
        ret[t] = acc as f32;
        pow[t] = if terminal { 0.0 } else { p as f32 };
    }
    (ret, pow)
}

// ALGO LOGIC: networks.

struct Nets {
    policy: GaussianHead,
    value: Mlp,
}

fn build_policy(pb: &ParamBuilder, fdim: usize, cfg: &MarwilConfig) -> Result<GaussianHead> {
    Ok(GaussianHead::new(
        &pb.pp("policy"),
        fdim,
        &cfg.hidden,
        2,
        true,
    )?)
}

fn head(policy: GaussianHead) -> HeadFn {
    Box::new(move |f| Ok(policy.forward(f)?.0))
}

/// MARWIL's networks, optimiser, returns and normaliser.
pub struct MarwilLearner {
    config: MarwilConfig,
    input: StateInput,
    policy_vm: VarMap,
    value_vm: VarMap,
    nets: Nets,
    adam: Adam,
    norm: SquaredAdvantageNorm,
    /// Per transition: Monte-Carlo return, bootstrap factor, episode.
    returns: Vec<f32>,
    boot: Vec<f32>,
    episode_of: Vec<usize>,
    /// Per episode: its final observation s_T.
    finals: Vec<StateBatch>,
}

impl MarwilLearner {
    /// Networks for `data` (returns precomputed per episode), weights from `seed`.
    pub fn new(config: &MarwilConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 0))?;
        let (policy_vm, value_vm) = (VarMap::new(), VarMap::new());
        let dev = Device::Cpu;
        let policy = build_policy(
            &ParamBuilder::new(&policy_vm, agent_rng(derive_seed(seed, 1)), &dev),
            input.dim(),
            config,
        )?;
        let pb = ParamBuilder::new(&value_vm, agent_rng(derive_seed(seed, 3)), &dev);
        let value = Mlp::new(
            &pb.pp("value"),
            input.dim(),
            &config.hidden,
            1,
            Activation::Relu,
        )?;
        let adam = input.adam_with_encoder(&[&policy_vm, &value_vm], config.lr)?;
        let (mut returns, mut boot, mut episode_of, mut finals) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (e, range) in data.episodes().into_iter().enumerate() {
            let idx: Vec<usize> = range.collect();
            let last = data.transitions(&idx[idx.len() - 1..]);
            // Rewards only: fetch in chunks so a raster source never holds an episode at once.
            let mut rewards = Vec::with_capacity(idx.len());
            for part in idx.chunks(512) {
                rewards.extend(data.transitions_without_next(part).rewards);
            }
            let (r, p) = episode_returns(&rewards, config.gamma, last.terminals[0] > 0.5);
            returns.extend(r);
            boot.extend(p);
            episode_of.extend(std::iter::repeat_n(e, idx.len()));
            finals.push(last.next_obs);
        }
        Ok(Self {
            config: config.clone(),
            input,
            policy_vm,
            value_vm,
            nets: Nets { policy, value },
            adam,
            norm: SquaredAdvantageNorm {
                value: config.moving_average_start,
                rate: config.moving_average_rate,
            },
            returns,
            boot,
            episode_of,
            finals,
        })
    }

    /// The current squared-advantage norm c².
    pub fn sq_norm(&self) -> f64 {
        self.norm.value
    }
}

impl Learner for MarwilLearner {
    // ALGO LOGIC: the update.
    fn update(&mut self, b: &TransitionBatch, indices: &[usize]) -> Result<Metrics> {
        let dev = Device::Cpu;
        let c = &self.config;
        let n = b.len;
        let f = self.input.features(&b.obs, n)?;
        let (mean, log_std) = self.nets.policy.forward(&f)?;
        let log_prob = agent_core::dist::gaussian_log_prob(
            &b.imitated_tensor(c.imitate, &dev)?,
            &mean,
            &log_std,
        )?;
        let bc_term = (log_std.mean(1)? * c.bc_logstd_coeff)?;
        let mut m = Metrics::new();
        let (policy_loss, total) = if c.beta == 0.0 {
            let l = (&log_prob + &bc_term)?.mean_all()?.neg()?;
            (l.clone(), l)
        } else {
            // R = G + γ^{T−t}·sg(V(s_T)) with the current V.
            let mut finals = StateBatch::default();
            for &i in indices {
                let s = &self.finals[self.episode_of[i]];
                finals.bev.extend_from_slice(&s.bev);
                finals.features.extend_from_slice(&s.features);
                finals.measurements.extend_from_slice(&s.measurements);
            }
            let v_final = self
                .nets
                .value
                .forward(&self.input.features(&finals, n)?)?
                .detach()
                .squeeze(1)?;
            let g: Vec<f32> = indices.iter().map(|&i| self.returns[i]).collect();
            let p: Vec<f32> = indices.iter().map(|&i| self.boot[i]).collect();
            let ret =
                (Tensor::from_vec(g, n, &dev)? + Tensor::from_vec(p, n, &dev)?.mul(&v_final)?)?;
            let v = self.nets.value.forward(&f)?.squeeze(1)?;
            let adv = (ret - v)?;
            let vf_loss = (adv.sqr()?.mean_all()? * 0.5)?;
            let sq = scalar(&adv.detach().sqr()?.mean_all()?)?;
            let sq_norm = self.norm.update(sq);
            let w = marwil_weights(&adv, c.beta, sq_norm, c.weight_cap)?;
            let policy_loss = w.mul(&(&log_prob + &bc_term)?)?.mean_all()?.neg()?;
            let total = (&policy_loss + (&vf_loss * c.vf_coeff)?)?;
            m.insert("vf_loss".into(), scalar(&vf_loss)?);
            m.insert("adv_mean".into(), scalar(&adv)?);
            m.insert("adv_sq_norm".into(), sq_norm);
            m.insert("weight_mean".into(), scalar(&w)?);
            m.insert("weight_max".into(), scalar(&w.max(0)?)?);
            (policy_loss, total)
        };
        let grad_norm = self.adam.backward_step(&total, c.grad_clip)?;
        m.insert("policy_loss".into(), scalar(&policy_loss)?);
        m.insert("total_loss".into(), scalar(&total)?);
        m.insert("log_std_mean".into(), scalar(&log_std)?);
        m.insert("grad_norm".into(), grad_norm);
        Ok(m)
    }

    fn act(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        let f = self.input.features(states, n)?.detach();
        Ok(self.nets.policy.forward(&f)?.0)
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input
            .with_encoder(vec![("policy", &self.policy_vm), ("value", &self.value_vm)])
    }

    fn reads_next_states(&self) -> bool {
        false
    }

    /// On held-out transitions: the policy mean's squared error on the labels
    /// (`action_loss`), their negative log-likelihood under π (`nll`), and the value net
    /// against the discounted Monte-Carlo return G of the held-out episode (`vf_loss`
    /// = ½·mean (G − V)², the training loss without the bootstrap of a truncated episode's
    /// tail; `v_mc_gap` = mean V − G).
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let mut m =
            agent_core::validation::action_errors(validation, &[], &mut |s, n| self.act(s, n))?;
        let returns = validation.returns(self.config.gamma);
        let dev = Device::Cpu;
        m.extend(validation.mean_over_transitions(&mut |b, at| {
            let f = self.input.features(&b.obs, b.len)?.detach();
            let (mean, log_std) = self.nets.policy.forward(&f)?;
            let nll =
                agent_core::dist::gaussian_log_prob(&b.actions_tensor(&dev)?, &mean, &log_std)?
                    .mean_all()?
                    .neg()?;
            let v = agent_core::validation::values(&self.nets.value.forward(&f)?)?;
            let g = &returns[at..at + b.len];
            let n = b.len.max(1) as f64;
            let sq: f64 = v
                .iter()
                .zip(g)
                .map(|(&v, &g)| ((g - v) as f64).powi(2))
                .sum();
            let gap: f64 = v.iter().zip(g).map(|(&v, &g)| (v - g) as f64).sum();
            Ok(Metrics::from([
                ("nll".to_string(), scalar(&nll)?),
                ("vf_loss".to_string(), 0.5 * sq / n),
                ("v_mc_gap".to_string(), gap / n),
            ]))
        })?);
        Ok(m)
    }
}

impl FlatAgent for MarwilConfig {
    const NAME: &'static str = NAME;
    type Learner = MarwilLearner;

    fn learner(&self, data: &dyn BatchSource, seed: u64) -> Result<MarwilLearner> {
        MarwilLearner::new(self, data, seed)
    }

    fn policy_parts(l: &MarwilLearner) -> PolicyParts<'_> {
        PolicyParts {
            input: &l.input,
            weights: &l.policy_vm,
            head: head(l.nets.policy.clone()),
        }
    }

    fn head(&self, pb: &ParamBuilder, feature_dim: usize) -> Result<HeadFn> {
        Ok(head(build_policy(pb, feature_dim, self)?))
    }
}

/// MARWIL as an [`Algorithm`] (agent-core's [`FlatAlgorithm`] over [`MarwilConfig`]).
pub type Marwil = FlatAlgorithm<MarwilConfig>;

/// The registry entry: MARWIL with `cfg` (a partial TOML table; unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    flat_algorithm::<MarwilConfig>(cfg)
}
