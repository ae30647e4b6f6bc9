//! The skill machinery of the hierarchical planners (OPAL, HsO-VP, IRIS), written once.
//!
//! - **Windows.** A skill model learns from c-step windows τ = (s₀, a₀, r₀, …, s_{c−1},
//!   a_{c−1}, r_{c−1}, s_c) of one episode, stride 1 ([`crate::data`] states the contract:
//!   windows never cross an episode boundary, the window that ends at a terminal carries
//!   done = 1, windows that would run past an episode's end are dropped). [`fit_windows`] is
//!   the training loop over them, beside [`crate::fit`] and sharing its loop
//!   ([`crate::train::run_updates`]): the same seeded draws (uniform with replacement), the
//!   same averaged progress reports and history.
//! - **Relabelling.** [`relabel`] runs a trained skill encoder over every window of a source
//!   and gives a [`LatentDataset`]: the high level's transitions (s₀, z, Σ_{t<c} γᵗ rₜ, s_c,
//!   done), a [`BatchSource`] whose actions are d_z wide, so the flat learners (IQL) train on
//!   latent actions unchanged. Its states are served by the source it relabels (transition
//!   t₀'s state is s₀, transition t₀ + c − 1's next state is s_c), so it works on cached
//!   features and on rendered rasters alike, and it stores nothing per state.
//! - **Two discounts.** A window is one step of the high level: its TD target bootstraps with
//!   γ^c (the high level's `gamma`), while its reward is the window's own return
//!   Σ_{t<c} γᵗ rₜ with the per-step γ. [`relabel`] takes the per-step γ; a planner whose
//!   config names only the high level's discount derives it with [`step_gamma`]
//!   (γ^c ↦ γ), as [`LatentDataset`]'s Monte-Carlo returns (what the held-out critic metrics
//!   compare Q with) do, so the window returns, the bootstrap and the held-out reference are
//!   one semi-MDP: G(t₀) = R(t₀) + γ^c·G(t₀ + c) (tested). Discounting every step of the
//!   window by γ^c (0.904 for 0.99¹⁰) would make R about 30 % too small, and the critic's
//!   fixed point with it.
//! - **Two latents a window.** Where noise was injected the window's executed actions differ
//!   from its labels, and so does what describes them. [`relabel`] encodes both: the latent
//!   of the executed actions (what produced the window's return and s_c) is served as the
//!   transition's `executed`, the one every critic, TD target and advantage reads (as the
//!   flat learners score the executed action, [`crate::data`]); the latent of the labels (the
//!   skill the expert meant) is served as `actions`. The encoder is handed a batch whose two
//!   action fields agree, so a skill model that reads either field (its `imitate` setting)
//!   encodes the intended actions; windows without noise are encoded once.
//! - **The high level's actor imitates the label latent, weighted by its own advantage**
//!   (OPAL's and HsO-VP's high-level IQL set agent-iql's `advantage_of_imitated`): its AWR
//!   target and weight are of one action, exp(β·A(s, z_label)) · log π(z_label|s) with
//!   A(s, z_label) = min Q̄(s, z_label) − V(s), V still the expectile of Q at the executed
//!   latents. Why the label as the target: the data's noise is there to be recovered from,
//!   not copied (`sim::expert::noise`: the label stays the expert's clean action while the
//!   executed one is perturbed, or keeps the brake for 0.5–2 s after a standstill while the
//!   label says go); imitating the executed actions is measured on the default preset's data
//!   (its `imitate` comment): flat BC 0.0 DS (it copies the held brake), IQL 20.3 / 34.2
//!   against 60.3 / 69.3 with the labels, and the executed latent of a delayed start is a
//!   "keep braking" skill. Why its own advantage: the executed latent's advantage credits the
//!   expert's skill with the outcome of a perturbation it did not choose (the same mismatch
//!   this relabelling removes from the critic). Q(s, z_label) is a query of the critic off
//!   the executed latent of a noise window, but not off the data's latents: outside the
//!   noise windows the executed latents are the clean skills, so the critic is fitted at
//!   latents like z_label from states like s (what IQL must avoid is the actor's own
//!   proposals, never queried here). Without noise both latents and both weights are one.
//!   Flat IQL keeps the official weight A(s, a_executed) (`advantage_of_imitated` = false).
//!   Tested on [`crate::testing::label_credit_check`]'s data, where the best label is mostly
//!   seen in noise windows: OPAL's high level ends 0.79 of the way to it, 0.45 with the
//!   executed action's weight; HsO-VP's mixture picks it (1.0), the other label with the
//!   executed action's weight (0.0).
//! - **Acting.** [`SkillPolicy`] is the evaluation policy of every hierarchical planner: a
//!   high level that picks a latent skill (or a goal) every c steps and a recurrent low level
//!   that acts at every step from the current state, the skill and its hidden state. It keeps
//!   that state per episode slot ([`crate::LearnedPolicy::act_episodes`]), so one instance
//!   acts for all running episodes of a lockstep evaluation in one batched pass: the encoder
//!   once, the high level on the episodes whose skill ends, the low level on all.

use std::ops::Range;
use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use sim::env::Action;

use crate::algorithm::{LearnedPolicy, Metrics, ProgressFn};
use crate::checkpoint::save_checkpoint;
use crate::data::{
    window_starts, ActionSource, BatchSource, DataSpec, TransitionBatch, WindowBatch,
};
use crate::features::{Featuriser, StateInput};
use crate::obs::Observation;
use crate::rng::{sample_indices, AgentRng};
use crate::validation::ValidationSet;

/// The share of a latent dimension's range that [`LatentDataset`]'s action box adds on each
/// side.
pub const LATENT_BOUND_MARGIN: f32 = 0.05;

/// The skill length c of the paper (10 steps = 1 s at 10 Hz).
pub const SKILL_LEN: usize = 10;

/// A skill model's networks and optimisers, one gradient update at a time on c-step windows.
pub trait WindowLearner {
    /// One update on a batch of windows; returns the losses and diagnostics.
    fn update(&mut self, batch: &WindowBatch) -> Result<Metrics>;
    /// Every weight map, named.
    fn varmaps(&self) -> Vec<(&str, &VarMap)>;
    /// The model's losses on the held-out windows of `validation` (e.g. through
    /// [`ValidationSet::mean_over_windows`]), without an update and without drawing from any
    /// training generator: names ending in `_loss` are its objectives. Default: none.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let _ = validation;
        Ok(Metrics::new())
    }
}

/// Runs `steps` updates of `learner` on batches of `batch` windows of `c` steps drawn
/// uniformly with replacement from `rng`; reports and returns as [`crate::fit`] does, with
/// the learner's [`WindowLearner::validate`] on `validation` at every log step when given.
#[allow(clippy::too_many_arguments)]
pub fn fit_windows<'l>(
    learner: &mut (dyn WindowLearner + 'l),
    data: &dyn BatchSource,
    validation: Option<&ValidationSet<'_>>,
    rng: &mut AgentRng,
    steps: usize,
    batch: usize,
    c: usize,
    log_every: usize,
    phase: &str,
    progress: &mut ProgressFn<'_>,
) -> Result<(Metrics, Vec<(usize, Metrics)>)> {
    let n = data.num_windows(c);
    anyhow::ensure!(
        n > 0,
        "no window of {c} steps in the data: every episode is shorter than {c} steps"
    );
    let validate = validation.map(|v| move |l: &(dyn WindowLearner + 'l)| l.validate(v));
    crate::train::run_learner_updates(
        learner,
        steps,
        log_every,
        phase,
        progress,
        &mut |l| {
            let idx = sample_indices(rng, n, batch);
            l.update(&data.windows(&idx, c))
        },
        validate
            .as_ref()
            .map(|f| f as &dyn Fn(&(dyn WindowLearner + 'l)) -> Result<Metrics>),
    )
}

/// The states of a window batch as features, (n, c, F), through `input` (cached features,
/// or the encoder trained end to end).
pub fn window_features(input: &StateInput, b: &WindowBatch) -> candle_core::Result<Tensor> {
    let f = input.features(&b.obs, b.len * b.steps)?;
    let dim = f.dim(1)?;
    f.reshape((b.len, b.steps, dim))
}

/// The per-step discount γ of a high level that discounts by `window_gamma` = γ^c a window of
/// `c` steps (see the module docs): `window_gamma`^(1/c).
pub fn step_gamma(window_gamma: f64, c: usize) -> f64 {
    window_gamma.powf(1.0 / c.max(1) as f64)
}

/// The actions of a window batch, (n, c, 2): the labels or the executed ones.
pub fn window_actions_tensor(
    b: &WindowBatch,
    source: crate::ActionSource,
) -> candle_core::Result<Tensor> {
    let values = match source {
        crate::ActionSource::Label => b.actions.clone(),
        crate::ActionSource::Executed => b.executed.clone(),
    };
    Tensor::from_vec(values, (b.len, b.steps, crate::ACTION_DIM), &Device::Cpu)
}

/// The high level's data: every c-step window of `base` relabelled with two latent actions
/// (see the module docs). Transition j is window j: (s₀, z_j, Σ_{t<c} γᵗ rₜ, s_c, done),
/// `executed` the latent of the window's executed actions, `actions` that of its labels.
pub struct LatentDataset<'a> {
    base: &'a dyn BatchSource,
    c: usize,
    starts: Vec<usize>,
    labels: Vec<f32>,
    executed: Vec<f32>,
    dim: usize,
    returns: Vec<f32>,
    episodes: Vec<Range<usize>>,
}

impl<'a> LatentDataset<'a> {
    /// The windows of `base` (in window order) with the latents of their labels and of their
    /// executed actions (n·dim each) and their discounted returns (n).
    pub fn new(
        base: &'a dyn BatchSource,
        c: usize,
        labels: Vec<f32>,
        executed: Vec<f32>,
        dim: usize,
        returns: Vec<f32>,
    ) -> Result<Self> {
        let starts = window_starts(base, c);
        anyhow::ensure!(
            labels.len() == starts.len() * dim
                && executed.len() == labels.len()
                && returns.len() == starts.len(),
            "relabelled windows: {} label and {} executed latents of width {dim} and {} returns for {} windows",
            labels.len() / dim.max(1),
            executed.len() / dim.max(1),
            returns.len(),
            starts.len()
        );
        let mut episodes = Vec::new();
        let mut at = 0;
        for ep in base.episodes() {
            let n = (ep.len() + 1).saturating_sub(c);
            if n > 0 {
                episodes.push(at..at + n);
            }
            at += n;
        }
        Ok(Self {
            base,
            c,
            starts,
            labels,
            executed,
            dim,
            returns,
            episodes,
        })
    }

    /// The latent of every window, n·d_z: encoded from its labels or from its executed
    /// actions.
    pub fn latents(&self, source: ActionSource) -> &[f32] {
        match source {
            ActionSource::Label => &self.labels,
            ActionSource::Executed => &self.executed,
        }
    }

    /// The discounted return of every window.
    pub fn returns(&self) -> &[f32] {
        &self.returns
    }

    /// Per latent dimension, the smallest and largest relabelled value, of the labels' and
    /// the executed actions' latents (bounds for proposals over the latent space).
    pub fn latent_bounds(&self) -> Vec<(f32, f32)> {
        let mut b = vec![(f32::INFINITY, f32::NEG_INFINITY); self.dim];
        let rows = self.labels.chunks(self.dim.max(1));
        for row in rows.chain(self.executed.chunks(self.dim.max(1))) {
            for (d, &v) in row.iter().enumerate() {
                b[d].0 = b[d].0.min(v);
                b[d].1 = b[d].1.max(v);
            }
        }
        b
    }
}

impl BatchSource for LatentDataset<'_> {
    fn spec(&self) -> DataSpec {
        self.base.spec()
    }
    fn len(&self) -> usize {
        self.starts.len()
    }
    fn episodes(&self) -> Vec<Range<usize>> {
        self.episodes.clone()
    }
    fn transitions(&self, indices: &[usize]) -> TransitionBatch {
        let starts: Vec<usize> = indices.iter().map(|&j| self.starts[j]).collect();
        let ends: Vec<usize> = starts.iter().map(|&s| s + self.c - 1).collect();
        let first = self.base.transitions_without_next(&starts);
        let last = self.base.transitions(&ends);
        let pick = |all: &[f32]| -> Vec<f32> {
            indices
                .iter()
                .flat_map(|&j| all[j * self.dim..(j + 1) * self.dim].iter().copied())
                .collect()
        };
        TransitionBatch {
            len: indices.len(),
            obs: first.obs,
            executed: pick(&self.executed),
            actions: pick(&self.labels),
            rewards: indices.iter().map(|&j| self.returns[j]).collect(),
            next_obs: last.next_obs,
            terminals: last.terminals,
            timeouts: last.timeouts,
        }
    }
    /// A latent source has no windows of its own.
    fn num_windows(&self, _c: usize) -> usize {
        0
    }
    fn windows(&self, indices: &[usize], c: usize) -> WindowBatch {
        assert!(
            indices.is_empty(),
            "a relabelled source serves transitions, not windows"
        );
        WindowBatch {
            steps: c,
            ..Default::default()
        }
    }
    fn all_measurements(&self) -> Vec<f32> {
        let m = self.base.spec().measurement_dim;
        let all = self.base.all_measurements();
        self.starts
            .iter()
            .flat_map(|&s| all[s * m..(s + 1) * m].iter().copied())
            .collect()
    }
    fn action_dim(&self) -> usize {
        self.dim
    }
    /// The window returns, one a window.
    fn rewards(&self) -> Vec<f32> {
        self.returns.clone()
    }
    /// Window j's return of the skill's own c steps and everything after them to the end of
    /// its episode, Σ_{k ≥ 0} γ_stepᵏ r_{t₀+k} of the base source with γ_step = `gamma`^(1/c)
    /// ([`step_gamma`]: the high level discounts by γ^c a window): the semi-MDP value of
    /// window j's start, not a sum over the overlapping stride-1 windows that follow it.
    fn monte_carlo_returns(&self, gamma: f64) -> Vec<f32> {
        let per_step = self.base.monte_carlo_returns(step_gamma(gamma, self.c));
        self.starts.iter().map(|&s| per_step[s]).collect()
    }
    /// The relabelled latents' box widened by [`LATENT_BOUND_MARGIN`] of its range on each
    /// side, so every dataset latent lies strictly inside (a tanh-squashed actor cannot reach
    /// the edge).
    fn action_bounds(&self) -> Option<Vec<(f32, f32)>> {
        Some(
            self.latent_bounds()
                .into_iter()
                .map(|(lo, hi)| {
                    let m = LATENT_BOUND_MARGIN * (hi - lo).max(1e-3);
                    (lo - m, hi + m)
                })
                .collect(),
        )
    }
    fn frozen_encoder(&self) -> Option<&Featuriser> {
        self.base.frozen_encoder()
    }
}

/// Relabels every c-step window of `base`: `encode` maps a batch of windows to their latents
/// (n, d_z) (a skill encoder's posterior mean), `chunk` windows at a time, once with the
/// labels and once with the executed actions in both of the batch's action fields (once for
/// a chunk without noise; see the module docs); returns are Σ_{t<c} γᵗ rₜ with `gamma`, the
/// per-step discount (not the high level's γ^c: [`step_gamma`]).
pub fn relabel<'a>(
    base: &'a dyn BatchSource,
    c: usize,
    gamma: f32,
    chunk: usize,
    encode: &mut dyn FnMut(&WindowBatch) -> Result<Tensor>,
) -> Result<LatentDataset<'a>> {
    let n = base.num_windows(c);
    anyhow::ensure!(n > 0, "relabelling: no window of {c} steps in the data");
    let (mut labels, mut executed) = (Vec::new(), Vec::new());
    let mut returns = Vec::with_capacity(n);
    let mut dim = 0;
    let all: Vec<usize> = (0..n).collect();
    for part in all.chunks(chunk.max(1)) {
        let mut b = base.windows(part, c);
        returns.extend(b.discounted_returns(gamma));
        let mut encode_part = |b: &WindowBatch| -> Result<Vec<f32>> {
            let z = encode(b).context("relabelling windows with the skill encoder")?;
            let (rows, d) = z.dims2()?;
            anyhow::ensure!(
                rows == part.len(),
                "the skill encoder returned {rows} latents for {} windows",
                part.len()
            );
            dim = d;
            Ok(z.flatten_all()?.to_vec1::<f32>()?)
        };
        // The labels in both action fields, then the executed actions in both.
        let noisy = b.executed != b.actions;
        let exec = std::mem::replace(&mut b.executed, b.actions.clone());
        let z_label = encode_part(&b)?;
        let z_exec = if noisy {
            b.actions = exec.clone();
            b.executed = exec;
            encode_part(&b)?
        } else {
            z_label.clone()
        };
        labels.extend(z_label);
        executed.extend(z_exec);
    }
    LatentDataset::new(base, c, labels, executed, dim, returns)
}

/// What a high level chooses for the episodes whose skill ends.
#[derive(Clone, Debug)]
pub struct HighChoice {
    /// The latent skills (or goals), (n, d_z).
    pub skills: Tensor,
    /// Each skill's discrete option, (n,) u32, for a planner whose skills belong to options
    /// (HsO-VP: the mixture component it took the skill from); `None` for continuous skills
    /// only. Shown in [`SkillPolicy`]'s caption.
    pub options: Option<Tensor>,
}

impl From<Tensor> for HighChoice {
    /// Continuous skills without options.
    fn from(skills: Tensor) -> Self {
        Self {
            skills,
            options: None,
        }
    }
}

/// A high level at evaluation: features (n, F) → its choice (latent skills (n, d_z) and
/// their options, if it has any).
pub type HighLevelFn = Box<dyn Fn(&Tensor) -> candle_core::Result<HighChoice> + Send>;

/// A low level at evaluation: (features (n, F), skills (n, d_z), hidden (n, H)) → (actions
/// (n, 2) before the clip, next hidden (n, H)).
pub type LowLevelFn =
    Box<dyn Fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<(Tensor, Tensor)> + Send>;

/// The widest skill whose value [`SkillPolicy`]'s caption shows ([`LearnedPolicy::status`]).
pub const STATUS_MAX_DIMS: usize = 8;

/// One episode's state in a [`SkillPolicy`].
#[derive(Clone, Debug)]
struct Slot {
    step: usize,
    skill: Vec<f32>,
    option: Option<u32>,
    hidden: Vec<f32>,
}

/// The shapes of a [`SkillPolicy`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SkillShape {
    /// Steps per skill c: the high level acts at steps 0, c, 2c, … of an episode.
    pub skill_len: usize,
    /// Width of a skill d_z.
    pub latent_dim: usize,
    /// Width of the low level's hidden state H (it restarts from zeros with every skill).
    pub hidden_dim: usize,
}

/// A hierarchical planner at evaluation (see the module docs).
pub struct SkillPolicy {
    name: &'static str,
    featuriser: Featuriser,
    shape: SkillShape,
    high: HighLevelFn,
    low: LowLevelFn,
    parts: Vec<(String, VarMap)>,
    config: serde_json::Value,
    slots: Vec<Slot>,
    skill_noun: &'static str,
}

impl SkillPolicy {
    /// The policy of algorithm `name`: encoder `featuriser`, `high` and `low` reading the
    /// weights in `parts` (saved as `<part>.safetensors`), `config` written with every
    /// checkpoint.
    pub fn new(
        name: &'static str,
        featuriser: Featuriser,
        shape: SkillShape,
        high: HighLevelFn,
        low: LowLevelFn,
        parts: Vec<(String, VarMap)>,
        config: serde_json::Value,
    ) -> Self {
        Self {
            name,
            featuriser,
            shape,
            high,
            low,
            parts,
            config,
            slots: Vec::new(),
            skill_noun: "skill",
        }
    }

    /// The same policy with its skills called `noun` in captions ("goal" for IRIS).
    pub fn with_skill_noun(mut self, noun: &'static str) -> Self {
        self.skill_noun = noun;
        self
    }

    /// The shapes.
    pub fn shape(&self) -> SkillShape {
        self.shape
    }

    fn fresh_slot(&self) -> Slot {
        Slot {
            step: 0,
            skill: vec![0.0; self.shape.latent_dim],
            option: None,
            hidden: vec![0.0; self.shape.hidden_dim],
        }
    }

    /// Actions for the slots `slots` from their features (n, F).
    fn act_features(&mut self, f: &Tensor, slots: &[usize]) -> Result<Vec<Action>> {
        let n = slots.len();
        let (c, d, h) = (
            self.shape.skill_len.max(1),
            self.shape.latent_dim,
            self.shape.hidden_dim,
        );
        // The high level, on the episodes whose skill ends (all of them at step 0).
        let due: Vec<usize> = (0..n)
            .filter(|&i| self.slots[slots[i]].step % c == 0)
            .collect();
        if !due.is_empty() {
            let rows = Tensor::from_vec(
                due.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                due.len(),
                f.device(),
            )?;
            let choice = (self.high)(&f.index_select(&rows, 0)?)?;
            let z = choice.skills.to_vec2::<f32>()?;
            anyhow::ensure!(
                z.len() == due.len() && z.first().is_none_or(|r| r.len() == d),
                "the high level returned {} skills of width {}, expected {} of width {d}",
                z.len(),
                z.first().map_or(0, Vec::len),
                due.len()
            );
            let options = match choice.options {
                Some(o) => {
                    let o = o.to_vec1::<u32>()?;
                    anyhow::ensure!(
                        o.len() == due.len(),
                        "the high level returned {} options for {} skills",
                        o.len(),
                        due.len()
                    );
                    o.into_iter().map(Some).collect()
                }
                None => vec![None; due.len()],
            };
            for ((&i, zi), oi) in due.iter().zip(z).zip(options) {
                let s = &mut self.slots[slots[i]];
                s.skill = zi;
                s.option = oi;
                s.hidden.iter_mut().for_each(|v| *v = 0.0);
            }
        }
        let skills: Vec<f32> = slots
            .iter()
            .flat_map(|&s| self.slots[s].skill.iter().copied())
            .collect();
        let hidden: Vec<f32> = slots
            .iter()
            .flat_map(|&s| self.slots[s].hidden.iter().copied())
            .collect();
        let z = Tensor::from_vec(skills, (n, d), f.device())?;
        let hid = Tensor::from_vec(hidden, (n, h), f.device())?;
        let (a, next) = (self.low)(f, &z, &hid)?;
        let a = a.clamp(-1.0f32, 1.0f32)?.to_vec2::<f32>()?;
        let next = next.to_vec2::<f32>()?;
        for (i, &s) in slots.iter().enumerate() {
            let slot = &mut self.slots[s];
            slot.hidden.copy_from_slice(&next[i]);
            slot.step += 1;
        }
        Ok(a.into_iter().map(|r| Action::new(r[0], r[1])).collect())
    }
}

impl LearnedPolicy for SkillPolicy {
    fn name(&self) -> &str {
        self.name
    }

    /// One episode, in slot 0.
    fn reset(&mut self, _seed: u64) {
        self.slots = vec![self.fresh_slot()];
    }

    fn act(&mut self, obs: &Observation) -> Result<Action> {
        if self.slots.is_empty() {
            self.reset(0);
        }
        Ok(self.act_episodes(std::slice::from_ref(obs), &[0])?[0])
    }

    /// Episode slot 0's skill after its last step: "skill n, step k/c" (n counted from 1 in
    /// the episode), with ", option o" where the high level names the skill's option (o
    /// counted from 0, as in `skills.png`), and, for a latent of at most [`STATUS_MAX_DIMS`]
    /// entries, a second line with its first three values.
    fn status(&self) -> Option<String> {
        let slot = self.slots.first().filter(|s| s.step > 0)?;
        let c = self.shape.skill_len.max(1);
        let (n, k) = ((slot.step - 1) / c + 1, (slot.step - 1) % c + 1);
        let mut text = format!("{} {n}, step {k}/{c}", self.skill_noun);
        if let Some(o) = slot.option {
            text.push_str(&format!(", option {o}"));
        }
        if slot.skill.len() <= STATUS_MAX_DIMS {
            let mut z: Vec<String> = slot
                .skill
                .iter()
                .take(3)
                .map(|v| format!("{v:.2}"))
                .collect();
            if slot.skill.len() > 3 {
                z.push("…".into());
            }
            text.push_str(&format!("\nz = ({})", z.join(", ")));
        }
        Some(text)
    }

    /// Without slots, each observation is taken as the next step of its own episode in
    /// slots `0..n` (begun if missing).
    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Action>> {
        while self.slots.len() < obs.len() {
            self.slots.push(self.fresh_slot());
        }
        let slots: Vec<usize> = (0..obs.len()).collect();
        self.act_episodes(obs, &slots)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let parts: Vec<(&str, &VarMap)> = self.parts.iter().map(|(n, v)| (n.as_str(), v)).collect();
        save_checkpoint(dir, &self.config, &parts)?;
        self.featuriser.save(&dir.join("encoder"))
    }

    fn lockstep(&self) -> bool {
        true
    }

    fn begin_episodes(&mut self, seeds: &[u64]) {
        self.slots = seeds.iter().map(|_| self.fresh_slot()).collect();
    }

    fn act_episodes(&mut self, obs: &[Observation], slots: &[usize]) -> Result<Vec<Action>> {
        anyhow::ensure!(
            obs.len() == slots.len(),
            "{} observations for {} episode slots",
            obs.len(),
            slots.len()
        );
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        if let Some(&bad) = slots.iter().find(|&&s| s >= self.slots.len()) {
            anyhow::bail!(
                "episode slot {bad} was not begun ({} slots)",
                self.slots.len()
            );
        }
        let f = self.featuriser.encode_observations(obs)?;
        self.act_features(&f, slots)
    }
}

/// The mean silhouette score of `points` (rows of equal width) under `labels`: per point,
/// (b − a) / max(a, b) with a its mean Euclidean distance to its own cluster and b the
/// smallest mean distance to another cluster (0 for a point alone in its cluster); 1 means
/// tight, well separated clusters, 0 overlapping ones. O(n²): for samples of a few thousand.
pub fn silhouette(points: &[Vec<f32>], labels: &[usize]) -> f64 {
    assert_eq!(points.len(), labels.len(), "one label per point");
    let k = labels.iter().max().map_or(0, |m| m + 1);
    if k < 2 {
        return 0.0;
    }
    let dist = |a: &[f32], b: &[f32]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let mut total = 0.0;
    for (i, p) in points.iter().enumerate() {
        let mut sum = vec![0.0; k];
        let mut count = vec![0usize; k];
        for (j, q) in points.iter().enumerate() {
            if i != j {
                sum[labels[j]] += dist(p, q);
                count[labels[j]] += 1;
            }
        }
        let own = labels[i];
        if count[own] == 0 {
            continue;
        }
        let a = sum[own] / count[own] as f64;
        let b = (0..k)
            .filter(|&l| l != own && count[l] > 0)
            .map(|l| sum[l] / count[l] as f64)
            .fold(f64::INFINITY, f64::min);
        if b.is_finite() {
            total += (b - a) / a.max(b).max(1e-12);
        }
    }
    total / points.len() as f64
}

/// Updates per second of a skill model on batches of `batch` windows of `c` steps from
/// `data` (sampling included), over `steps` timed updates after `warmup` untimed ones (for
/// `perf train`).
pub fn window_updates_per_sec(
    learner: &mut dyn WindowLearner,
    data: &dyn BatchSource,
    rng: &mut AgentRng,
    batch: usize,
    c: usize,
    warmup: usize,
    steps: usize,
) -> Result<f64> {
    let n = data.num_windows(c);
    anyhow::ensure!(n > 0, "no window of {c} steps in the data");
    for _ in 0..warmup {
        learner.update(&data.windows(&sample_indices(rng, n, batch), c))?;
    }
    let t0 = std::time::Instant::now();
    for _ in 0..steps {
        learner.update(&data.windows(&sample_indices(rng, n, batch), c))?;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64().max(1e-12))
}

/// The range of a skill decoder's action log σ (the official IQL actor's).
pub const ACTION_LOG_STD_RANGE: (f32, f32) = (-5.0, 2.0);

/// A diagonal Gaussian's (μ, log σ) from a head's output (…, 2d), log σ clamped to `range`.
pub fn gaussian_split(
    out: &Tensor,
    d: usize,
    range: (f32, f32),
) -> candle_core::Result<(Tensor, Tensor)> {
    let mean = out.narrow(candle_core::D::Minus1, 0, d)?;
    let log_std = crate::nn::clamp_log_std(&out.narrow(candle_core::D::Minus1, d, d)?, range)?;
    Ok((mean, log_std))
}

/// The skill decoder of the latent-skill planners (OPAL, HsO-VP): π(a|s, z), a GRU over
/// concat(f(sₜ), z) from a zero state at the skill's first step and a linear head → (μ_a,
/// log σ_a), Gaussian over `[steer, accel]`. Variables `decoder.*` (the GRU) and
/// `action_head.*`, created in that order.
#[derive(Clone, Debug)]
pub struct SkillDecoder {
    gru: crate::Gru,
    head: crate::Linear,
    latent_dim: usize,
}

impl SkillDecoder {
    /// A decoder for features of width `fdim`, skills of width `latent_dim`, `hidden` GRU
    /// units.
    pub fn new(
        pb: &crate::ParamBuilder,
        fdim: usize,
        latent_dim: usize,
        hidden: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            gru: crate::Gru::new(&pb.pp("decoder"), fdim + latent_dim, hidden)?,
            head: crate::Linear::new(&pb.pp("action_head"), hidden, 2 * crate::ACTION_DIM)?,
            latent_dim,
        })
    }

    /// π(a|s, z) over whole windows: features (n, c, F), skills (n, d) → (μ_a, log σ_a), each
    /// (n, c, 2).
    pub fn decode(&self, f: &Tensor, z: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        use candle_core::Module;
        let (n, c, _) = f.dims3()?;
        let zs = z
            .unsqueeze(1)?
            .broadcast_as((n, c, self.latent_dim))?
            .contiguous()?;
        let hs = self.gru.seq(&Tensor::cat(&[f, &zs], 2)?, None)?;
        gaussian_split(
            &self.head.forward(&hs)?,
            crate::ACTION_DIM,
            ACTION_LOG_STD_RANGE,
        )
    }

    /// One step for acting: features (n, F), skills (n, d), hidden (n, H) → (μ_a (n, 2),
    /// next hidden (n, H)).
    pub fn step(
        &self,
        f: &Tensor,
        z: &Tensor,
        h: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        use candle_core::Module;
        let next = self.gru.step(&Tensor::cat(&[f, z], 1)?, h)?;
        let mean = self.head.forward(&next)?.narrow(1, 0, crate::ACTION_DIM)?;
        Ok((mean, next))
    }
}

/// The c-step windows `kept` of a source, as a source of windows (a filtered skill dataset):
/// window j is the source's window `kept[j]`; transitions and everything else are the
/// source's.
pub struct WindowSubset<'a> {
    base: &'a dyn BatchSource,
    c: usize,
    kept: Vec<usize>,
}

impl<'a> WindowSubset<'a> {
    /// The windows `kept` (indices of `base`'s windows of length `c`).
    pub fn new(base: &'a dyn BatchSource, c: usize, kept: Vec<usize>) -> Result<Self> {
        let n = base.num_windows(c);
        if let Some(&bad) = kept.iter().find(|&&j| j >= n) {
            anyhow::bail!("window {bad} kept, but the source has {n} windows of {c} steps");
        }
        Ok(Self { base, c, kept })
    }
}

impl BatchSource for WindowSubset<'_> {
    fn spec(&self) -> DataSpec {
        self.base.spec()
    }
    fn len(&self) -> usize {
        self.base.len()
    }
    fn episodes(&self) -> Vec<Range<usize>> {
        self.base.episodes()
    }
    fn transitions(&self, indices: &[usize]) -> TransitionBatch {
        self.base.transitions(indices)
    }
    fn transitions_without_next(&self, indices: &[usize]) -> TransitionBatch {
        self.base.transitions_without_next(indices)
    }
    fn num_windows(&self, c: usize) -> usize {
        if c == self.c {
            self.kept.len()
        } else {
            0
        }
    }
    fn windows(&self, indices: &[usize], c: usize) -> WindowBatch {
        assert_eq!(
            c, self.c,
            "a window subset serves windows of {} steps",
            self.c
        );
        let idx: Vec<usize> = indices.iter().map(|&j| self.kept[j]).collect();
        self.base.windows(&idx, c)
    }
    fn window_actions(&self, indices: &[usize], c: usize) -> Vec<f32> {
        let idx: Vec<usize> = indices.iter().map(|&j| self.kept[j]).collect();
        self.base.window_actions(&idx, c)
    }
    fn all_measurements(&self) -> Vec<f32> {
        self.base.all_measurements()
    }
    fn rewards(&self) -> Vec<f32> {
        self.base.rewards()
    }
    fn frozen_encoder(&self) -> Option<&Featuriser> {
        self.base.frozen_encoder()
    }
}

/// Writes a trained skill model into its stage folder `dir`: `config.json` (`config`),
/// `skills.safetensors` (`weights`), `encoder/` when `input` trains its own encoder,
/// `metrics.json` and the history (the layout every skill planner's stage uses).
pub fn save_skill_stage<C: serde::Serialize>(
    dir: &Path,
    config: &C,
    weights: &VarMap,
    input: &StateInput,
    metrics: &Metrics,
    history: &[(usize, Metrics)],
) -> Result<()> {
    save_checkpoint(dir, config, &[("skills", weights)])?;
    if let StateInput::EndToEnd(f) = input {
        f.save(&dir.join("encoder"))?;
    }
    std::fs::write(
        dir.join("metrics.json"),
        serde_json::to_string_pretty(metrics)?,
    )?;
    crate::checkpoint::write_history(dir, history)
}

/// [`crate::Algorithm::train_with`] for a skill planner given one source: `data` serves as
/// the skill data, the training towns' and the row's, and `validation` as the held-out part
/// of each; the shared stages live in a temporary folder of this call alone (its name counts
/// the calls, so concurrent trainings of one algorithm and seed in one process keep apart),
/// removed afterwards.
pub fn train_on_one_source(
    alg: &dyn crate::Algorithm,
    data: &dyn BatchSource,
    validation: Option<&dyn BatchSource>,
    seed: u64,
    progress: &mut ProgressFn<'_>,
) -> Result<crate::Trained> {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = std::env::temp_dir().join(format!(
        "{}-stages-{}-{seed}-{call}",
        alg.name(),
        std::process::id()
    ));
    let stages = crate::FolderStages::new(&tmp);
    let out = alg.train_on(
        &crate::TrainingData {
            main: data,
            train: data,
            skills: Some(data),
            stages: &stages,
            validation: crate::HeldOut {
                main: validation,
                train: validation,
                skills: validation,
            },
        },
        seed,
        progress,
    );
    let _ = std::fs::remove_dir_all(&tmp);
    out
}

/// Every state of `main` and of its held-out episodes `held_out` encoded once by `f` (a
/// skill model's own encoder, trained end to end on rasters), for the high level that reads
/// them as cached features from then on.
pub fn encode_with(
    f: &Featuriser,
    main: &dyn BatchSource,
    held_out: Option<&dyn BatchSource>,
) -> Result<(crate::CachedFeatures, Option<crate::CachedFeatures>)> {
    let encode = |d: &dyn BatchSource| crate::CachedFeatures::build(d, f.clone(), 256);
    Ok((encode(main)?, held_out.map(encode).transpose()?))
}

/// A skill model's view of a fixed sample of windows, for the skill analysis of the
/// leaderboard (the paper's Fig. 4): the latent each window is relabelled with, its option
/// where the model has options, and how far each posterior dimension is from its prior
/// (posterior collapse shows as a KL of about 0).
#[derive(Clone, Debug, PartialEq)]
pub struct SkillEmbedding {
    /// The relabelling latent of each window, row-major (n · `dim`).
    pub z: Vec<f32>,
    /// d_z.
    pub dim: usize,
    /// The option (discrete skill) of each window, for a model with options.
    pub options: Option<Vec<u32>>,
    /// Per latent dimension, the mean over the windows of KL(q(z_d|τ) ‖ p(z_d|s₀)) [nats]
    /// (for a model with options, both under the window's option).
    pub kl_per_dim: Vec<f64>,
    /// The mean KL(q(y|τ) ‖ p(y|s₀)) [nats], for a model with options.
    pub kl_options: Option<f64>,
}

impl SkillEmbedding {
    /// The number of windows.
    pub fn len(&self) -> usize {
        self.z.len() / self.dim.max(1)
    }

    /// Whether it holds no window.
    pub fn is_empty(&self) -> bool {
        self.z.is_empty()
    }

    /// The latents as rows.
    pub fn rows(&self) -> Vec<Vec<f32>> {
        self.z
            .chunks(self.dim.max(1))
            .map(<[f32]>::to_vec)
            .collect()
    }
}

/// Per dimension, the mean over rows of KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) of (n, d) tensors
/// ([`crate::dist::gaussian_kl_terms`]).
pub fn mean_kl_per_dim(
    mean_q: &Tensor,
    log_std_q: &Tensor,
    mean_p: &Tensor,
    log_std_p: &Tensor,
) -> Result<Vec<f64>> {
    Ok(
        crate::dist::gaussian_kl_terms(mean_q, log_std_q, mean_p, log_std_p)?
            .to_dtype(candle_core::DType::F64)?
            .mean(0)?
            .to_vec1::<f64>()?,
    )
}

/// Runs `encode` over the windows at `indices` of `data` in chunks of `chunk` and joins the
/// per-chunk embeddings (the KLs weighted by chunk size).
pub fn embed_windows(
    data: &dyn BatchSource,
    indices: &[usize],
    c: usize,
    chunk: usize,
    encode: &mut dyn FnMut(&WindowBatch) -> Result<SkillEmbedding>,
) -> Result<SkillEmbedding> {
    anyhow::ensure!(!indices.is_empty(), "no window to embed");
    let mut all: Option<SkillEmbedding> = None;
    for part in indices.chunks(chunk.max(1)) {
        let e = encode(&data.windows(part, c))?;
        anyhow::ensure!(
            e.len() == part.len(),
            "{} embeddings for {} windows",
            e.len(),
            part.len()
        );
        let w = part.len() as f64;
        all = Some(match all {
            None => SkillEmbedding {
                kl_per_dim: e.kl_per_dim.iter().map(|k| k * w).collect(),
                kl_options: e.kl_options.map(|k| k * w),
                ..e
            },
            Some(mut a) => {
                a.z.extend(e.z);
                if let (Some(o), Some(n)) = (a.options.as_mut(), e.options) {
                    o.extend(n);
                }
                for (s, k) in a.kl_per_dim.iter_mut().zip(&e.kl_per_dim) {
                    *s += k * w;
                }
                if let (Some(s), Some(k)) = (a.kl_options.as_mut(), e.kl_options) {
                    *s += k * w;
                }
                a
            }
        });
    }
    let mut e = all.context("no window to embed")?;
    let n = indices.len() as f64;
    e.kl_per_dim.iter_mut().for_each(|k| *k /= n);
    if let Some(k) = e.kl_options.as_mut() {
        *k /= n;
    }
    Ok(e)
}
