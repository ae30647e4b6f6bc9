//! # IQL: implicit Q-learning
//!
//! Kostrikov, Nair, Levine, "Offline Reinforcement Learning with Implicit Q-Learning",
//! arXiv 2110.06169; references the official JAX code
//! (`ikostrikov/implicit_q_learning:learner.py@5a8b031`, `critic.py`, `policy.py@e3d4e61`) and
//! CORL's port (`tinkoff-ai/CORL:algorithms/offline/iql.py@6afec90`); algorithms.md §6.
//!
//! Networks: twin Q₁, Q₂ on concat(f(s), a) and V(s), MLPs 256-256; target twin Q̄ (a real
//! copy, Polyak ρ = 0.005); a Gaussian actor with mean tanh(MLP(s)) and a state-independent
//! log σ (init 0, clamped to the official [−5, 2]), actions scored under the unsquashed Normal.
//! Per batch:
//!
//! - value: u = sg(min(Q̄₁, Q̄₂)(s, a)) − V(s); L_V = mean(|τ − 1[u < 0]|·u²);
//! - critic: y = r + γ(1 − terminal)·sg(V(s′)); L_Q = ½ Σᵢ MSE(Qᵢ(s, a), y) (CORL's mean);
//! - actor (AWR): w = min(exp(β·sg(u)), 100); L_π = −mean(w · Σ_d log N(a_d; μ_d, σ_d)),
//!   a the imitated action (`imitate`); with `advantage_of_imitated`, u is that action's own
//!   advantage sg(min(Q̄₁, Q̄₂)(s, a) − V(s)) rather than the executed action's.
//!
//! Evaluation acts with clip(μ(s), −1, 1).
//!
//! The same learner serves any action width ([`BatchSource::action_dim`]): 2-d driving
//! actions, and the d_z-dimensional latent skills of a relabelled source
//! ([`agent_core::LatentDataset`]) for the hierarchical planners' high level, with
//! `actor_mean = "linear"` since latents are unbounded.
//!
//! Logged metrics: `value_loss`, `q_loss`, `actor_loss`, `adv_mean` (the advantage in the
//! actor's weights), `weight_mean`, `q_mean`, `v_mean`, `actor_lr`.
//!
//! Implementation details:
//! 1. Update order: CORL's. All three losses are built from the weights before this batch
//!    (V(s′) of the old V in the TD target, the advantage of the old V and the old target in
//!    the actor's weights); their gradients are taken, then V, Q and the actor step, then the
//!    Polyak update. candle's gradients read the weights at backward time, so every backward
//!    runs before any step.
//! 2. τ = 0.7, β = 3.0 (the official Gym-locomotion config, which algorithms.md §6 advises);
//!    `EXP_ADV_MAX` = 100; actor cosine decay over the run's real number of steps; lr 1e-4
//!    and batch 64 (the paper's) instead of 3e-4 / 256.
//! 3. The TD mask is 1 − terminal only: a timeout still bootstraps (official IQL).
//! 4. With an end-to-end encoder (`paper` preset) the encoder belongs to the critic and is
//!    trained by L_Q alone; V, the actor and the targets read its features detached.
//! 5. Rewards are used as recorded (the official code rescales D4RL rewards per domain).

use agent_core::candle_core::{Device, Module, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::rng::derive_seed;
use agent_core::train::scalar;
use agent_core::{
    agent_rng, flat_algorithm, polyak_update, target_copy, Activation, Adam, Algorithm,
    BatchSource, EncoderConfig, FlatAgent, FlatAlgorithm, HeadFn, Init, Learner, Metrics, Mlp,
    ParamBuilder, PolicyParts, StateBatch, StateInput, TransitionBatch, TwinQ, ValidationSet,
    ACTION_DIM,
};
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "iql";

/// The cap on the advantage weights (official `EXP_ADV_MAX`).
pub const EXP_ADV_MAX: f64 = 100.0;

/// The official actor's log σ range (CORL's port uses [−20, 2], agent-core's default).
pub const LOG_STD_RANGE: (f32, f32) = (-5.0, 2.0);

/// IQL's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IqlConfig {
    /// Adam learning rate of the actor, V and Q (default: 1e-4, the paper's; reference 3e-4).
    pub lr: f64,
    /// Transitions per update (default: 64, the paper's; CORL 256).
    pub batch: usize,
    /// Gradient updates (default: 20000); also the length of the actor's cosine decay.
    pub steps: usize,
    /// Discount γ (default: 0.99).
    pub gamma: f64,
    /// Expectile τ of the value loss (default: 0.7, official Gym locomotion).
    pub expectile: f64,
    /// Inverse temperature β of the advantage weights (default: 3.0, official Gym locomotion).
    pub beta: f64,
    /// Cap on the advantage weights (default: 100.0, `EXP_ADV_MAX`).
    pub weight_cap: f64,
    /// Polyak rate ρ of the target critics (default: 0.005).
    pub tau: f64,
    /// Cosine decay of the actor's learning rate over `steps` (default: true, both references).
    pub actor_cosine_decay: bool,
    /// Hidden widths of every MLP (default: [256, 256]).
    pub hidden: Vec<usize>,
    /// Which action the actor imitates: `label` (the expert's noise-free action) or
    /// `executed` (what was applied where noise was injected) (default: label; see the
    /// module docs).
    pub imitate: agent_core::ActionSource,
    /// Which action's advantage weights the actor's log-likelihood: `false` (default, the
    /// official IQL's) the executed action's, A(s, a_executed), whatever the actor imitates;
    /// `true` the imitated action's own, A(s, a_imitated) = min Q̄(s, a_imitated) − V(s), so
    /// that the actor's target and its weight are of one action (the hierarchical planners'
    /// high level, which imitates the label latents: agent-core's `skills` docs). Both are one
    /// for a batch whose two actions agree.
    pub advantage_of_imitated: bool,
    /// The actor's mean: `tanh` (μ = tanh(MLP(s)), for actions in [−1, 1], the official
    /// one) or `linear` (μ = MLP(s), for unbounded latent skills, where a tanh would cap the
    /// skill space at ±1) (default: tanh).
    pub actor_mean: ActorMean,
    /// Gaussian components of the actor (default: 1, one Gaussian; K > 1: a K-component
    /// mixture with a state-dependent σ per component, whose log-likelihood is the mixture's
    /// and whose deterministic action is the mean of its most likely component: HsO-VP's
    /// high level, the marginal E_{y∼p(y|s)} p(z|s, y) of its priors).
    pub mixture_components: usize,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end on BEV data (default: `EncoderConfig::default()`).
    pub encoder: EncoderConfig,
}

impl Default for IqlConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            batch: 64,
            steps: 20_000,
            gamma: 0.99,
            expectile: 0.7,
            beta: 3.0,
            weight_cap: EXP_ADV_MAX,
            tau: 0.005,
            actor_cosine_decay: true,
            hidden: vec![256, 256],
            imitate: agent_core::ActionSource::Label,
            advantage_of_imitated: false,
            actor_mean: ActorMean::Tanh,
            mixture_components: 1,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

// ALGO LOGIC: networks.

/// How the actor's mean is bounded ([`IqlConfig::actor_mean`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorMean {
    /// μ = tanh(MLP(s)): actions in [−1, 1].
    #[default]
    Tanh,
    /// μ = MLP(s): unbounded actions (latent skills).
    Linear,
}

/// The actor: one Gaussian, μ = tanh(MLP(f)) (or MLP(f), [`ActorMean::Linear`]) with a
/// state-independent log σ, or a mixture of Gaussians ([`IqlConfig::mixture_components`]),
/// over actions of any width.
#[derive(Clone, Debug)]
pub struct Actor {
    net: ActorNet,
}

#[derive(Clone, Debug)]
enum ActorNet {
    Gaussian {
        mlp: Mlp,
        log_std: Tensor,
        mean_kind: ActorMean,
    },
    /// A trunk (ReLU after its last layer), K logits and K (μ, log σ) heads in one layer.
    Mixture {
        trunk: Mlp,
        option: agent_core::Linear,
        heads: agent_core::Linear,
        k: usize,
        d: usize,
    },
}

impl Actor {
    /// The actor of `cfg` for features of width `fdim` and actions of width `adim`, its
    /// variables under `actor.` in `pb` (`actor.mlp.*`, `actor.log_std`; a mixture's
    /// `actor.trunk.*`, `actor.option.*`, `actor.heads.*`).
    pub fn new(pb: &ParamBuilder, fdim: usize, adim: usize, cfg: &IqlConfig) -> Result<Self> {
        let pb = pb.pp("actor");
        let net = if cfg.mixture_components > 1 {
            anyhow::ensure!(
                !cfg.hidden.is_empty(),
                "a mixture actor needs hidden layers"
            );
            let (inner, last) = cfg.hidden.split_at(cfg.hidden.len() - 1);
            let k = cfg.mixture_components;
            ActorNet::Mixture {
                trunk: Mlp::new(&pb.pp("trunk"), fdim, inner, last[0], Activation::Relu)?,
                option: agent_core::Linear::new(&pb.pp("option"), last[0], k)?,
                heads: agent_core::Linear::new(&pb.pp("heads"), last[0], k * 2 * adim)?,
                k,
                d: adim,
            }
        } else {
            ActorNet::Gaussian {
                mlp: Mlp::new(&pb.pp("mlp"), fdim, &cfg.hidden, adim, Activation::Relu)?,
                log_std: pb.get(&[adim], "log_std", Init::Const(0.0))?,
                mean_kind: cfg.actor_mean,
            }
        };
        Ok(Self { net })
    }

    /// A mixture's (logits (n, K), μ (n, K, d), log σ (n, K, d)).
    fn components(
        trunk: &Mlp,
        option: &agent_core::Linear,
        heads: &agent_core::Linear,
        k: usize,
        d: usize,
        f: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Tensor, Tensor)> {
        let t = trunk.forward(f)?.relu()?;
        let n = t.dim(0)?;
        let h = heads.forward(&t)?.reshape((n, k, 2 * d))?;
        let mean = h.narrow(2, 0, d)?.contiguous()?;
        let log_std =
            agent_core::nn::clamp_log_std(&h.narrow(2, d, d)?, LOG_STD_RANGE)?.contiguous()?;
        Ok((option.forward(&t)?, mean, log_std))
    }

    /// The deterministic action, (n, |A|): μ(f), or the mean of the most likely component.
    pub fn mean(&self, f: &Tensor) -> agent_core::candle_core::Result<Tensor> {
        Ok(self.mean_and_component(f)?.0)
    }

    /// [`Actor::mean`] and, for a mixture, the index of the component it is the mean of,
    /// (n,) u32 (`None` for one Gaussian).
    pub fn mean_and_component(
        &self,
        f: &Tensor,
    ) -> agent_core::candle_core::Result<(Tensor, Option<Tensor>)> {
        match &self.net {
            ActorNet::Gaussian { mlp, mean_kind, .. } => {
                let out = mlp.forward(f)?;
                let mean = match mean_kind {
                    ActorMean::Tanh => out.tanh()?,
                    ActorMean::Linear => out,
                };
                Ok((mean, None))
            }
            ActorNet::Mixture {
                trunk,
                option,
                heads,
                k,
                d,
            } => {
                let (logits, mean, _) = Self::components(trunk, option, heads, *k, *d, f)?;
                let (component, y) = agent_core::dist::argmax_one_hot(&logits)?;
                let mean = mean.broadcast_mul(&y.unsqueeze(2)?)?.sum(1)?;
                Ok((mean, Some(component)))
            }
        }
    }

    /// log π(a|f) summed over action dims, (n,): a Gaussian's, or the mixture's
    /// log Σ_k π_k N(a; μ_k, σ_k).
    pub fn log_prob(&self, f: &Tensor, a: &Tensor) -> agent_core::candle_core::Result<Tensor> {
        match &self.net {
            ActorNet::Gaussian { log_std, .. } => {
                let mean = self.mean(f)?;
                let log_std = agent_core::nn::clamp_log_std(log_std, LOG_STD_RANGE)?
                    .unsqueeze(0)?
                    .broadcast_as(mean.shape())?
                    .contiguous()?;
                agent_core::dist::gaussian_log_prob(a, &mean, &log_std)
            }
            ActorNet::Mixture {
                trunk,
                option,
                heads,
                k,
                d,
            } => {
                let (logits, mean, log_std) = Self::components(trunk, option, heads, *k, *d, f)?;
                let n = a.dim(0)?;
                let a = a.unsqueeze(1)?.broadcast_as((n, *k, *d))?.contiguous()?;
                let per = agent_core::dist::gaussian_log_prob(&a, &mean, &log_std)?;
                let log_w = agent_core::candle_nn::ops::log_softmax(
                    &logits,
                    agent_core::candle_core::D::Minus1,
                )?;
                (per + log_w)?.log_sum_exp(agent_core::candle_core::D::Minus1)
            }
        }
    }
}

fn head(actor: Actor) -> HeadFn {
    Box::new(move |f| actor.mean(f))
}

/// IQL's networks, targets and optimisers.
pub struct IqlLearner {
    config: IqlConfig,
    input: StateInput,
    actor_vm: VarMap,
    critic_vm: VarMap,
    target_vm: VarMap,
    value_vm: VarMap,
    actor: Actor,
    critic: TwinQ,
    target: TwinQ,
    value: Mlp,
    actor_adam: Adam,
    critic_adam: Adam,
    value_adam: Adam,
    step: usize,
}

impl IqlLearner {
    /// Networks for `data`, weights from `seed`.
    pub fn new(config: &IqlConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        let dev = Device::Cpu;
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 0))?;
        let fdim = input.dim();
        // 2 for driving actions, d_z for a relabelled skill source.
        let adim = data.action_dim();
        let (actor_vm, critic_vm, value_vm) = (VarMap::new(), VarMap::new(), VarMap::new());
        let actor = Actor::new(
            &ParamBuilder::new(&actor_vm, agent_rng(derive_seed(seed, 1)), &dev),
            fdim,
            adim,
            config,
        )?;
        let cpb = ParamBuilder::new(&critic_vm, agent_rng(derive_seed(seed, 3)), &dev);
        let critic = TwinQ::new(&cpb.pp("critic"), fdim, adim, &config.hidden, None)?;
        let vpb = ParamBuilder::new(&value_vm, agent_rng(derive_seed(seed, 4)), &dev);
        let value = Mlp::new(&vpb.pp("value"), fdim, &config.hidden, 1, Activation::Relu)?;
        let target_vm = target_copy(&critic_vm)?;
        let tpb = ParamBuilder::new(&target_vm, agent_rng(0), &dev);
        let target = TwinQ::new(&tpb.pp("critic"), fdim, adim, &config.hidden, None)?;
        Ok(Self {
            actor_adam: Adam::with_lr(&[&actor_vm], config.lr)?,
            critic_adam: input.adam_with_encoder(&[&critic_vm], config.lr)?,
            value_adam: Adam::with_lr(&[&value_vm], config.lr)?,
            config: config.clone(),
            input,
            actor_vm,
            critic_vm,
            target_vm,
            value_vm,
            actor,
            critic,
            target,
            value,
            step: 0,
        })
    }
}

impl IqlLearner {
    /// The actor (for a hierarchical planner's high level).
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The actor's weights.
    pub fn actor_weights(&self) -> &VarMap {
        &self.actor_vm
    }
}

impl Learner for IqlLearner {
    // ALGO LOGIC: the update (CORL order, see the module docs).
    fn update(&mut self, b: &TransitionBatch, _indices: &[usize]) -> Result<Metrics> {
        let dev = Device::Cpu;
        let c = self.config.clone();
        let n = b.len;
        // Q, V and the advantage are for the executed action (it produced r and s′).
        let a = b.executed_tensor(&dev)?;
        let a_imitated = b.imitated_tensor(c.imitate, &dev)?;
        let f = self.input.features(&b.obs, n)?;
        let f_sg = f.detach();
        let f_next = self.input.features(&b.next_obs, n)?.detach();

        // Value: expectile regression of V(s) on the target min-Q.
        let target_q = self.target.min(&f_sg, &a)?.detach();
        let v = self.value.forward(&f_sg)?.squeeze(1)?;
        let adv = (&target_q - &v)?;
        let value_loss = agent_core::dist::expectile_loss(&adv, c.expectile)?;

        // Critic: TD to r + γ(1 − d)·V(s′) with the pre-update V.
        let next_v = self.value.forward(&f_next)?.squeeze(1)?.detach();
        let y = agent_core::dist::td_target(&b.rewards, &b.terminals, &next_v, c.gamma)?;
        let (q1, q2) = self.critic.both(&f, &a)?;
        let q_loss = ((agent_core::dist::mse(&q1, &y)? + agent_core::dist::mse(&q2, &y)?)? * 0.5)?;

        // Actor: advantage-weighted regression with the capped weights, of the executed
        // action's advantage or (`advantage_of_imitated`) of the imitated action's own.
        let imitated = match c.imitate {
            agent_core::ActionSource::Label => &b.actions,
            agent_core::ActionSource::Executed => &b.executed,
        };
        let adv = if c.advantage_of_imitated && *imitated != b.executed {
            (self.target.min(&f_sg, &a_imitated)?.detach() - &v)?
        } else {
            adv
        };
        let w = agent_core::dist::capped_exp_weights(&adv, c.beta, c.weight_cap)?;
        let actor_loss = w
            .mul(&self.actor.log_prob(&f_sg, &a_imitated)?)?
            .mean_all()?
            .neg()?;

        let gv = value_loss.backward()?;
        let gq = q_loss.backward()?;
        let gpi = actor_loss.backward()?;
        self.value_adam.step(&gv)?;
        self.critic_adam.step(&gq)?;
        self.step += 1;
        let lr = if c.actor_cosine_decay {
            agent_core::cosine_decay_lr(c.lr, self.step - 1, c.steps)
        } else {
            c.lr
        };
        self.actor_adam.set_lr(lr);
        self.actor_adam.step(&gpi)?;
        polyak_update(&self.critic_vm, &self.target_vm, c.tau)?;

        Ok(Metrics::from([
            ("value_loss".to_string(), scalar(&value_loss)?),
            ("q_loss".to_string(), scalar(&q_loss)?),
            ("actor_loss".to_string(), scalar(&actor_loss)?),
            ("adv_mean".to_string(), scalar(&adv)?),
            ("weight_mean".to_string(), scalar(&w)?),
            ("q_mean".to_string(), scalar(&q1)?),
            ("v_mean".to_string(), scalar(&v)?),
            ("actor_lr".to_string(), lr),
        ]))
    }

    fn act(&self, states: &StateBatch, n: usize) -> Result<Tensor> {
        let f = self.input.features(states, n)?.detach();
        Ok(self.actor.mean(&f)?)
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![
            ("actor", &self.actor_vm),
            ("critic", &self.critic_vm),
            ("target", &self.target_vm),
            ("value", &self.value_vm),
        ])
    }

    /// On held-out transitions: the actor mean's squared error on the labels
    /// (`action_loss`, per dimension for driving actions); the critic's TD error to its own
    /// target r + γ(1 − d)·V(s′) and its gap to the discounted Monte-Carlo return
    /// (`td_error`, `mc_gap`, `mc_loss`, with Q the online twins' minimum at the executed
    /// action); and the value's expectile loss against the target twins (`value_error`, a
    /// diagnostic: it grows with the values, as the TD error does).
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let dev = Device::Cpu;
        let c = &self.config;
        let mut m =
            agent_core::validation::action_errors(validation, &[], &mut |s, n| self.act(s, n))?;
        m.extend(agent_core::critic_metrics(validation, c.gamma, &mut |b| {
            let a = b.executed_tensor(&dev)?;
            let f = self.input.features(&b.obs, b.len)?.detach();
            let f_next = self.input.features(&b.next_obs, b.len)?.detach();
            let next_v = self.value.forward(&f_next)?.squeeze(1)?;
            let y = agent_core::dist::td_target(&b.rewards, &b.terminals, &next_v, c.gamma)?;
            Ok(agent_core::CriticPrediction {
                q: agent_core::validation::values(&self.critic.min(&f, &a)?)?,
                target: agent_core::validation::values(&y)?,
            })
        })?);
        m.extend(validation.mean_over_transitions(&mut |b, _| {
            let a = b.executed_tensor(&dev)?;
            let f = self.input.features(&b.obs, b.len)?.detach();
            let adv = (self.target.min(&f, &a)? - self.value.forward(&f)?.squeeze(1)?)?;
            let value_loss = agent_core::dist::expectile_loss(&adv, c.expectile)?;
            Ok(Metrics::from([(
                "value_error".to_string(),
                scalar(&value_loss)?,
            )]))
        })?);
        Ok(m)
    }
}

impl FlatAgent for IqlConfig {
    const NAME: &'static str = NAME;
    type Learner = IqlLearner;

    fn learner(&self, data: &dyn BatchSource, seed: u64) -> Result<IqlLearner> {
        IqlLearner::new(self, data, seed)
    }

    fn policy_parts(l: &IqlLearner) -> PolicyParts<'_> {
        PolicyParts {
            input: &l.input,
            weights: &l.actor_vm,
            head: head(l.actor.clone()),
        }
    }

    fn head(&self, pb: &ParamBuilder, feature_dim: usize) -> Result<HeadFn> {
        Ok(head(Actor::new(pb, feature_dim, ACTION_DIM, self)?))
    }
}

/// IQL as an [`Algorithm`] (agent-core's [`FlatAlgorithm`] over [`IqlConfig`]).
pub type Iql = FlatAlgorithm<IqlConfig>;

/// The registry entry: IQL with `cfg` (a partial TOML table; unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    flat_algorithm::<IqlConfig>(cfg)
}
