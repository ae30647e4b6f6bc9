//! # BC: behaviour cloning
//!
//! The "vanilla Behavior Cloning" baseline of HsO-VP (paper §V-A), after CORL's any-percent BC
//! with `frac = 1.0` (`tinkoff-ai/CORL:algorithms/offline/any_percent_bc.py@6afec90`): a
//! deterministic actor f(s) → MLP (256, 256, ReLU) → tanh, trained with the mean squared error
//! to the dataset action over batch and action dimensions, one Adam step per batch, no target
//! networks. Evaluation acts with π(s), clipped to [−1, 1] (algorithms.md §3).
//!
//! Logged metrics: `loss` (the MSE), `grad_norm` (global norm before any clipping).
//!
//! Implementation details:
//! 1. The dataset action is the expert's noise-free label (the data contract), so BC imitates
//!    the label, not the noisy executed action.
//! 2. Full dataset (no top-fraction filter): the paper does not say it filtered (§3, [U]).
//! 3. Adam lr 1e-4, batch 64 (the paper's, §1.2) instead of CORL's 3e-4 / 256.
//! 4. State input: cached frozen features (`default` preset) or the agent's own encoder
//!    trained end to end by the BC loss (`paper` preset); see `agent_core::features`.

use agent_core::candle_core::{Device, Module};
use agent_core::candle_nn::VarMap;
use agent_core::rng::derive_seed;
use agent_core::train::scalar;
use agent_core::{
    agent_rng, flat_algorithm, Activation, Adam, Algorithm, BatchSource, EncoderConfig, FlatAgent,
    FlatAlgorithm, HeadFn, Learner, Metrics, Mlp, ParamBuilder, PolicyParts, StateBatch,
    StateInput, TransitionBatch, ValidationSet,
};
use anyhow::Result;
use serde::{Deserialize, Serialize};

/// The algorithm's id.
pub const NAME: &str = "bc";

/// BC's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcConfig {
    /// Adam learning rate (default: 1e-4, paper §V-A; CORL uses 3e-4).
    pub lr: f64,
    /// Transitions per update (default: 64, paper §V-A; CORL uses 256).
    pub batch: usize,
    /// Gradient updates (default: 20000).
    pub steps: usize,
    /// Hidden widths of the actor MLP (default: [256, 256], CORL's).
    pub hidden: Vec<usize>,
    /// Global-norm gradient clip (default: none, as CORL).
    pub grad_clip: Option<f64>,
    /// Weights of the steer and accel squared errors (default: [1, 1], CORL's plain mean).
    pub action_weights: Vec<f64>,
    /// Cosine decay of the learning rate to 0 over `steps` (default: false, as CORL).
    pub cosine_decay: bool,
    /// Which action the actor imitates: `label` (the expert's noise-free action) or
    /// `executed` (what was applied where noise was injected) (default: label; see the
    /// module docs).
    pub imitate: agent_core::ActionSource,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end when the data are BEV rasters (default:
    /// `EncoderConfig::default()`; channels, size and measurement length come from the data).
    pub encoder: EncoderConfig,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            batch: 64,
            steps: 20_000,
            hidden: vec![256, 256],
            grad_clip: None,
            action_weights: vec![1.0, 1.0],
            cosine_decay: false,
            imitate: agent_core::ActionSource::Label,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

// ALGO LOGIC: networks.

/// The actor f → MLP → (tanh outside), variables `actor.l{i}`.
fn build_actor(pb: &ParamBuilder, feature_dim: usize, cfg: &BcConfig) -> Result<Mlp> {
    Ok(Mlp::new(
        &pb.pp("actor"),
        feature_dim,
        &cfg.hidden,
        2,
        Activation::Relu,
    )?)
}

fn head(actor: Mlp) -> HeadFn {
    Box::new(move |f| actor.forward(f)?.tanh())
}

/// BC's networks and optimiser.
pub struct BcLearner {
    config: BcConfig,
    input: StateInput,
    actor_vm: VarMap,
    actor: Mlp,
    adam: Adam,
    step: usize,
}

impl BcLearner {
    /// Networks for `data`, weights from `seed`.
    pub fn new(config: &BcConfig, data: &dyn BatchSource, seed: u64) -> Result<Self> {
        anyhow::ensure!(
            config.action_weights.len() == agent_core::ACTION_DIM,
            "action_weights: {} values, one per action dimension (steer, accel) is needed",
            config.action_weights.len()
        );
        let input = StateInput::for_source(data, &config.encoder, derive_seed(seed, 0))?;
        let actor_vm = VarMap::new();
        let pb = ParamBuilder::new(&actor_vm, agent_rng(derive_seed(seed, 1)), &Device::Cpu);
        let actor = build_actor(&pb, input.dim(), config)?;
        let adam = input.adam_with_encoder(&[&actor_vm], config.lr)?;
        Ok(Self {
            config: config.clone(),
            input,
            actor_vm,
            actor,
            adam,
            step: 0,
        })
    }
}

impl Learner for BcLearner {
    // ALGO LOGIC: the update.
    fn update(&mut self, b: &TransitionBatch, _indices: &[usize]) -> Result<Metrics> {
        let f = self.input.features(&b.obs, b.len)?;
        let pred = self.actor.forward(&f)?.tanh()?;
        let loss = agent_core::dist::weighted_mse(
            &pred,
            &b.imitated_tensor(self.config.imitate, &Device::Cpu)?,
            &self.config.action_weights,
        )?;
        if self.config.cosine_decay {
            let c = &self.config;
            self.adam
                .set_lr(agent_core::cosine_decay_lr(c.lr, self.step, c.steps));
        }
        self.step += 1;
        let grad_norm = self.adam.backward_step(&loss, self.config.grad_clip)?;
        Ok(Metrics::from([
            ("loss".to_string(), scalar(&loss)?),
            ("grad_norm".to_string(), grad_norm),
        ]))
    }

    fn act(&self, states: &StateBatch, n: usize) -> Result<agent_core::candle_core::Tensor> {
        let f = self.input.features(states, n)?.detach();
        Ok(self.actor.forward(&f)?.tanh()?)
    }

    fn varmaps(&self) -> Vec<(&str, &VarMap)> {
        self.input.with_encoder(vec![("actor", &self.actor_vm)])
    }

    fn reads_next_states(&self) -> bool {
        false
    }

    /// The held-out action error on the labels, weighted as the training loss (`loss`), and
    /// per dimension.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let mut m = agent_core::validation::action_errors(
            validation,
            &self.config.action_weights,
            &mut |s, n| self.act(s, n),
        )?;
        if let Some(v) = m.remove("action_loss") {
            m.insert("loss".into(), v);
        }
        Ok(m)
    }
}

impl FlatAgent for BcConfig {
    const NAME: &'static str = NAME;
    type Learner = BcLearner;

    fn learner(&self, data: &dyn BatchSource, seed: u64) -> Result<BcLearner> {
        BcLearner::new(self, data, seed)
    }

    fn policy_parts(l: &BcLearner) -> PolicyParts<'_> {
        PolicyParts {
            input: &l.input,
            weights: &l.actor_vm,
            head: head(l.actor.clone()),
        }
    }

    fn head(&self, pb: &ParamBuilder, feature_dim: usize) -> Result<HeadFn> {
        Ok(head(build_actor(pb, feature_dim, self)?))
    }
}

/// BC as an [`Algorithm`] (agent-core's [`FlatAlgorithm`] over [`BcConfig`]).
pub type Bc = FlatAlgorithm<BcConfig>;

/// The registry entry: BC with `cfg` (a partial TOML table; unknown keys are an error).
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    flat_algorithm::<BcConfig>(cfg)
}
