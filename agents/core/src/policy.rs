//! [`FlatPolicy`]: the evaluation-time policy of every flat planner, the encoder (frozen and
//! shared, or trained end to end) followed by the planner's deterministic action head.
//!
//! A checkpoint directory holds `config.json` (the agent's config), `policy.safetensors` (the
//! head's weights) and `encoder/` ([`Featuriser::save`]: encoder config, measurement
//! normaliser, weights). [`load_flat_policy`] rebuilds the head from the config, then fills it.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Tensor;
use candle_nn::VarMap;
use serde::{de::DeserializeOwned, Serialize};
use sim::env::Action;

use crate::algorithm::LearnedPolicy;
use crate::checkpoint::{load_config, load_parts, save_checkpoint, weight_budget};
use crate::features::Featuriser;
use crate::obs::Observation;

/// Features (n, F) → deterministic actions (n, 2), before the final clip.
pub type HeadFn = Box<dyn Fn(&Tensor) -> candle_core::Result<Tensor> + Send>;

/// Encoder, then head: a flat planner at evaluation.
pub struct FlatPolicy {
    name: &'static str,
    featuriser: Featuriser,
    head_weights: VarMap,
    head: HeadFn,
    config: serde_json::Value,
}

impl FlatPolicy {
    /// A policy of algorithm `name` whose head `head` reads the weights in `head_weights`;
    /// `config` (the agent's config as JSON) is written with every checkpoint.
    pub fn new(
        name: &'static str,
        featuriser: Featuriser,
        head_weights: VarMap,
        head: HeadFn,
        config: serde_json::Value,
    ) -> Self {
        Self {
            name,
            featuriser,
            head_weights,
            head,
            config,
        }
    }

    /// The encoder.
    pub fn featuriser(&self) -> &Featuriser {
        &self.featuriser
    }

    /// Actions (n, 2) ∈ [−1, 1] from features.
    pub fn act_features(&self, features: &Tensor) -> Result<Tensor> {
        Ok((self.head)(features)?.detach().clamp(-1.0f32, 1.0f32)?)
    }
}

impl LearnedPolicy for FlatPolicy {
    fn name(&self) -> &str {
        self.name
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, obs: &Observation) -> Result<Action> {
        Ok(self.act_batch(std::slice::from_ref(obs))?[0])
    }

    /// One encoder pass and one head pass for all episodes.
    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Action>> {
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        let f = self.featuriser.encode_observations(obs)?;
        let a = self.act_features(&f)?.to_vec2::<f32>()?;
        Ok(a.into_iter().map(|r| Action::new(r[0], r[1])).collect())
    }

    fn save(&self, dir: &Path) -> Result<()> {
        save_checkpoint(dir, &self.config, &[("policy", &self.head_weights)])?;
        self.featuriser.save(&dir.join("encoder"))
    }

    /// Encoder and head are pure functions of the observation.
    fn stateless(&self) -> bool {
        true
    }
}

/// Loads a [`FlatPolicy`] checkpoint: reads the config, lets `build` create the head's
/// variables (any initial values) in a fresh map and return the head, then fills the map from
/// `policy.safetensors` and loads the encoder.
pub fn load_flat_policy<C: DeserializeOwned + Serialize>(
    name: &'static str,
    dir: &Path,
    build: impl FnOnce(&C, &crate::nn::ParamBuilder, usize) -> Result<HeadFn>,
) -> Result<FlatPolicy> {
    let config: C = load_config(dir)?;
    let featuriser = Featuriser::load(&dir.join("encoder"))?;
    let mut vm = VarMap::new();
    let weights = dir.join("policy.safetensors");
    let pb = crate::nn::ParamBuilder::new(&vm, crate::rng::agent_rng(0), &candle_core::Device::Cpu)
        .with_budget(weight_budget(&weights)?);
    let head = build(&config, &pb, featuriser.feature_dim()).with_context(|| {
        format!(
            "building the policy of {} for {}",
            dir.join(crate::checkpoint::CONFIG_FILE).display(),
            weights.display()
        )
    })?;
    load_parts(dir, &mut [("policy", &mut vm)])?;
    let json = serde_json::to_value(&config)?;
    Ok(FlatPolicy::new(name, featuriser, vm, head, json))
}
