//! # HsO-VP: hierarchical skills for offline vehicle planning
//!
//! Paper: "Boosting Offline Reinforcement Learning for Autonomous Driving with Hierarchical
//! Latent Skills" (arXiv 2309.13614; `../shared/paper/hsovp.tex`); algorithms.md §9.
//!
//! Stages (paper §IV; each choice where the paper is silent is named and sourced):
//!
//! 0. **Filtering** (§IV-B): on the traffic-free skill data, the c-step action vectors of
//!    every window, k-means into 6 clusters (seeded) and a balanced farthest-point selection
//!    keeping `keep_share` (0.5) of them (`agent_core::filter`); the sizes before and after
//!    and each cluster's distance threshold are written beside the skill model
//!    (`filter.json`).
//! 1. **Skill model** ([`model`]): the two-branch VAE on the kept windows, a shared stage
//!    (one per training seed, reused by all four rows).
//! 2. **Relabelling** (§IV-D): every window of the row's data (with traffic, unfiltered; the
//!    test town's for the transfer row) labelled with the deterministic (y*, z = μ_{y*}),
//!    the same hard rule the policy acts with; returns Σ_{t<c} γᵗ rₜ with the per-step γ =
//!    γ_high^(1/c) = 0.99, γ_high = γ^c for bootstrapping (as OPAL's, algorithms.md §8.2; the
//!    per-step γ is derived from the one key `high.gamma`, as the held-out Monte-Carlo return
//!    derives it, rather than a second key that could disagree); two latents a window, of its
//!    executed actions (which the critic scores) and of its labels (which the high level's
//!    actor imitates, weighted by their own advantage; [`agent_core::skills`] says why).
//! 3. **High level**: agent-iql's IQL with a K-component mixture actor whose trunk and heads
//!    are the priors' architecture and start from the priors' trained weights (the paper's
//!    "initialised with the learned priors E_{y∼p(y|s)} p(z|s, y)"); its AWR log-likelihood is
//!    the mixture's log-density, and it acts with the mean of its most likely component.
//! 4. **Low-level fine-tune** (eq. 4): −Σₜ log π_l(aₜ|sₜ, z) of the decoder on every window
//!    of the row's data with its relabelled z fixed, `bc_steps` updates at `bc_lr`: z the
//!    latent of the actions it reconstructs (the skill model's `imitate`, labels by default).
//!
//! Rows: `hsovp_raw` (priors + decoder, no downstream training), `hsovp_wo_bc` (stages
//! 0–3), `hsovp` (0–4), `hsovp_tran` (0–4 with stages 2–4 on the test town's transfer data;
//! Table II only). Stages 0–1 are one shared stage per training seed (`hsovp-skills`), and
//! stages 2–3 another per training seed and data (`hsovp-high`): HsO-VP and HsO-VP w/o BC
//! train the same high level on the same relabelled data (they differ in stage 4 only), so
//! they share it bit for bit instead of training it twice.
//!
//! **Held-out validation** ([`agent_core::validation`]). With held-out episodes
//! ([`agent_core::HeldOut`]) every trained stage scores them at every log step, beside its
//! training metrics (as `val_<name>`): the skill model, on the held-out traffic-free windows
//! filtered as the training windows are (the same k-means and balanced selection, from a
//! constant seed; all of them when they are fewer than the clusters), reports eq. 3's terms
//! (`val_skill_nll`, `val_skill_kl_y`, `val_skill_kl_z`, `val_skill_loss`) and the decoder's
//! action error with the relabelling latent (`val_skill_action_mse`; [`model`]); the high
//! level, on the held-out windows of the row's data relabelled by the same hard rule,
//! reports IQL's validation (the actor's latent error, the critic's TD error and its gap to
//! the semi-MDP Monte-Carlo return); the decoder fine-tune reports its NLL and action error
//! on those windows with their relabelled z (`val_decoder_bc_nll`,
//! `val_decoder_bc_action_mse`). A VAE's, an IQL's or a BC's training loss cannot tell
//! learning from memorising, nor say whether what was learnt holds on episodes it did not
//! see; the held-out curves can. Validation draws from no training generator and writes no
//! weight: a row trains to the same bits with or without it (tested).

pub mod model;

use std::path::{Path, PathBuf};

use agent_core::candle_core::{Device, Tensor};
use agent_core::candle_nn::VarMap;
use agent_core::checkpoint::{load_config, load_parts, read_json, save_checkpoint, weight_budget};
use agent_core::filter::{kmeans, select, Selection};
use agent_core::rng::{derive_seed, sample_indices};
use agent_core::skills::{HighChoice, HighLevelFn, LowLevelFn};
use agent_core::train::{run_updates, scalar};
use agent_core::validation::{weighted_mean, ValidationSet, VALIDATION_CHUNK};
use agent_core::{
    agent_rng, config_from_toml, fit, fit_windows, relabel, Adam, Algorithm, BatchSource,
    DataNeeds, EncoderConfig, Featuriser, LatentDataset, LearnedPolicy, Metrics, ParamBuilder,
    ProgressFn, SkillEmbedding, SkillPolicy, SkillShape, StageStore, StateInput, Trained,
    TrainingData, WindowSubset,
};
use agent_iql::{Actor, ActorMean, IqlConfig, IqlLearner};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

pub use model::{Branches, SkillConfig, SkillLearner, TwoBranchNets};

/// The four rows' ids.
pub const NAMES: [&str; 4] = ["hsovp_raw", "hsovp_wo_bc", "hsovp", "hsovp_tran"];

/// Windows per forward pass when relabelling.
const RELABEL_CHUNK: usize = 512;

/// The seed of the filter over the held-out skill windows: a constant, so every training
/// seed scores the same held-out selection.
const VALIDATION_FILTER_SEED: u64 = 0x6873_6f76_702d_666c;

/// Which of the four rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The priors and the decoder, no downstream training.
    Raw,
    /// Stages 0–3 (no decoder fine-tune).
    WithoutBc,
    /// Stages 0–4.
    Full,
    /// Stages 0–4, stages 2–4 on the test town's transfer data.
    Transfer,
}

impl Variant {
    /// The row's id.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Raw => NAMES[0],
            Variant::WithoutBc => NAMES[1],
            Variant::Full => NAMES[2],
            Variant::Transfer => NAMES[3],
        }
    }
}

/// HsO-VP's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HsoVpConfig {
    /// The skill model (`[agents.hsovp.skill]`, [`SkillConfig`]).
    pub skill: SkillConfig,
    /// k-means clusters of the filter (default: 6, the paper's).
    pub filter_clusters: usize,
    /// Share of the skill data's windows the filter keeps (default: 0.5, the paper's).
    pub keep_share: f64,
    /// Lloyd iterations at most (default: 100).
    pub filter_iterations: usize,
    /// High-level IQL updates (default: 20000).
    pub steps: usize,
    /// Transitions per high-level update and windows per fine-tune update (default: 64).
    pub batch: usize,
    /// The high level's IQL keys over HsO-VP's defaults for it (`gamma` = 0.99^c, its
    /// discount a window, the bootstrap's, whose c-th root discounts each step of a window's
    /// return; a linear mean; a K-component mixture on the skill model's hidden widths;
    /// `advantage_of_imitated` = true: the label latent it imitates weighted by its own
    /// advantage).
    pub high: toml::Table,
    /// Whether the high level starts from the priors' weights (default: true, the paper's).
    pub init_from_priors: bool,
    /// Decoder fine-tune updates (stage 4; default: 2000).
    pub bc_steps: usize,
    /// Decoder fine-tune learning rate (default: 1e-4, the paper's optimiser).
    pub bc_lr: f64,
    /// Metrics are averaged and reported every this many updates (default: 500).
    pub log_every: usize,
    /// The encoder trained end to end on BEV data (`paper` preset); the skill model's.
    pub encoder: EncoderConfig,
}

impl Default for HsoVpConfig {
    fn default() -> Self {
        Self {
            skill: SkillConfig::default(),
            filter_clusters: 6,
            keep_share: 0.5,
            filter_iterations: 100,
            steps: 20_000,
            batch: 64,
            high: toml::Table::new(),
            init_from_priors: true,
            bc_steps: 2000,
            bc_lr: 1e-4,
            log_every: 500,
            encoder: EncoderConfig::default(),
        }
    }
}

impl HsoVpConfig {
    /// The skill model's config with this config's encoder.
    fn skill_config(&self) -> SkillConfig {
        SkillConfig {
            encoder: self.encoder.clone(),
            ..self.skill.clone()
        }
    }

    /// The high level's resolved IQL config.
    pub fn high_config(&self) -> Result<IqlConfig> {
        let base = IqlConfig {
            gamma: 0.99f64.powi(self.skill.skill_len as i32),
            actor_mean: ActorMean::Linear,
            mixture_components: self.skill.options,
            hidden: self.skill.hidden.clone(),
            advantage_of_imitated: true,
            ..IqlConfig::default()
        };
        let mut table: toml::Table = toml::Table::try_from(&base)?;
        for (k, v) in &self.high {
            table.insert(k.clone(), v.clone());
        }
        let mut cfg: IqlConfig = config_from_toml(&table).context("[agents.hsovp.high]")?;
        cfg.steps = self.steps;
        cfg.batch = self.batch;
        cfg.log_every = self.log_every;
        Ok(cfg)
    }

    /// The shared stage's key: everything stages 0–1 read.
    fn stage_key(&self, seed: u64) -> serde_json::Value {
        serde_json::json!({
            "skill": self.skill_config(), "filter_clusters": self.filter_clusters,
            "keep_share": self.keep_share, "filter_iterations": self.filter_iterations,
            "seed": seed,
        })
    }

    /// The key of the shared high-level stage (stages 2–3) of training seed `seed`: the skill
    /// stage's, the high level's config, and which data it trains on.
    fn high_stage_key(&self, seed: u64, high: &IqlConfig, on_transfer: bool) -> serde_json::Value {
        serde_json::json!({
            "skills": self.stage_key(seed), "high": high,
            "init_from_priors": self.init_from_priors,
            "data": if on_transfer { "transfer" } else { "train" },
        })
    }

    fn check(&self) -> Result<()> {
        anyhow::ensure!(
            self.filter_clusters >= 1,
            "filter_clusters must be at least 1"
        );
        anyhow::ensure!(
            self.keep_share > 0.0 && self.keep_share <= 1.0,
            "keep_share must be in (0, 1]"
        );
        anyhow::ensure!(self.batch >= 1, "batch must be at least 1");
        let high = self.high_config()?;
        anyhow::ensure!(
            !self.init_from_priors
                || (high.mixture_components == self.skill.options
                    && high.hidden == self.skill.hidden),
            "init_from_priors: the high level's mixture_components and hidden must be the skill model's options and hidden"
        );
        Ok(())
    }
}

/// Stage 0: the filter's selection of the windows of `skills` (see the crate docs).
pub fn filter_windows(skills: &dyn BatchSource, cfg: &HsoVpConfig, seed: u64) -> Result<Selection> {
    let c = cfg.skill.skill_len;
    let n = skills.num_windows(c);
    anyhow::ensure!(
        n >= cfg.filter_clusters,
        "the skill data have {n} windows of {c} steps, fewer than {} clusters",
        cfg.filter_clusters
    );
    let all: Vec<usize> = (0..n).collect();
    let points = skills.window_actions(&all, c);
    let clusters = kmeans(
        &points,
        c * agent_core::ACTION_DIM,
        cfg.filter_clusters,
        cfg.filter_iterations,
        &mut agent_rng(derive_seed(seed, 30)),
    );
    Ok(select(&points, &clusters, cfg.keep_share))
}

/// What a checkpoint's `config.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Saved {
    hsovp: HsoVpConfig,
    high: IqlConfig,
    variant: Variant,
}

/// One HsO-VP row as an [`Algorithm`].
#[derive(Clone, Debug)]
pub struct HsoVp {
    /// The config.
    pub config: HsoVpConfig,
    /// The row.
    pub variant: Variant,
}

/// The high level's actor for `cfg`, its variables in `vm`; from the priors of `skills` when
/// asked.
fn high_actor(
    cfg: &IqlConfig,
    fdim: usize,
    d: usize,
    vm: &VarMap,
    priors: Option<&VarMap>,
) -> Result<Actor> {
    let actor = Actor::new(
        &ParamBuilder::new(vm, agent_rng(0), &Device::Cpu),
        fdim,
        d,
        cfg,
    )?;
    if let Some(skills) = priors {
        copy_priors(skills, vm)?;
    }
    Ok(actor)
}

/// Copies the priors (trunk, option logits, skill heads) into a mixture actor's variables.
fn copy_priors(skills: &VarMap, actor: &VarMap) -> Result<()> {
    use agent_core::nn::copy_prefixed;
    copy_prefixed(skills, "prior_trunk.", actor, "actor.trunk.")?;
    copy_prefixed(skills, "prior_option.", actor, "actor.option.")?;
    copy_prefixed(skills, "prior_z.", actor, "actor.heads.")?;
    Ok(())
}

fn policy_from(
    variant: Variant,
    featuriser: Featuriser,
    saved: &Saved,
    nets: TwoBranchNets,
    skills_vm: VarMap,
    actor: Actor,
    actor_vm: VarMap,
) -> Result<SkillPolicy> {
    let s = &saved.hsovp.skill;
    let shape = SkillShape {
        skill_len: s.skill_len,
        latent_dim: s.latent_dim,
        hidden_dim: s.gru_hidden,
    };
    // The skill's option is the mixture component the actor took it from (render's caption).
    let high: HighLevelFn = Box::new(move |f| {
        let (skills, options) = actor.mean_and_component(f)?;
        Ok(HighChoice { skills, options })
    });
    let low: LowLevelFn = Box::new(move |f, z, h| nets.decoder().step(f, z, h));
    Ok(SkillPolicy::new(
        variant.name(),
        featuriser,
        shape,
        high,
        low,
        vec![("skills".into(), skills_vm), ("high".into(), actor_vm)],
        serde_json::to_value(saved)?,
    ))
}

impl HsoVp {
    /// Stages 0–1 into `dir`, the skill model scored at every log step on the windows of
    /// `held_out` the filter keeps when given (see the crate docs).
    fn make_skills(
        &self,
        skills: &dyn BatchSource,
        held_out: Option<&dyn BatchSource>,
        seed: u64,
        dir: &Path,
        progress: &mut ProgressFn<'_>,
    ) -> Result<()> {
        let cfg = self.config.skill_config();
        let c = cfg.skill_len;
        let selection = filter_windows(skills, &self.config, seed)?;
        let held_out_kept = held_out
            .map(|v| held_out_windows(v, &self.config))
            .transpose()?;
        let mut filter = serde_json::json!({
            "windows": skills.num_windows(c),
            "kept": selection.kept.len(),
            "sizes_before": selection.sizes_before,
            "sizes_after": selection.sizes_after,
            "thresholds": selection.thresholds,
        });
        if let (Some(v), Some(k)) = (held_out, &held_out_kept) {
            filter["validation"] = serde_json::json!({
                "windows": v.num_windows(c), "kept": k.num_windows(c),
            });
        }
        std::fs::write(
            dir.join("filter.json"),
            serde_json::to_string_pretty(&filter)?,
        )?;
        let kept = WindowSubset::new(skills, c, selection.kept)?;
        let mut learner = SkillLearner::new(&cfg, &kept, seed)?;
        let validation = held_out_kept
            .as_ref()
            .map(|k| ValidationSet::new(k as &dyn BatchSource));
        let (metrics, history) = fit_windows(
            &mut learner,
            &kept,
            validation.as_ref(),
            &mut agent_rng(derive_seed(seed, 13)),
            cfg.steps,
            cfg.batch,
            cfg.skill_len,
            cfg.log_every,
            "skills",
            progress,
        )?;
        agent_core::skills::save_skill_stage(
            dir,
            &cfg,
            learner.weights(),
            learner.input(),
            &metrics,
            &history,
        )
    }

    /// Stages 0–1, shared by the four rows of the same config and seed: the folder in
    /// `stages`, made from `skills` (validated on `held_out`) first if it is not there. The
    /// key does not name the held-out data: they change no weight, and the store's key names
    /// the data (the held-out split included).
    fn skill_stage(
        &self,
        skills: &dyn BatchSource,
        held_out: Option<&dyn BatchSource>,
        stages: &dyn StageStore,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<PathBuf> {
        stages.get_or_make("hsovp-skills", &self.config.stage_key(seed), &mut |dir| {
            self.make_skills(skills, held_out, seed, dir, progress)
        })
    }

    /// The skill model saved in `dir` (a fresh copy: fine-tuning changes only this one).
    fn load_skills(&self, dir: &Path, data: &dyn BatchSource) -> Result<(SkillLearner, Metrics)> {
        let cfg = self.config.skill_config();
        let mut learner = SkillLearner::new(&cfg, data, 0)?;
        let mut vm = learner.weights().clone();
        load_parts(dir, &mut [("skills", &mut vm)])?;
        if let StateInput::EndToEnd(_) = learner.input() {
            learner.set_input(StateInput::EndToEnd(Featuriser::load(
                &dir.join("encoder"),
            )?));
        }
        let metrics: Metrics = read_json(&dir.join("metrics.json"))?;
        Ok((learner, metrics))
    }
}

impl Algorithm for HsoVp {
    fn name(&self) -> &'static str {
        self.variant.name()
    }

    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).expect("config serialises")
    }

    /// Trains on `data` alone: its windows serve as the skill data and as the row's, and
    /// `validation`'s as the held-out part of both.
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
            transfer: self.variant == Variant::Transfer,
        }
    }

    fn train_on(
        &self,
        data: &TrainingData<'_>,
        seed: u64,
        progress: &mut ProgressFn<'_>,
    ) -> Result<Trained> {
        let cfg = &self.config;
        let skills = data.skills.context(
            "HsO-VP extracts its skills from the traffic-free data: add towns with role = \"skills\" to the preset's [[data.towns]]",
        )?;
        let dir = self.skill_stage(skills, data.validation.skills, data.stages, seed, progress)?;
        let (mut skill, skill_metrics) = self
            .load_skills(&dir, skills)
            .with_context(|| format!("loading the skill model in {}", dir.display()))?;
        let (encoded, encoded_held_out);
        let (main, held_out): (&dyn BatchSource, Option<&dyn BatchSource>) =
            match skill.input().clone() {
                StateInput::EndToEnd(f) => {
                    (encoded, encoded_held_out) =
                        agent_core::skills::encode_with(&f, data.main, data.validation.main)?;
                    skill.set_input(StateInput::Cached {
                        dim: f.feature_dim(),
                        featuriser: Some(f),
                    });
                    (
                        &encoded,
                        encoded_held_out.as_ref().map(|v| v as &dyn BatchSource),
                    )
                }
                StateInput::Cached { .. } => (data.main, data.validation.main),
            };
        let featuriser = main
            .frozen_encoder()
            .cloned()
            .context("the row's data have no frozen encoder for the policy to run")?;
        let fdim = featuriser.feature_dim();
        let high_cfg = cfg.high_config()?;
        let d = cfg.skill.latent_dim;
        let mut metrics: Metrics = skill_metrics
            .iter()
            .filter(|(k, _)| k.starts_with("skill_") || k.starts_with("val_skill_"))
            .map(|(k, v)| (k.clone(), *v))
            .collect();
        // The row's learning curve: the skill model's (a Raw row's only training), then the
        // high level's.
        let mut history = agent_core::checkpoint::read_history(&dir)?;
        let priors = cfg.init_from_priors.then(|| skill.weights().clone());
        let (actor, actor_vm) = if self.variant == Variant::Raw {
            let vm = VarMap::new();
            let actor = high_actor(&high_cfg, fdim, d, &vm, Some(skill.weights()))?;
            (actor, vm)
        } else {
            // Stages 2–3, a shared stage: HsO-VP and HsO-VP w/o BC differ only in stage 4, so
            // one high level per training seed and data serves both.
            let on_transfer = self.variant == Variant::Transfer;
            // The held-out windows of the row's data, relabelled as its training windows are
            // (none without a window of c steps).
            let held_out_latent = held_out
                .filter(|v| v.num_windows(cfg.skill.skill_len) > 0)
                .map(|v| relabel_windows(&skill, v, cfg, &high_cfg).map(|l| (v, l)))
                .transpose()?;
            let mut made = None;
            let high_dir = data.stages.get_or_make(
                "hsovp-high",
                &cfg.high_stage_key(seed, &high_cfg, on_transfer),
                &mut |dir| {
                    let latent = relabel_windows(&skill, main, cfg, &high_cfg)?;
                    let mut learner = IqlLearner::new(&high_cfg, &latent, derive_seed(seed, 20))?;
                    if let Some(p) = &priors {
                        copy_priors(p, learner.actor_weights())?;
                    }
                    let validation = held_out_latent
                        .as_ref()
                        .map(|(_, l)| ValidationSet::new(l as &dyn BatchSource));
                    let (mut m, h) = fit(
                        &mut learner,
                        &latent,
                        validation.as_ref(),
                        &mut agent_rng(derive_seed(seed, 21)),
                        high_cfg.steps,
                        high_cfg.batch,
                        high_cfg.log_every,
                        "high",
                        progress,
                    )?;
                    m.insert("windows".into(), latent.len() as f64);
                    if let Some((_, l)) = &held_out_latent {
                        m.insert("val_windows".into(), l.len() as f64);
                    }
                    save_checkpoint(dir, &high_cfg, &[("high", learner.actor_weights())])?;
                    std::fs::write(dir.join("metrics.json"), serde_json::to_string_pretty(&m)?)?;
                    agent_core::checkpoint::write_history(dir, &h)?;
                    made = Some(latent);
                    Ok(())
                },
            )?;
            let mut actor_vm = VarMap::new();
            let actor = high_actor(&high_cfg, fdim, d, &actor_vm, None)?;
            load_parts(&high_dir, &mut [("high", &mut actor_vm)])
                .with_context(|| format!("loading the high level in {}", high_dir.display()))?;
            let high_metrics: Metrics = read_json(&high_dir.join("metrics.json"))?;
            metrics.extend(high_metrics);
            history.extend(agent_core::checkpoint::read_history(&high_dir)?);
            // Stage 4: the decoder's skill-conditioned BC on every window with its z.
            if matches!(self.variant, Variant::Full | Variant::Transfer) && cfg.bc_steps > 0 {
                let latent = match made {
                    Some(l) => l,
                    None => relabel_windows(&skill, main, cfg, &high_cfg)?,
                };
                let (m, h) = fine_tune_decoder(
                    &skill,
                    main,
                    &latent,
                    held_out_latent.as_ref().map(|(v, l)| (*v, l)),
                    cfg,
                    seed,
                    progress,
                )?;
                metrics.extend(m);
                history.extend(h);
            }
            (actor, actor_vm)
        };
        let saved = Saved {
            hsovp: cfg.clone(),
            high: high_cfg,
            variant: self.variant,
        };
        let policy = policy_from(
            self.variant,
            featuriser,
            &saved,
            skill.nets().clone(),
            skill.weights().clone(),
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
        let file = |part: &str| {
            format!(
                "{} for {}",
                dir.join(agent_core::checkpoint::CONFIG_FILE).display(),
                dir.join(format!("{part}.safetensors")).display()
            )
        };
        let mut skills_vm = VarMap::new();
        let pb = ParamBuilder::new(&skills_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&dir.join("skills.safetensors"))?);
        let nets = TwoBranchNets::new(&pb, fdim, &saved.hsovp.skill_config())
            .with_context(|| format!("building the skill model of {}", file("skills")))?;
        let mut actor_vm = VarMap::new();
        let apb = ParamBuilder::new(&actor_vm, agent_rng(0), &dev)
            .with_budget(weight_budget(&dir.join("high.safetensors"))?);
        let actor = Actor::new(&apb, fdim, saved.hsovp.skill.latent_dim, &saved.high)
            .with_context(|| format!("building the high level of {}", file("high")))?;
        load_parts(
            dir,
            &mut [("skills", &mut skills_vm), ("high", &mut actor_vm)],
        )?;
        Ok(Box::new(policy_from(
            self.variant,
            featuriser,
            &saved,
            nets,
            skills_vm,
            actor,
            actor_vm,
        )?))
    }
}

/// Stage 2: every window of `main` labelled with the skill model's hard rule, its return
/// discounted at each step by the per-step γ, the high level's γ^c to the 1/c
/// ([`agent_core::skills::step_gamma`]).
pub fn relabel_windows<'a>(
    skill: &SkillLearner,
    main: &'a dyn BatchSource,
    cfg: &HsoVpConfig,
    high: &IqlConfig,
) -> Result<agent_core::LatentDataset<'a>> {
    let c = cfg.skill.skill_len;
    let gamma = agent_core::skills::step_gamma(high.gamma, c) as f32;
    relabel(main, c, gamma, RELABEL_CHUNK, &mut |b| {
        Ok(skill.relabel(b)?.1)
    })
}

/// Stage 4 (eq. 4): `bc_steps` updates of −Σₜ log π_l(aₜ|sₜ, z) on batches of windows of
/// `main` with their relabelled z, Adam at `bc_lr` over the decoder (the only variables the
/// loss reaches); scored at every log step on the held-out windows of `held_out` with their
/// relabelled z when given ([`decoder_bc_terms`]). Returns the last metrics (`decoder_bc_*`
/// and `val_decoder_bc_*`) and the history.
fn fine_tune_decoder(
    skill: &SkillLearner,
    main: &dyn BatchSource,
    latent: &LatentDataset<'_>,
    held_out: Option<(&dyn BatchSource, &LatentDataset<'_>)>,
    cfg: &HsoVpConfig,
    seed: u64,
    progress: &mut ProgressFn<'_>,
) -> Result<(Metrics, Vec<(usize, Metrics)>)> {
    let c = cfg.skill.skill_len;
    let n = main.num_windows(c);
    anyhow::ensure!(n == latent.len(), "{n} windows, {} latents", latent.len());
    if let Some((v, l)) = held_out {
        let n = v.num_windows(c);
        anyhow::ensure!(n == l.len(), "{n} held-out windows, {} latents", l.len());
    }
    let mut adam = Adam::with_lr(&[skill.weights()], cfg.bc_lr)?;
    let mut rng = agent_rng(derive_seed(seed, 40));
    // The held-out sample: a validation set's windows of c steps, scored in its chunks.
    let sample = held_out.map(|(v, l)| (ValidationSet::new(v).window_indices(c), v, l));
    let mut validate = sample.as_ref().map(|(idx, v, l)| {
        move || -> Result<Metrics> {
            let mut parts = Vec::new();
            for part in idx.chunks((VALIDATION_CHUNK / c.max(1)).max(1)) {
                let (nll, mse) = decoder_bc_terms(skill, *v, l, part, c)?;
                parts.push((
                    part.len(),
                    Metrics::from([
                        ("decoder_bc_nll".to_string(), scalar(&nll)?),
                        ("decoder_bc_action_mse".to_string(), mse),
                    ]),
                ));
            }
            Ok(weighted_mean(&parts))
        }
    });
    let (metrics, history) = run_updates(
        cfg.bc_steps,
        cfg.log_every,
        "decoder_bc",
        progress,
        &mut || {
            let idx = sample_indices(&mut rng, n, cfg.batch);
            let (nll, mse) = decoder_bc_terms(skill, main, latent, &idx, c)?;
            adam.step(&nll.backward()?)?;
            Ok(Metrics::from([
                ("decoder_bc_nll".to_string(), scalar(&nll)?),
                ("decoder_bc_action_mse".to_string(), mse),
            ]))
        },
        validate
            .as_mut()
            .map(|f| f as &mut dyn FnMut() -> Result<Metrics>),
    )?;
    let metrics = metrics
        .into_iter()
        .filter(|(k, _)| k.starts_with("decoder_bc") || k.starts_with("val_decoder_bc"))
        .collect();
    Ok((metrics, history))
}

/// Eq. 4's loss on the windows `idx` of `source` with their relabelled z from `latent`:
/// −Σₜ log π_l(aₜ|sₜ, z) averaged over the windows (a tensor the fine-tune differentiates),
/// and the mean squared error of the decoder's mean action against the imitated actions.
fn decoder_bc_terms(
    skill: &SkillLearner,
    source: &dyn BatchSource,
    latent: &LatentDataset<'_>,
    idx: &[usize],
    c: usize,
) -> Result<(Tensor, f64)> {
    let d = latent.action_dim();
    let b = source.windows(idx, c);
    let (f, a) = skill.window_inputs(&b)?;
    // The latent of the actions `a` it reconstructs (the skill model's own pairing).
    let imitate = skill.imitate();
    let z: Vec<f32> = idx
        .iter()
        .flat_map(|&j| latent.latents(imitate)[j * d..(j + 1) * d].iter().copied())
        .collect();
    let z = Tensor::from_vec(z, (idx.len(), d), &Device::Cpu)?;
    let (mu, log_std) = skill.nets().decoder().decode(&f.detach(), &z)?;
    let nll = agent_core::dist::gaussian_log_prob(&a, &mu, &log_std)?
        .sum(1)?
        .mean_all()?
        .neg()?;
    let mse = scalar(&(&mu - &a)?.sqr()?.mean_all()?)?;
    Ok((nll, mse))
}

/// The windows of the held-out skill data `held_out` that the filter keeps, selected as the
/// training windows are but from a constant seed ([`VALIDATION_FILTER_SEED`]): all of them
/// when they are fewer than the filter's clusters.
fn held_out_windows<'a>(
    held_out: &'a dyn BatchSource,
    cfg: &HsoVpConfig,
) -> Result<WindowSubset<'a>> {
    let c = cfg.skill.skill_len;
    let n = held_out.num_windows(c);
    let kept = if n >= cfg.filter_clusters.max(1) {
        filter_windows(held_out, cfg, VALIDATION_FILTER_SEED)?.kept
    } else {
        (0..n).collect()
    };
    WindowSubset::new(held_out, c, kept)
}

fn configured(cfg: &toml::Table, variant: Variant) -> Result<Box<dyn Algorithm>> {
    let config: HsoVpConfig = config_from_toml(cfg)?;
    config.check()?;
    Ok(Box::new(HsoVp { config, variant }))
}

/// The registry entry of HsO-VP Raw.
pub fn raw_algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, Variant::Raw)
}

/// The registry entry of HsO-VP w/o BC.
pub fn without_bc_algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, Variant::WithoutBc)
}

/// The registry entry of HsO-VP.
pub fn algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, Variant::Full)
}

/// The registry entry of HsO-VP Tran.
pub fn transfer_algorithm(cfg: &toml::Table) -> Result<Box<dyn Algorithm>> {
    configured(cfg, Variant::Transfer)
}

/// The skill analysis' view of HsO-VP's skill model of training seed `seed` (the shared stage
/// its rows trained on `skills`, made here if the cache lacks it): each window's option y* =
/// argmax q(y|τ) and latent z = μ_{y*} (the relabelling rule), the KL of q(z|τ, y*) to
/// p(z|s₀, y*) per dimension and the KL of q(y|τ) to p(y|s₀).
pub fn skill_embedding(
    cfg: &toml::Table,
    skills: &dyn BatchSource,
    stages: &dyn StageStore,
    seed: u64,
    windows: &[usize],
) -> Result<SkillEmbedding> {
    let config: HsoVpConfig = config_from_toml(cfg)?;
    config.check()?;
    let hsovp = HsoVp {
        config,
        variant: Variant::Full,
    };
    let dir = hsovp.skill_stage(skills, None, stages, seed, &mut |_| {})?;
    let (skill, _) = hsovp
        .load_skills(&dir, skills)
        .with_context(|| format!("loading the skill model in {}", dir.display()))?;
    let s = &hsovp.config.skill;
    agent_core::embed_windows(skills, windows, s.skill_len, RELABEL_CHUNK, &mut |b| {
        let (f, a) = skill.window_inputs(b)?;
        let f = f.detach();
        let nets = skill.nets();
        let q = nets.posterior(&f, &a)?;
        let p = nets.prior(&f.narrow(1, 0, 1)?.squeeze(1)?)?;
        let y = agent_core::dist::one_hot_argmax(&q.logits)?;
        let (mu_q, log_std_q) = nets.gate(&q.heads, &y)?;
        let (mu_p, log_std_p) = nets.gate(&p.heads, &y)?;
        let kl_y = agent_core::dist::categorical_kl(&q.logits, &p.logits)?
            .to_dtype(agent_core::candle_core::DType::F64)?
            .mean_all()?
            .to_scalar::<f64>()?;
        Ok(SkillEmbedding {
            z: mu_q.flatten_all()?.to_vec1::<f32>()?,
            dim: s.latent_dim,
            options: Some(
                q.logits
                    .argmax(agent_core::candle_core::D::Minus1)?
                    .to_vec1::<u32>()?,
            ),
            kl_per_dim: agent_core::skills::mean_kl_per_dim(&mu_q, &log_std_q, &mu_p, &log_std_p)?,
            kl_options: Some(kl_y),
        })
    })
}
