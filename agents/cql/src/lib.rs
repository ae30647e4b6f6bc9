//! # CQL: conservative Q-learning (SAC-style, continuous actions)
//!
//! Kumar, Zhou, Tucker, Levine, "Conservative Q-Learning for Offline Reinforcement Learning",
//! arXiv 2006.04779 (the importance-sampled log-sum-exp is its App. F); reference CORL's port
//! of young-geng's CQL (`tinkoff-ai/CORL:algorithms/offline/cql.py@6afec90`); algorithms.md §5.
//!
//! Networks: a tanh-Gaussian actor (MLP 256-256-256 → mean and raw log σ; log σ = m·raw + b
//! with learnable scalars m = 1, b = −1 at init, clamped to [−20, 2]); twin critics Q₁, Q₂ on
//! concat(f(s), a), 3×256, built from the same config; target critics as real copies, Polyak
//! ρ = 5e-3 every step; SAC temperature log α (init 0, target entropy −|A|); for the Lagrange
//! variant log α′ (init 1, α′ clamped to [0, 1e6]). Per batch, in CORL's order:
//!
//! 1. (ã, log π(ã|s)) ~ π(·|s), reparameterised;
//! 2. L_α = −mean(log α · sg(log π(ã|s) + target_entropy));
//! 3. L_π = mean(α log π(ã|s) − min(Q₁, Q₂)(s, ã)) (during `bc_steps`: − log π(a_data|s));
//! 4. y = r̃ + (1 − terminal)·γ·min(Q̄₁, Q̄₂)(s′, a′), a′ ~ π(·|s′) (optionally − α log π(a′|s′)),
//!    with r̃ = `reward_scale`·r + `reward_bias` (CORL's `modify_reward`; 1 and 0 by default);
//! 5. L_TD,i = MSE(Qᵢ(s, a), y);
//! 6. conservative term ([`cql_diff`]): N uniform actions, N from π(·|s), N from π(·|s′), all
//!    detached and all evaluated at s; with importance sampling the 3N values
//!    [Q_rand − log 0.5^|A|, Q_next − log π_next, Q_curr − log π_curr], then
//!    ood = T·logsumexp(·/T) and diffᵢ = mean(clamp(ood − Qᵢ(s, a))); L_CQL,i = cql_alpha·diffᵢ
//!    (Lagrange: α′·cql_alpha·(diffᵢ − gap), L_α′ = −½ Σᵢ L_CQL,i);
//! 7. L_Q = Σᵢ L_TD,i + L_CQL,i; steps: α, actor, critics (and α′), then Polyak.
//!
//! Evaluation acts with tanh(μ(s)).
//!
//! The same learner serves any action width ([`BatchSource::action_dim`]): 2-d driving
//! actions in [−1, 1], and the d_z-dimensional latent skills of a relabelled source in its
//! box ([`BatchSource::action_bounds`]): the actor's tanh is mapped onto the box (with the
//! Jacobian in log π), the N uniform proposals are drawn in it and their log-density is
//! −Σ_d log(hi_d − lo_d) (OPAL's CQL on latents, algorithms.md §8.2).
//!
//! Logged metrics: `policy_loss`, `qf_loss`, `td_loss`, `alpha_loss`, `alpha`, `log_pi`,
//! `cql_diff` (mean of the two), `q_data`, `q_rand`, `q_target`, `alpha_prime`,
//! `alpha_prime_loss` (Lagrange only).
//!
//! Implementation details:
//! 1. All losses are built from the weights before this batch and all backward passes run
//!    before any optimiser step (candle reads the weights at backward time), which is CORL's
//!    semantics; each optimiser steps only its own maps, so the policy loss's gradients on the
//!    critics are never applied.
//! 2. The Lagrange step's α′ gradient comes from a separate loss on the detached diffs.
//! 3. Initialisation: no orthogonal init (candle has none); hidden layers keep PyTorch's
//!    default and the last layers of the actor and critics are U(±1e-2/√in), bias 0, in place
//!    of CORL's gain-1e-2 orthogonal / Xavier last layers (same intent: near-zero outputs).
//! 4. Reference values: the Gym-locomotion config (cql_alpha 10, no Lagrange, no max-target
//!    backup, 10 actions, importance sampling, temperature 1, no backup entropy, automatic
//!    entropy tuning, bc_steps 0), with the paper's lr 1e-4 for the actor and the critics
//!    (CORL: 3e-5 and 3e-4) and batch 64. `cql_max_target_backup` is not implemented.
//! 5. With an end-to-end encoder (`paper` preset) the encoder belongs to the critics and is
//!    trained by L_Q; the actor and the targets read its features detached.
//! 6. Costs 3N + 1 critic evaluations per state per critic. The feature is computed once per
//!    state, never per action; the 3N actions go through each critic in one pass whose first
//!    layer computes the state's share once per state (`Mlp::forward_repeated`), and the
//!    actor's MLP runs once per state for its N samples (`Actor::sample_repeated`).

use agent_core::candle_core::{self, Device, Module, Tensor, D};
use agent_core::candle_nn::VarMap;
use agent_core::rng::{derive_seed, normal_tensor, uniform_tensor};
use agent_core::train::scalar;
use agent_core::{
    agent_rng, flat_algorithm, polyak_update, target_copy, Activation, Adam, AgentRng, Algorithm,
    BatchSource, EncoderConfig, FlatAgent, FlatAlgorithm, HeadFn, Init, Learner, Metrics, Mlp,
    ParamBuilder, PolicyParts, StateBatch, StateInput, TransitionBatch, TwinQ, ValidationSet,
    ACTION_DIM,
};
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "cql";

/// The actor's log σ range (CORL's CQL clamp).
pub const LOG_STD_RANGE: (f32, f32) = (-20.0, 2.0);

/// The scale of the actor's and critics' small last-layer initialisation (see the module docs).
const SMALL_OUTPUT: f32 = 1e-2;

/// CQL's hyperparameters (CORL names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CqlConfig {
    /// Actor (and SAC temperature) learning rate (default: 1e-4, the paper's; CORL 3e-5).
    pub policy_lr: f64,
    /// Critic (and α′) learning rate (default: 1e-4, the paper's; CORL 3e-4).
    pub qf_lr: f64,
    /// Transitions per update (default: 64, the paper's; CORL 256).
    pub batch: usize,
    /// Gradient updates (default: 20000).
    pub steps: usize,
    /// Discount γ (default: 0.99).
    pub gamma: f64,
    /// The critics learn from r·`reward_scale` + `reward_bias` (default: 1.0; CORL's AntMaze
    /// config 10 with bias −5): the reward's scale against the conservative term's.
    pub reward_scale: f64,
    /// Added to the scaled reward (default: 0.0; see `reward_scale`).
    pub reward_bias: f64,
    /// Polyak rate of the target critics (default: 5e-3, `soft_target_update_rate`).
    pub soft_target_update_rate: f64,
    /// Multiplier of the SAC temperature (default: 1.0).
    pub alpha_multiplier: f64,
    /// Learn α towards the target entropy (default: true).
    pub use_automatic_entropy_tuning: bool,
    /// Target entropy (default: none = −|A| = −2).
    pub target_entropy: Option<f64>,
    /// Subtract α log π(a′|s′) in the TD target (default: false).
    pub backup_entropy: bool,
    /// Updates at the start whose policy loss is BC by likelihood (default: 0).
    pub bc_steps: usize,
    /// Weight of the conservative term (default: 10.0, Gym locomotion).
    pub cql_alpha: f64,
    /// Sampled actions per state and per source (default: 10).
    pub cql_n_actions: usize,
    /// Importance-sampled log-sum-exp (default: true).
    pub cql_importance_sample: bool,
    /// Log-sum-exp temperature T (default: 1.0).
    pub cql_temp: f64,
    /// Lower clip of ood − Q(s, a) (default: none; AntMaze uses −200).
    pub cql_clip_diff_min: Option<f64>,
    /// Upper clip of ood − Q(s, a) (default: none).
    pub cql_clip_diff_max: Option<f64>,
    /// Lagrange (automatic) weight α′ on the conservative term (default: false).
    pub cql_lagrange: bool,
    /// Target gap of the Lagrange variant (default: 0.8, only with `cql_lagrange`).
    pub cql_target_action_gap: f64,
    /// Initial log σ multiplier m (default: 1.0, `policy_log_std_multiplier`).
    pub policy_log_std_multiplier: f64,
    /// Initial log σ offset b (default: −1.0, `log_std_offset`).
    pub log_std_offset: f64,
    /// Hidden widths of the actor and of both critics (default: [256, 256, 256]).
    pub hidden: Vec<usize>,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end on BEV data (default: `EncoderConfig::default()`).
    pub encoder: EncoderConfig,
}

impl Default for CqlConfig {
    fn default() -> Self {
        Self {
            policy_lr: 1e-4,
            qf_lr: 1e-4,
            batch: 64,
            steps: 20_000,
            gamma: 0.99,
            reward_scale: 1.0,
            reward_bias: 0.0,
            soft_target_update_rate: 5e-3,
            alpha_multiplier: 1.0,
            use_automatic_entropy_tuning: true,
            target_entropy: None,
            backup_entropy: false,
            bc_steps: 0,
            cql_alpha: 10.0,
            cql_n_actions: 10,
            cql_importance_sample: true,
            cql_temp: 1.0,
            cql_clip_diff_min: None,
            cql_clip_diff_max: None,
            cql_lagrange: false,
            cql_target_action_gap: 0.8,
            policy_log_std_multiplier: 1.0,
            log_std_offset: -1.0,
            hidden: vec![256, 256, 256],
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

// ALGO LOGIC: the conservative term.

/// The conservative gap mean(clamp(ood − Q(s, a))) of one critic.
///
/// `q_data`: Q(s, a_data), (n,); `q_rand`, `q_next`, `q_curr`: Q at s of the N uniform, π(·|s′)
/// and π(·|s) actions, (n, N); `logp_next`, `logp_curr`: their log-probabilities (detached),
/// (n, N). With `importance_sample`, ood = T·logsumexp([Q_rand − |A|·log 0.5, Q_next −
/// log π_next, Q_curr − log π_curr] / T) (Q_data left out); without, T·logsumexp([Q_rand,
/// Q_data, Q_next, Q_curr] / T).
#[allow(clippy::too_many_arguments)]
pub fn cql_diff(
    q_data: &Tensor,
    q_rand: &Tensor,
    q_next: &Tensor,
    q_curr: &Tensor,
    logp_next: &Tensor,
    logp_curr: &Tensor,
    importance_sample: bool,
    temp: f64,
    clip: (Option<f64>, Option<f64>),
) -> candle_core::Result<Tensor> {
    let log_uniform = ACTION_DIM as f64 * 0.5f64.ln();
    cql_diff_with(
        q_data,
        q_rand,
        q_next,
        q_curr,
        logp_next,
        logp_curr,
        importance_sample,
        temp,
        clip,
        log_uniform,
    )
}

/// [`cql_diff`] with the log-density `log_uniform` of the uniform proposal (−Σ_d log(hi_d −
/// lo_d) over the action box; |A|·log ½ for [−1, 1]^|A|).
#[allow(clippy::too_many_arguments)]
pub fn cql_diff_with(
    q_data: &Tensor,
    q_rand: &Tensor,
    q_next: &Tensor,
    q_curr: &Tensor,
    logp_next: &Tensor,
    logp_curr: &Tensor,
    importance_sample: bool,
    temp: f64,
    clip: (Option<f64>, Option<f64>),
    log_uniform: f64,
) -> candle_core::Result<Tensor> {
    let cat = if importance_sample {
        Tensor::cat(
            &[
                (q_rand - log_uniform)?,
                (q_next - logp_next)?,
                (q_curr - logp_curr)?,
            ],
            1,
        )?
    } else {
        Tensor::cat(&[q_rand, &q_data.unsqueeze(1)?, q_next, q_curr], 1)?
    };
    let ood = ((cat / temp)?.log_sum_exp(D::Minus1)? * temp)?;
    let diff = (ood - q_data)?;
    let lo = clip.0.unwrap_or(f64::NEG_INFINITY);
    let hi = clip.1.unwrap_or(f64::INFINITY);
    let diff = if clip.0.is_some() || clip.1.is_some() {
        diff.clamp(lo, hi)?
    } else {
        diff
    };
    diff.mean_all()
}

// ALGO LOGIC: networks.

/// The affine map from tanh's (−1, 1) onto an action box [lo, hi] (latent skills):
/// a = mid + half ⊙ tanh(u), with its log-Jacobian Σ_d log half_d.
#[derive(Clone, Debug)]
struct BoxMap {
    mid: Tensor,
    half: Tensor,
    log_det: f64,
}

impl BoxMap {
    fn new(bounds: &[(f32, f32)]) -> Result<Self> {
        anyhow::ensure!(
            bounds
                .iter()
                .all(|(lo, hi)| lo.is_finite() && hi.is_finite() && hi > lo),
            "action bounds must be finite with lo < hi: {bounds:?}"
        );
        let mid: Vec<f32> = bounds.iter().map(|(lo, hi)| 0.5 * (lo + hi)).collect();
        let half: Vec<f32> = bounds.iter().map(|(lo, hi)| 0.5 * (hi - lo)).collect();
        let log_det = half.iter().map(|h| (*h as f64).ln()).sum();
        Ok(Self {
            mid: Tensor::from_vec(mid, bounds.len(), &Device::Cpu)?,
            half: Tensor::from_vec(half, bounds.len(), &Device::Cpu)?,
            log_det,
        })
    }

    fn map(&self, t: &Tensor) -> candle_core::Result<Tensor> {
        t.broadcast_mul(&self.half)?.broadcast_add(&self.mid)
    }

    fn unmap(&self, a: &Tensor) -> candle_core::Result<Tensor> {
        a.broadcast_sub(&self.mid)?.broadcast_div(&self.half)
    }
}

/// The tanh-Gaussian actor with CORL's learnable log σ multiplier and offset, over actions
/// of any width; for a source with action bounds other than [−1, 1]
/// ([`BatchSource::action_bounds`], latent skills) tanh's range is mapped onto them.
#[derive(Clone, Debug)]
pub struct Actor {
    mlp: Mlp,
    log_std_multiplier: Tensor,
    log_std_offset: Tensor,
    adim: usize,
    bounds: Option<BoxMap>,
}

impl Actor {
    /// The actor of `cfg` for features of width `fdim` and actions of width `adim`, in
    /// `bounds` (`None`: [−1, 1]^adim), its variables under `actor.` in `pb`.
    pub fn new(
        pb: &ParamBuilder,
        fdim: usize,
        adim: usize,
        bounds: Option<&[(f32, f32)]>,
        cfg: &CqlConfig,
    ) -> Result<Self> {
        let pb = pb.pp("actor");
        let mlp = Mlp::new(&pb.pp("mlp"), fdim, &cfg.hidden, 2 * adim, Activation::Relu)?
            .small_output(&pb.pp("mlp"), SMALL_OUTPUT)?;
        Ok(Self {
            mlp,
            log_std_multiplier: pb.get(
                &[1],
                "log_std_multiplier",
                Init::Const(cfg.policy_log_std_multiplier as f32),
            )?,
            log_std_offset: pb.get(
                &[1],
                "log_std_offset",
                Init::Const(cfg.log_std_offset as f32),
            )?,
            adim,
            bounds: bounds.map(BoxMap::new).transpose()?,
        })
    }

    /// tanh(u) in the action box, and log π corrected by the box's Jacobian.
    fn squash(&self, u: &Tensor, logp: Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        match &self.bounds {
            None => Ok((u.tanh()?, logp)),
            Some(b) => Ok((b.map(&u.tanh()?)?, (logp - b.log_det)?)),
        }
    }

    /// log π(a) of dataset actions `a` in the action box.
    pub fn log_prob(&self, f: &Tensor, a: &Tensor) -> candle_core::Result<Tensor> {
        let (mean, log_std) = self.forward(f)?;
        match &self.bounds {
            None => agent_core::dist::tanh_gaussian_log_prob(a, &mean, &log_std),
            Some(b) => {
                agent_core::dist::tanh_gaussian_log_prob(&b.unmap(a)?, &mean, &log_std)? - b.log_det
            }
        }
    }

    /// −Σ_d log(hi_d − lo_d): the log-density of the uniform proposal over the action box.
    pub fn log_uniform(&self) -> f64 {
        match &self.bounds {
            None => self.adim as f64 * 0.5f64.ln(),
            Some(b) => -(b.log_det + self.adim as f64 * 2f64.ln()),
        }
    }

    /// Uniform draws over the action box, (rows, |A|).
    fn uniform(&self, rng: &mut AgentRng, rows: usize) -> candle_core::Result<Tensor> {
        let u = uniform_tensor(rng, (rows, self.adim), -1.0, 1.0, &Device::Cpu)?;
        match &self.bounds {
            None => Ok(u),
            Some(b) => b.map(&u),
        }
    }

    /// (μ, log σ) of the pre-squash Gaussian, each (n, |A|).
    pub fn forward(&self, f: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let out = self.mlp.forward(f)?;
        let mean = out.narrow(1, 0, self.adim)?;
        let raw = out.narrow(1, self.adim, self.adim)?;
        let log_std = raw
            .broadcast_mul(&self.log_std_multiplier)?
            .broadcast_add(&self.log_std_offset)?;
        let log_std = agent_core::nn::clamp_log_std(&log_std, LOG_STD_RANGE)?;
        Ok((mean, log_std))
    }

    /// A reparameterised sample a = tanh(μ + σ ε) and log π(a), (n, |A|) and (n,).
    pub fn sample(&self, f: &Tensor, eps: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.forward(f)?;
        let u = (&mean + log_std.exp()?.mul(eps)?)?;
        let logp = agent_core::dist::tanh_gaussian_log_prob_pre(&u, &mean, &log_std)?;
        self.squash(&u, logp)
    }

    /// k reparameterised samples per state: the MLP runs once per state and (μ, log σ) are
    /// repeated (row i·k + j is sample j of state i), `eps` is (n·k, |A|).
    pub fn sample_repeated(
        &self,
        f: &Tensor,
        eps: &Tensor,
        k: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.forward(f)?;
        let (mean, log_std) = (repeat_rows(&mean, k)?, repeat_rows(&log_std, k)?);
        let u = (&mean + log_std.exp()?.mul(eps)?)?;
        let logp = agent_core::dist::tanh_gaussian_log_prob_pre(&u, &mean, &log_std)?;
        self.squash(&u, logp)
    }

    /// tanh(μ), in the action box.
    pub fn mode(&self, f: &Tensor) -> candle_core::Result<Tensor> {
        let a = self.forward(f)?.0.tanh()?;
        match &self.bounds {
            None => Ok(a),
            Some(b) => b.map(&a),
        }
    }
}

fn head(actor: Actor) -> HeadFn {
    Box::new(move |f| actor.mode(f))
}

/// Repeats each row of (n, F) N times → (n·N, F), row i·N + j = row i.
fn repeat_rows(x: &Tensor, times: usize) -> candle_core::Result<Tensor> {
    let (n, f) = x.dims2()?;
    x.unsqueeze(1)?
        .broadcast_as((n, times, f))?
        .contiguous()?
        .reshape((n * times, f))
}

/// CQL's networks, targets, scalars and optimisers.
pub struct CqlLearner {
    config: CqlConfig,
    input: StateInput,
    actor_vm: VarMap,
    critic_vm: VarMap,
    target_vm: VarMap,
    alpha_vm: VarMap,
    alpha_prime_vm: VarMap,
    actor: Actor,
    critic: TwinQ,
    target: TwinQ,
    log_alpha: Tensor,
    log_alpha_prime: Tensor,
    actor_adam: Adam,
    critic_adam: Adam,
    alpha_adam: Adam,
    alpha_prime_adam: Adam,
    noise: AgentRng,
    step: usize,
}

impl CqlLearner {
    /// Networks for `data`, weights and sampling noise from `seed`.
    pub fn new(config: &CqlConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let dev = Device::Cpu;
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 0))?;
        let fdim = input.dim();
        // 2 for driving actions in [−1, 1]; d_z in the relabelled bounds for latent skills.
        let adim = data.action_dim();
        let bounds = data.action_bounds();
        let [actor_vm, critic_vm, alpha_vm, alpha_prime_vm] = [(); 4].map(|_| VarMap::new());
        let actor = Actor::new(
            &ParamBuilder::new(&actor_vm, agent_rng(derive_seed(seed, 1)), &dev),
            fdim,
            adim,
            bounds.as_deref(),
            config,
        )?;
        let cpb = ParamBuilder::new(&critic_vm, agent_rng(derive_seed(seed, 3)), &dev);
        let twin =
            |pb: &ParamBuilder| TwinQ::new(pb, fdim, adim, &config.hidden, Some(SMALL_OUTPUT));
        let critic = twin(&cpb.pp("critic"))?;
        let target_vm = target_copy(&critic_vm)?;
        let target = twin(&ParamBuilder::new(&target_vm, agent_rng(0), &dev).pp("critic"))?;
        let log_alpha = ParamBuilder::new(&alpha_vm, agent_rng(0), &dev).get(
            &[1],
            "log_alpha",
            Init::Const(0.0),
        )?;
        let log_alpha_prime = ParamBuilder::new(&alpha_prime_vm, agent_rng(0), &dev).get(
            &[1],
            "log_alpha_prime",
            Init::Const(1.0),
        )?;
        Ok(Self {
            actor_adam: Adam::with_lr(&[&actor_vm], config.policy_lr)?,
            critic_adam: input.adam_with_encoder(&[&critic_vm], config.qf_lr)?,
            alpha_adam: Adam::with_lr(&[&alpha_vm], config.policy_lr)?,
            alpha_prime_adam: Adam::with_lr(&[&alpha_prime_vm], config.qf_lr)?,
            config: config.clone(),
            input,
            actor_vm,
            critic_vm,
            target_vm,
            alpha_vm,
            alpha_prime_vm,
            actor,
            critic,
            target,
            log_alpha,
            log_alpha_prime,
            noise: agent_rng(derive_seed(seed, 5)),
            step: 0,
        })
    }

    fn eps(&mut self, rows: usize) -> candle_core::Result<Tensor> {
        normal_tensor(&mut self.noise, (rows, self.actor.adim), &Device::Cpu)
    }

    /// The actor (for a hierarchical planner's high level).
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The actor's weights.
    pub fn actor_weights(&self) -> &VarMap {
        &self.actor_vm
    }
}

impl Learner for CqlLearner {
    // ALGO LOGIC: the update (CORL order, see the module docs).
    fn update(&mut self, b: &TransitionBatch, _indices: &[usize]) -> Result<Metrics> {
        let dev = Device::Cpu;
        let c = self.config.clone();
        let (n, k) = (b.len, c.cql_n_actions);
        // The critics are fitted for the executed action: it produced r and s′.
        let a_data = b.executed_tensor(&dev)?;
        let f = self.input.features(&b.obs, n)?;
        let f_sg = f.detach();
        let f_next = self.input.features(&b.next_obs, n)?.detach();
        let mut m = Metrics::new();

        // 1–2. Policy sample and the temperature.
        let eps = self.eps(n)?;
        let (new_a, log_pi) = self.actor.sample(&f_sg, &eps)?;
        let adim = self.actor.adim;
        let target_entropy = c.target_entropy.unwrap_or(-(adim as f64));
        let (alpha, alpha_loss) = if c.use_automatic_entropy_tuning {
            let loss = self
                .log_alpha
                .broadcast_mul(&(log_pi.detach() + target_entropy)?)?
                .mean_all()?
                .neg()?;
            let alpha = scalar(&self.log_alpha.exp()?)? * c.alpha_multiplier;
            (alpha, Some(loss))
        } else {
            (c.alpha_multiplier, None)
        };

        // 3. Policy loss.
        let policy_loss = if self.step < c.bc_steps {
            let logp_data = self.actor.log_prob(&f_sg, &a_data)?;
            ((&log_pi * alpha)? - logp_data)?.mean_all()?
        } else {
            ((&log_pi * alpha)? - self.critic.min(&f_sg, &new_a)?)?.mean_all()?
        };

        // 4–5. TD targets and losses.
        let eps = self.eps(n)?;
        let (next_a, next_logp) = self.actor.sample(&f_next, &eps)?;
        let mut target_q = self.target.min(&f_next, &next_a.detach())?.detach();
        if c.backup_entropy {
            target_q = (target_q - (next_logp.detach() * alpha)?)?;
        }
        // r·1 + 0 is r for every finite r (the defaults give the unscaled target's values).
        let (scale, bias) = (c.reward_scale as f32, c.reward_bias as f32);
        let r: Vec<f32> = b.rewards.iter().map(|&r| r * scale + bias).collect();
        let y = agent_core::dist::td_target(&r, &b.terminals, &target_q, c.gamma)?;
        let (q1, q2) = self.critic.both(&f, &a_data)?;
        let td1 = agent_core::dist::mse(&q1, &y)?;
        let td2 = agent_core::dist::mse(&q2, &y)?;

        // 6. The conservative term: 3N actions per state, all evaluated at s, in one pass per
        // critic (per state: N uniform, N from π(·|s), N from π(·|s′)).
        let rand_a = self.actor.uniform(&mut self.noise, n * k)?;
        let eps = self.eps(n * k)?;
        let (curr_a, curr_logp) = self.actor.sample_repeated(&f_sg, &eps, k)?;
        let eps = self.eps(n * k)?;
        let (next_rep_a, next_rep_logp) = self.actor.sample_repeated(&f_next, &eps, k)?;
        let per_state = |x: Tensor| x.detach().reshape((n, k, adim));
        let all_a = Tensor::cat(
            &[
                per_state(rand_a)?,
                per_state(curr_a)?,
                per_state(next_rep_a)?,
            ],
            1,
        )?
        .reshape((n * 3 * k, adim))?;
        let curr_logp = curr_logp.detach().reshape((n, k))?;
        let next_rep_logp = next_rep_logp.detach().reshape((n, k))?;
        let (all1, all2) = self.critic.many(&f, &all_a, 3 * k)?;
        let split = |q: &Tensor| -> candle_core::Result<(Tensor, Tensor, Tensor)> {
            Ok((
                q.narrow(1, 0, k)?,
                q.narrow(1, k, k)?,
                q.narrow(1, 2 * k, k)?,
            ))
        };
        let ((r1, c1, x1), (r2, c2, x2)) = (split(&all1)?, split(&all2)?);
        let clip = (c.cql_clip_diff_min, c.cql_clip_diff_max);
        let log_uniform = self.actor.log_uniform();
        let diff1 = cql_diff_with(
            &q1,
            &r1,
            &x1,
            &c1,
            &next_rep_logp,
            &curr_logp,
            c.cql_importance_sample,
            c.cql_temp,
            clip,
            log_uniform,
        )?;
        let diff2 = cql_diff_with(
            &q2,
            &r2,
            &x2,
            &c2,
            &next_rep_logp,
            &curr_logp,
            c.cql_importance_sample,
            c.cql_temp,
            clip,
            log_uniform,
        )?;
        let (cql1, cql2, alpha_prime_loss) = if c.cql_lagrange {
            let ap = scalar(&self.log_alpha_prime.exp()?)?.clamp(0.0, 1e6);
            let gap = c.cql_target_action_gap;
            let l1 = ((&diff1 - gap)? * (ap * c.cql_alpha))?;
            let l2 = ((&diff2 - gap)? * (ap * c.cql_alpha))?;
            // α′'s own loss from the detached diffs: −½ α′ cql_alpha Σᵢ (diffᵢ − gap).
            let s = (scalar(&diff1)? + scalar(&diff2)? - 2.0 * gap) * c.cql_alpha;
            let ap_t = self.log_alpha_prime.exp()?.clamp(0.0, 1e6)?;
            let lp = (ap_t * (-0.5 * s))?.sum_all()?;
            m.insert("alpha_prime".into(), ap);
            (l1, l2, Some(lp))
        } else {
            ((&diff1 * c.cql_alpha)?, (&diff2 * c.cql_alpha)?, None)
        };
        let qf_loss = (((&td1 + &td2)? + &cql1)? + &cql2)?;

        // 7. Gradients first, then the steps in CORL's order, then Polyak.
        let g_alpha = alpha_loss.as_ref().map(|l| l.backward()).transpose()?;
        let g_policy = policy_loss.backward()?;
        let g_q = qf_loss.backward()?;
        let g_ap = alpha_prime_loss
            .as_ref()
            .map(|l| l.backward())
            .transpose()?;
        if let Some(g) = &g_alpha {
            self.alpha_adam.step(g)?;
        }
        self.actor_adam.step(&g_policy)?;
        self.critic_adam.step(&g_q)?;
        if let Some(g) = &g_ap {
            self.alpha_prime_adam.step(g)?;
        }
        polyak_update(&self.critic_vm, &self.target_vm, c.soft_target_update_rate)?;
        self.step += 1;

        m.insert("policy_loss".into(), scalar(&policy_loss)?);
        m.insert("qf_loss".into(), scalar(&qf_loss)?);
        m.insert("td_loss".into(), 0.5 * (scalar(&td1)? + scalar(&td2)?));
        m.insert("alpha".into(), alpha);
        if let Some(l) = &alpha_loss {
            m.insert("alpha_loss".into(), scalar(l)?);
        }
        if let Some(l) = &alpha_prime_loss {
            m.insert("alpha_prime_loss".into(), scalar(l)?);
        }
        m.insert("log_pi".into(), scalar(&log_pi)?);
        m.insert("cql_diff".into(), 0.5 * (scalar(&diff1)? + scalar(&diff2)?));
        m.insert("q_data".into(), scalar(&q1)?);
        m.insert("q_rand".into(), scalar(&r1)?);
        m.insert("q_target".into(), scalar(&target_q)?);
        Ok(m)
    }

    fn act(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        let f = self.input.features(states, n)?.detach();
        Ok(self.actor.mode(&f)?)
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![
            ("actor", &self.actor_vm),
            ("critic", &self.critic_vm),
            ("target", &self.target_vm),
            ("alpha", &self.alpha_vm),
            ("alpha_prime", &self.alpha_prime_vm),
        ])
    }

    /// On held-out transitions: the actor mode's squared error on the labels
    /// (`action_loss`, per dimension); the critics' TD error and Monte-Carlo gap (`td_error`,
    /// `mc_gap`, `mc_loss`: Q the online twins' minimum at the executed action, the target
    /// r + γ(1 − d)·min Q_target(s′, mode π(s′)), deterministic, so without the entropy
    /// backup term and without drawing noise). The critics learn the reward scaled by
    /// `reward_scale`: Q and its target are divided by it so the gap is in reward units (a
    /// `reward_bias` b ≠ 0 adds b·Σγᵏ to the gap).
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let dev = Device::Cpu;
        let c = &self.config;
        let mut m =
            agent_core::validation::action_errors(validation, &[], &mut |s, n| self.act(s, n))?;
        let (scale, bias) = (c.reward_scale as f32, c.reward_bias as f32);
        m.extend(agent_core::critic_metrics(validation, c.gamma, &mut |b| {
            let a = b.executed_tensor(&dev)?;
            let f = self.input.features(&b.obs, b.len)?.detach();
            let f_next = self.input.features(&b.next_obs, b.len)?.detach();
            let next_a = self.actor.mode(&f_next)?;
            let target_q = self.target.min(&f_next, &next_a)?;
            let r: Vec<f32> = b.rewards.iter().map(|&r| r * scale + bias).collect();
            let y = agent_core::dist::td_target(&r, &b.terminals, &target_q, c.gamma)?;
            let unscale = |t: Tensor| -> Result<Vec<f32>> {
                Ok(agent_core::validation::values(&t)?
                    .into_iter()
                    .map(|v| v / scale)
                    .collect())
            };
            Ok(agent_core::CriticPrediction {
                q: unscale(self.critic.min(&f, &a)?)?,
                target: unscale(y)?,
            })
        })?);
        Ok(m)
    }
}

impl FlatAgent for CqlConfig {
    const NAME: &'static str = NAME;
    type Learner = CqlLearner;

    fn learner(&self, data: &dyn BatchSource, seed: u64) -> Result<CqlLearner> {
        CqlLearner::new(self, data, seed)
    }

    fn policy_parts(l: &CqlLearner) -> PolicyParts<'_> {
        PolicyParts {
            input: &l.input,
            weights: &l.actor_vm,
            head: head(l.actor.clone()),
        }
    }

    fn head(&self, pb: &ParamBuilder, feature_dim: usize) -> Result<HeadFn> {
        Ok(head(Actor::new(pb, feature_dim, ACTION_DIM, None, self)?))
    }
}

/// CQL as an [`Algorithm`] (agent-core's [`FlatAlgorithm`] over [`CqlConfig`]).
pub type Cql = FlatAlgorithm<CqlConfig>;

/// The registry entry: CQL with `cfg` (a partial TOML table; unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    flat_algorithm::<CqlConfig>(cfg)
}
