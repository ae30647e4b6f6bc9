//! The training loop every flat agent shares: a [`Learner`] with one `update(batch) ->
//! Metrics` and one `validate(held-out sample) -> Metrics`, [`fit`] (seeded batches,
//! progress, averaged learning curves with the held-out metrics beside them), the weight
//! digest of a learner, and [`updates_per_sec`] for `perf train`.

use std::time::Instant;

use anyhow::Result;
use candle_core::Tensor;
use candle_nn::VarMap;

use crate::algorithm::{Metrics, Progress, ProgressFn};
use crate::data::{BatchSource, StateBatch, TransitionBatch};
use crate::rng::{sample_indices, AgentRng};
use crate::validation::{prefixed, ValidationSet};

/// An agent's networks and optimisers, one gradient update at a time.
pub trait Learner {
    /// One update on a batch of transitions (drawn at transition `indices` of the source, for
    /// learners that precompute per-transition quantities such as returns); returns the losses
    /// and diagnostics.
    fn update(&mut self, batch: &TransitionBatch, indices: &[usize]) -> Result<Metrics>;
    /// The deterministic action of `n` states, (n, 2), as the policy will act.
    fn act(&self, states: &StateBatch, n: usize) -> Result<Tensor>;
    /// Every weight map, named (online networks, targets, learned scalars).
    fn varmaps(&self) -> Vec<(&str, &VarMap)>;
    /// Whether [`Learner::update`] reads sₜ₊₁ (`next_obs`); when false, batches come from
    /// [`BatchSource::transitions_without_next`]. Default: true.
    fn reads_next_states(&self) -> bool {
        true
    }
    /// The learner's losses on the held-out sample `validation`, without an update and
    /// without drawing from any training generator (see [`crate::validation`]): names ending
    /// in `_loss` are its objectives. Default: none.
    fn validate(&self, validation: &ValidationSet<'_>) -> Result<Metrics> {
        let _ = validation;
        Ok(Metrics::new())
    }
}

/// The batch of transitions `idx` that `learner` needs.
fn batch_for(learner: &dyn Learner, data: &dyn BatchSource, idx: &[usize]) -> TransitionBatch {
    if learner.reads_next_states() {
        data.transitions(idx)
    } else {
        data.transitions_without_next(idx)
    }
}

/// One digest over all of a learner's maps (names and bit patterns, see
/// [`crate::weight_digest`]): equal digests mean bit-identical weights.
pub fn learner_digest(learner: &dyn Learner) -> Result<u64> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for (name, vm) in learner.varmaps() {
        for b in name.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
        h = (h ^ crate::weight_digest(vm)?).wrapping_mul(0x0000_0100_0000_01b3);
    }
    Ok(h)
}

/// Runs `steps` updates on batches of `batch` transitions drawn uniformly with replacement
/// from `rng` (the same draws as [`BatchSource::sample_transitions`]). Every `log_every`
/// updates the metrics averaged over them go to `progress` and into the history, with the
/// learner's [`Learner::validate`] on `validation` beside them (as `val_<name>`) when a
/// held-out sample is given; returns the last averaged metrics (plus `updates` and
/// `train_seconds`) and the history.
#[allow(clippy::too_many_arguments)]
pub fn fit<'l>(
    learner: &mut (dyn Learner + 'l),
    data: &dyn BatchSource,
    validation: Option<&ValidationSet<'_>>,
    rng: &mut AgentRng,
    steps: usize,
    batch: usize,
    log_every: usize,
    phase: &str,
    progress: &mut ProgressFn<'_>,
) -> Result<(Metrics, Vec<(usize, Metrics)>)> {
    let validate = validation.map(|v| move |l: &(dyn Learner + 'l)| l.validate(v));
    run_learner_updates(
        learner,
        steps,
        log_every,
        phase,
        progress,
        &mut |l| {
            let idx = sample_indices(rng, data.len(), batch);
            let b = batch_for(l, data, &idx);
            l.update(&b, &idx)
        },
        validate
            .as_ref()
            .map(|f| f as &dyn Fn(&(dyn Learner + 'l)) -> Result<Metrics>),
    )
}

/// A held-out score of a learner of type `L` ([`run_learner_updates`]).
pub type ValidateFn<'a, L> = dyn Fn(&L) -> Result<Metrics> + 'a;

/// [`run_updates`] over one learner: `update` makes one update of it and `validate`, when
/// given, scores it on held-out data without changing it at every log step; the learner is
/// lent to one of the two at a time. The loop of [`fit`], [`crate::skills::fit_windows`] and
/// the encoder's pre-training.
pub fn run_learner_updates<L: ?Sized>(
    learner: &mut L,
    steps: usize,
    log_every: usize,
    phase: &str,
    progress: &mut ProgressFn<'_>,
    update: &mut dyn FnMut(&mut L) -> Result<Metrics>,
    validate: Option<&ValidateFn<'_, L>>,
) -> Result<(Metrics, Vec<(usize, Metrics)>)> {
    let learner = std::cell::RefCell::new(learner);
    let mut held_out = validate.map(|f| {
        let learner = &learner;
        move || f(&**learner.borrow())
    });
    run_updates(
        steps,
        log_every,
        phase,
        progress,
        &mut || update(&mut **learner.borrow_mut()),
        held_out
            .as_mut()
            .map(|f| f as &mut dyn FnMut() -> Result<Metrics>),
    )
}

/// The loop of [`fit`] and [`crate::skills::fit_windows`]: `steps` calls of `update`, the
/// metrics averaged over every `log_every` of them, with `validate`'s held-out metrics
/// (prefixed `val_`) when given, reported to `progress` (phase `phase`) and kept as the
/// history; returns the last average (plus `updates`, `train_seconds` and
/// `validation_seconds`, the time `validate` took) and the history.
pub fn run_updates(
    steps: usize,
    log_every: usize,
    phase: &str,
    progress: &mut ProgressFn<'_>,
    update: &mut dyn FnMut() -> Result<Metrics>,
    mut validate: Option<&mut dyn FnMut() -> Result<Metrics>>,
) -> Result<(Metrics, Vec<(usize, Metrics)>)> {
    let log_every = log_every.max(1);
    let start = Instant::now();
    let mut history = Vec::new();
    let mut sum = Metrics::new();
    let mut count = 0usize;
    let mut last = Metrics::new();
    let mut validation_seconds = 0.0;
    for step in 1..=steps {
        let m = update()?;
        for (k, v) in m {
            *sum.entry(k).or_insert(0.0) += v;
        }
        count += 1;
        if step % log_every == 0 || step == steps {
            let mut avg: Metrics = sum
                .iter()
                .map(|(k, v)| (k.clone(), v / count as f64))
                .collect();
            if let Some(v) = validate.as_mut() {
                let t0 = Instant::now();
                avg.extend(prefixed(v()?));
                validation_seconds += t0.elapsed().as_secs_f64();
            }
            progress(&Progress {
                phase: phase.to_string(),
                step,
                total: steps,
                metrics: avg.clone(),
            });
            history.push((step, avg.clone()));
            last = avg;
            sum.clear();
            count = 0;
        }
    }
    last.insert("updates".into(), steps as f64);
    last.insert("train_seconds".into(), start.elapsed().as_secs_f64());
    if validate.is_some() {
        last.insert("validation_seconds".into(), validation_seconds);
    }
    Ok((last, history))
}

/// Updates per second of `learner` on batches of `batch` from `data` (sampling included),
/// over `steps` timed updates after `warmup` untimed ones.
pub fn updates_per_sec(
    learner: &mut dyn Learner,
    data: &dyn BatchSource,
    rng: &mut AgentRng,
    batch: usize,
    warmup: usize,
    steps: usize,
) -> Result<f64> {
    for _ in 0..warmup {
        let idx = sample_indices(rng, data.len(), batch);
        let b = batch_for(learner, data, &idx);
        learner.update(&b, &idx)?;
    }
    let t0 = Instant::now();
    for _ in 0..steps {
        let idx = sample_indices(rng, data.len(), batch);
        let b = batch_for(learner, data, &idx);
        learner.update(&b, &idx)?;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64().max(1e-12))
}

/// A scalar tensor as f64 (for metrics).
pub fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .mean_all()?
        .to_scalar::<f64>()?)
}
