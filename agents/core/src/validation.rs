//! Held-out validation: a fixed sample of episodes no update ever reads, scored by every
//! learner at every log step beside its training loss.
//!
//! **Why.** A training-batch loss cannot say whether a learner has finished learning or has
//! started to memorise, and a critic's TD loss cannot say whether its values mean anything.
//! The runner holds out whole episodes (`benchmark::split`, chosen by episode seed) and hands
//! them to [`crate::Algorithm::train_with`]; a learner builds one [`ValidationSet`] over them
//! and [`crate::fit`] / [`crate::skills::fit_windows`] call its
//! [`crate::Learner::validate`] at every log step, merging the result into the history as
//! `val_<name>`.
//!
//! **What is scored.** The sample is fixed: [`VALIDATION_TRANSITIONS`] transitions and
//! [`VALIDATION_WINDOWS`] windows per window length, drawn without replacement from a
//! constant seed (not the training seed), so every seed and every log step of every learner
//! reads the same held-out states and the curves are comparable. Validation never draws from
//! the training generator: a learner trains to the same bits with or without it (tested).
//! A learner's validation metrics whose names end in `_loss` are its objectives (what the
//! budget rule reads); the others are diagnostics.
//!
//! **The one number a critic has.** A TD error on held-out data says that Q is consistent
//! with itself, not that it is right. [`critic_metrics`] also reports the gap between Q at the
//! data's executed action and the discounted Monte-Carlo return of the held-out episode from
//! that step on ([`ValidationSet::returns`], [`critic_metrics`]' `mc_loss` = mean |Q − G|, the
//! critics' objective): for the demonstrator's own actions that return
//! is an unbiased sample of Q of the behaviour policy, so a critic far from it in either
//! direction is diagnosed (the return stops at the episode's end; for a truncated episode it
//! under-counts the last ~1/(1 − γ) steps, which the gap then shows as a small positive bias).

use anyhow::Result;

use crate::algorithm::Metrics;
use crate::data::{BatchSource, TransitionBatch, WindowBatch};
use rand::Rng;

use crate::rng::agent_rng;

/// Transitions in a validation sample (fewer when the source has fewer).
pub const VALIDATION_TRANSITIONS: usize = 1024;

/// Windows in a validation sample of one window length (fewer when the source has fewer).
pub const VALIDATION_WINDOWS: usize = 512;

/// States a validation batch holds at once (the sample is scored in chunks of this size, so
/// a rendering source never holds the whole sample's rasters).
pub const VALIDATION_CHUNK: usize = 256;

/// The seed of every validation sample: a constant, so all seeds read the same sample.
const SAMPLE_SEED: u64 = 0x7661_6c69_6461_7465;

/// A fixed held-out sample of a validation source (see the module docs).
pub struct ValidationSet<'a> {
    source: &'a dyn BatchSource,
    indices: Vec<usize>,
    /// The sampled windows per window length, drawn at first use.
    windows: std::sync::Mutex<Vec<(usize, std::sync::Arc<Vec<usize>>)>>,
    /// The sample's Monte-Carlo returns per discount (by its bits), computed at first use.
    returns: std::sync::Mutex<Vec<(u64, std::sync::Arc<Vec<f32>>)>>,
}

impl<'a> ValidationSet<'a> {
    /// The fixed sample of `source` ([`VALIDATION_TRANSITIONS`] transitions).
    pub fn new(source: &'a dyn BatchSource) -> Self {
        Self::with_size(source, VALIDATION_TRANSITIONS)
    }

    /// A fixed sample of `size` transitions of `source` (all of them when it has fewer).
    pub fn with_size(source: &'a dyn BatchSource, size: usize) -> Self {
        Self {
            source,
            indices: fixed_sample(source.len(), size),
            windows: Default::default(),
            returns: Default::default(),
        }
    }

    /// The validation source.
    pub fn source(&self) -> &'a dyn BatchSource {
        self.source
    }

    /// The sampled transition indices (sorted, distinct).
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// Whether the sample is empty (a source with no transitions).
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// The sampled window indices of length `c` ([`VALIDATION_WINDOWS`] of them, fewer when
    /// the source has fewer; sorted, distinct; drawn once per length).
    pub fn window_indices(&self, c: usize) -> Vec<usize> {
        memo(&self.windows, c, || {
            fixed_sample(self.source.num_windows(c), VALIDATION_WINDOWS)
        })
        .to_vec()
    }

    /// The discounted Monte-Carlo return Σ_{k ≥ 0} γᵏ r_{t+k} to the end of its episode of
    /// every sampled transition, in sample order (computed once per discount).
    pub fn returns(&self, gamma: f64) -> Vec<f32> {
        memo(&self.returns, gamma.to_bits(), || {
            let all = self.source.monte_carlo_returns(gamma);
            self.indices.iter().map(|&i| all[i]).collect()
        })
        .to_vec()
    }

    /// `score` of every chunk of the sample (with next states, at most [`VALIDATION_CHUNK`]
    /// transitions each, and the chunk's offset into the sample), the chunks' metrics
    /// averaged weighted by their sizes: the sample's mean of any per-transition mean.
    pub fn mean_over_transitions(
        &self,
        score: &mut dyn FnMut(&TransitionBatch, usize) -> Result<Metrics>,
    ) -> Result<Metrics> {
        self.mean_over_chunks(true, score)
    }

    /// As [`ValidationSet::mean_over_transitions`], the chunks without next states
    /// ([`BatchSource::transitions_without_next`]: a rendering source renders half as much),
    /// for scores that read sₜ only.
    pub fn mean_over_states(
        &self,
        score: &mut dyn FnMut(&TransitionBatch, usize) -> Result<Metrics>,
    ) -> Result<Metrics> {
        self.mean_over_chunks(false, score)
    }

    /// The chunks of the sample with (`next`) or without next states, scored and averaged.
    fn mean_over_chunks(
        &self,
        next: bool,
        score: &mut dyn FnMut(&TransitionBatch, usize) -> Result<Metrics>,
    ) -> Result<Metrics> {
        let mut parts = Vec::new();
        for (k, chunk) in self.indices.chunks(VALIDATION_CHUNK).enumerate() {
            let b = if next {
                self.source.transitions(chunk)
            } else {
                self.source.transitions_without_next(chunk)
            };
            parts.push((chunk.len(), score(&b, k * VALIDATION_CHUNK)?));
        }
        Ok(weighted_mean(&parts))
    }

    /// As [`ValidationSet::mean_over_transitions`] for the sampled windows of length `c`.
    pub fn mean_over_windows(
        &self,
        c: usize,
        score: &mut dyn FnMut(&WindowBatch) -> Result<Metrics>,
    ) -> Result<Metrics> {
        let idx = self.window_indices(c);
        let mut parts = Vec::new();
        for chunk in idx.chunks((VALIDATION_CHUNK / c.max(1)).max(1)) {
            parts.push((chunk.len(), score(&self.source.windows(chunk, c))?));
        }
        Ok(weighted_mean(&parts))
    }
}

/// The value of `key` in `cache`, made by `make` the first time it is asked for.
fn memo<K: PartialEq + Copy, V>(
    cache: &std::sync::Mutex<Vec<(K, std::sync::Arc<V>)>>,
    key: K,
    make: impl FnOnce() -> V,
) -> std::sync::Arc<V> {
    let mut held = cache.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, v)) = held.iter().find(|(k, _)| *k == key) {
        return v.clone();
    }
    let v = std::sync::Arc::new(make());
    held.push((key, v.clone()));
    v
}

/// The mean of each metric over `parts` (size, metrics), weighted by size; a metric missing
/// from a part is averaged over the parts that have it.
pub fn weighted_mean(parts: &[(usize, Metrics)]) -> Metrics {
    let mut sum = Metrics::new();
    let mut weight = Metrics::new();
    for (n, m) in parts {
        for (k, v) in m {
            *sum.entry(k.clone()).or_insert(0.0) += *n as f64 * v;
            *weight.entry(k.clone()).or_insert(0.0) += *n as f64;
        }
    }
    sum.into_iter()
        .map(|(k, s)| {
            let w = weight[&k];
            (k, if w > 0.0 { s / w } else { 0.0 })
        })
        .collect()
}

/// `size` distinct indices of `0..n` (all when n ≤ size), sorted, from the constant
/// validation seed: a partial Fisher–Yates shuffle.
pub fn fixed_sample(n: usize, size: usize) -> Vec<usize> {
    if n <= size {
        return (0..n).collect();
    }
    let mut rng = agent_rng(SAMPLE_SEED);
    let mut all: Vec<usize> = (0..n).collect();
    for i in 0..size {
        let j = rng.random_range(i..n);
        all.swap(i, j);
    }
    let mut out = all[..size].to_vec();
    out.sort_unstable();
    out
}

/// Per transition of every episode, Σ_{k ≥ 0} γᵏ r_{t+k} to the episode's end, from the
/// per-transition `rewards` and the `episodes` ranges (no bootstrap after the last step).
pub fn discounted_returns_to_go(
    rewards: &[f32],
    episodes: &[std::ops::Range<usize>],
    gamma: f64,
) -> Vec<f32> {
    let mut out = vec![0f32; rewards.len()];
    for ep in episodes {
        let mut acc = 0f64;
        for t in ep.clone().rev() {
            acc = rewards[t] as f64 + gamma * acc;
            out[t] = acc as f32;
        }
    }
    out
}

/// What a critic predicts for a chunk of held-out transitions: Q at the executed action and
/// its TD target r + γ(1 − d)·(the learner's bootstrap value of s′), one each a transition.
pub struct CriticPrediction {
    /// Q(s, a_executed).
    pub q: Vec<f32>,
    /// The TD target of the same transition.
    pub target: Vec<f32>,
}

/// The held-out critic metrics of `predict` over `validation` with discount `gamma`:
/// `td_error` (mean squared TD error), `mc_gap` (mean of Q − G, G the discounted Monte-Carlo
/// return of the held-out episode from that step) and `mc_loss` (mean |Q − G|, the critic's
/// objective). A critic equal to the true return has zero gaps (tested on a chain).
///
/// Why the gap and not the TD error is the objective: a critic that starts at zero satisfies
/// its Bellman equation on held-out data almost trivially (the error is about r²), and its TD
/// error grows as its values grow towards their fixed point, so a falling TD error does not
/// mean learning and a rising one does not mean harm; the distance to the return falls while
/// the values approach what the data's actions earned and levels off where they settle.
pub fn critic_metrics(
    validation: &ValidationSet<'_>,
    gamma: f64,
    predict: &mut dyn FnMut(&TransitionBatch) -> Result<CriticPrediction>,
) -> Result<Metrics> {
    let returns = validation.returns(gamma);
    validation.mean_over_transitions(&mut |b, at| {
        let p = predict(b)?;
        anyhow::ensure!(
            p.q.len() == b.len && p.target.len() == b.len,
            "a critic predicted {} values and {} targets for {} transitions",
            p.q.len(),
            p.target.len(),
            b.len
        );
        Ok(gap_metrics(&p, &returns[at..at + b.len]))
    })
}

/// The per-chunk means of [`critic_metrics`] for predictions `p` and returns `g`.
fn gap_metrics(p: &CriticPrediction, g: &[f32]) -> Metrics {
    let n = p.q.len().max(1) as f64;
    let mut td = 0f64;
    let mut gap = 0f64;
    let mut abs = 0f64;
    for ((&q, &t), &g) in p.q.iter().zip(&p.target).zip(g) {
        td += ((q - t) as f64).powi(2);
        gap += (q - g) as f64;
        abs += ((q - g) as f64).abs();
    }
    Metrics::from([
        ("td_error".to_string(), td / n),
        ("mc_gap".to_string(), gap / n),
        ("mc_loss".to_string(), abs / n),
    ])
}

/// `metrics` with every name prefixed by `val_` (how validation metrics enter a history).
pub fn prefixed(metrics: Metrics) -> Metrics {
    metrics
        .into_iter()
        .map(|(k, v)| (format!("val_{k}"), v))
        .collect()
}

/// A tensor's values as a flat `Vec<f32>`.
pub fn values(t: &candle_core::Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// An actor's held-out action error over `validation`: `action_loss`, the mean over
/// transitions and action dimensions of w_d·(π(s)_d − a_d)² against the label actions a (the
/// expert's, or the relabelled latents of a skill source), as
/// [`crate::dist::weighted_mse`] computes it (`weights`: one per dimension, or empty for 1
/// each), and for driving actions the plain squared error of each dimension
/// (`action_mse_steer`, `action_mse_accel`). `act` is the learner's deterministic action of
/// n states, (n, |A|).
pub fn action_errors(
    validation: &ValidationSet<'_>,
    weights: &[f64],
    act: &mut dyn FnMut(&crate::data::StateBatch, usize) -> Result<candle_core::Tensor>,
) -> Result<Metrics> {
    validation.mean_over_states(&mut |b, _| {
        let pred = values(&act(&b.obs, b.len)?)?;
        let d = b.action_dim().max(1);
        anyhow::ensure!(
            pred.len() == b.actions.len(),
            "an actor gave {} values for {} transitions of {d} action dimensions",
            pred.len(),
            b.len
        );
        anyhow::ensure!(
            weights.is_empty() || weights.len() == d,
            "{} action weights for {d} action dimensions",
            weights.len()
        );
        let mut weighted = 0f64;
        let mut per_dim = vec![0f64; d];
        for (k, (&p, &a)) in pred.iter().zip(&b.actions).enumerate() {
            let e = ((p - a) as f64).powi(2);
            per_dim[k % d] += e;
            weighted += weights.get(k % d).copied().unwrap_or(1.0) * e;
        }
        let n = b.len.max(1) as f64;
        let mut m = Metrics::from([("action_loss".to_string(), weighted / (n * d as f64))]);
        if d == crate::data::ACTION_DIM {
            m.insert("action_mse_steer".into(), per_dim[0] / n);
            m.insert("action_mse_accel".into(), per_dim[1] / n);
        }
        Ok(m)
    })
}
