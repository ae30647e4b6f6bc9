//! [`FlatAlgorithm`]: the [`Algorithm`] plumbing every flat planner (BC, MARWIL, CQL, IQL)
//! shares, written once.
//!
//! A flat planner is a config type that implements [`FlatAgent`]: how to build its
//! [`Learner`] (networks and optimisers), which parts of a trained learner make its
//! [`FlatPolicy`] ([`PolicyParts`]), and how to rebuild the policy head from a checkpoint's
//! config. [`FlatAlgorithm`] then supplies the rest as CORL's files do in each script: the
//! config as JSON, the update [`Schedule`] (read from the config's `steps`, `batch` and
//! `log_every`, which every flat config names alike), the seeded training loop ([`fit`],
//! batches drawn from seed stream 2 of the training seed), the evaluation policy and loading
//! checkpoints ([`load_flat_policy`]). An agent crate keeps only its config, networks and
//! `update`.

use std::path::Path;

use anyhow::Result;
use serde::{de::DeserializeOwned, Serialize};

use anyhow::Context;
use candle_nn::VarMap;

use crate::algorithm::{config_from_toml, Algorithm, LearnedPolicy, ProgressFn, Trained};
use crate::data::BatchSource;
use crate::features::StateInput;
use crate::nn::ParamBuilder;
use crate::policy::{load_flat_policy, FlatPolicy, HeadFn};
use crate::rng::{agent_rng, derive_seed};
use crate::train::{fit, Learner};

/// How many updates a flat planner runs, on batches of what size, and how often it logs: the
/// config fields of these names (other fields are ignored).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize)]
pub struct Schedule {
    /// Gradient updates.
    pub steps: usize,
    /// Transitions per update.
    pub batch: usize,
    /// Metrics are averaged and reported every this many updates.
    pub log_every: usize,
}

impl Schedule {
    /// The schedule named by `config`'s fields `steps`, `batch` and `log_every`.
    pub fn of<C: Serialize>(config: &C) -> Result<Self> {
        serde_json::from_value(serde_json::to_value(config)?)
            .context("a flat planner's config names its schedule steps, batch and log_every")
    }
}

/// What a trained learner hands to its evaluation policy.
pub struct PolicyParts<'a> {
    /// The state input (its encoder is the policy's).
    pub input: &'a StateInput,
    /// The variables the head reads (saved as `policy.safetensors`).
    pub weights: &'a VarMap,
    /// The deterministic action head.
    pub head: HeadFn,
}

/// A flat planner, implemented by its config type.
pub trait FlatAgent: Clone + std::fmt::Debug + Default + Serialize + DeserializeOwned {
    /// The algorithm's id (result rows, the registry, checkpoints).
    const NAME: &'static str;
    /// Its networks and optimisers.
    type Learner: Learner;
    /// A fresh learner for `data`, weights and noise from `seed`.
    fn learner(&self, data: &dyn BatchSource, seed: u64) -> Result<Self::Learner>;
    /// The parts of a trained learner's evaluation policy.
    fn policy_parts(learner: &Self::Learner) -> PolicyParts<'_>;
    /// The policy head of this config, its variables created in `pb` for features of width
    /// `feature_dim` (weights are filled from the checkpoint afterwards).
    fn head(&self, pb: &ParamBuilder, feature_dim: usize) -> Result<HeadFn>;

    /// The evaluation policy of `learner` (trained with this config): its encoder, then its
    /// head; the config is written with every checkpoint.
    fn policy(&self, learner: &Self::Learner) -> Result<FlatPolicy> {
        let parts = Self::policy_parts(learner);
        Ok(FlatPolicy::new(
            Self::NAME,
            parts.input.featuriser()?,
            parts.weights.clone(),
            parts.head,
            serde_json::to_value(self)?,
        ))
    }
}

/// A flat planner as an [`Algorithm`].
#[derive(Clone, Debug, Default)]
pub struct FlatAlgorithm<C> {
    /// The config.
    pub config: C,
}

impl<C: FlatAgent> Algorithm for FlatAlgorithm<C> {
    fn name(&self) -> &'static str {
        C::NAME
    }

    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).expect("config serialises")
    }

    fn train_with(
        &self,
        data: &dyn BatchSource,
        validation: Option<&dyn BatchSource>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        let mut learner = self.config.learner(data, seed)?;
        let mut rng = agent_rng(derive_seed(seed, 2));
        let s = Schedule::of(&self.config)?;
        let validation = validation.map(crate::validation::ValidationSet::new);
        let (metrics, history) = fit(
            &mut learner,
            data,
            validation.as_ref(),
            &mut rng,
            s.steps,
            s.batch,
            s.log_every,
            C::NAME,
            progress,
        )?;
        Ok(Trained {
            policy: Box::new(self.config.policy(&learner)?),
            metrics,
            history,
        })
    }

    fn load(&self, dir: &Path) -> Result<Box<dyn LearnedPolicy>> {
        let p = load_flat_policy::<C>(C::NAME, dir, |cfg, pb, fdim| cfg.head(pb, fdim))?;
        Ok(Box::new(p))
    }
}

/// A registry entry: the flat planner `C` configured by `cfg` (a partial TOML table; unknown
/// keys are an error).
pub fn flat_algorithm<C: FlatAgent + 'static>(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    Ok(Box::new(FlatAlgorithm::<C> {
        config: config_from_toml(cfg)?,
    }))
}
