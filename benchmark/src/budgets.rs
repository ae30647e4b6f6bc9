//! Where each learner's held-out loss stops improving: the plateau rule and `budgets.md`.
//!
//! **The rule.** A learner's objectives are its held-out metrics named `val_*loss`
//! (`agent_core::validation`). For one objective of one run, logged at steps s₁ < s₂ < … of a
//! budget of B updates, with windows of H = [`HORIZON_SHARE`] · B updates: the *plateau step*
//! is the first logged step s at which the mean of the values logged in the next window
//! (s, s + H] is no more than [`TOLERANCE`] (1 %) of |mean| below the mean of the values in the
//! window before, (s − H, s]: over the next fifth of the updates it improves by less than 1 %.
//! Windowed means, not single points, because a held-out loss measured on one fixed sample
//! still moves from log step to log step with the weights (the encoder's reward term by
//! ±30 %); a single low point would otherwise pass for a plateau. A step whose next window
//! runs past the last logged step cannot be judged, so a curve that still improves over its
//! last fifth has no plateau ("still improving"): its budget is too short. The value at the
//! plateau is the mean of the window before it, the value at the end the mean of the last
//! window. The table gives the latest plateau over the seeds, since a budget has to serve
//! every seed.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::curves::{History, VALIDATION_PREFIX};

/// The share of a run's budget a value must hold for (the horizon H of the module docs).
pub const HORIZON_SHARE: f64 = 0.2;

/// The relative improvement below which a curve counts as flat over the horizon.
pub const TOLERANCE: f64 = 0.01;

/// The file the table is written to in a results folder.
pub const FILE: &str = "budgets.md";

/// The plateau step of the curve `points` ((step, value) in step order, lower is better)
/// of a phase of `budget` updates ending at its last logged step (see the module docs);
/// `None` while it still improves.
pub fn plateau_step(points: &[(usize, f64)], budget: usize) -> Option<usize> {
    let h = horizon(budget);
    let last = points.last()?.0;
    let start = last.saturating_sub(budget);
    points.iter().find_map(|&(s, _)| {
        if s < start + h || s + h > last {
            return None;
        }
        let before = window_mean(points, s.saturating_sub(h), s)?;
        let after = window_mean(points, s, s + h)?;
        (after >= before - TOLERANCE * before.abs()).then_some(s)
    })
}

/// The updates of the phase that logged `points`: from one log interval before its first
/// point to its last. A learner whose phases share one step axis (IRIS's low level, proposal
/// and value, one after another) logs each phase's metrics from where the last one ended.
pub fn phase_updates(points: &[(usize, f64)]) -> usize {
    match points {
        [] => 0,
        [(s, _)] => *s,
        [(a, _), (b, _), ..] => points[points.len() - 1].0 - a + (b - a),
    }
}

/// The window H of a budget of `budget` updates (at least one update).
fn horizon(budget: usize) -> usize {
    ((HORIZON_SHARE * budget as f64).ceil() as usize).max(1)
}

/// The mean of the finite values logged at steps in (from, to]; `None` when there are none.
pub fn window_mean(points: &[(usize, f64)], from: usize, to: usize) -> Option<f64> {
    let (sum, n) = points
        .iter()
        .filter(|(s, v)| *s > from && *s <= to && v.is_finite())
        .fold((0.0, 0usize), |(sum, n), (_, v)| (sum + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Whether `name` is a held-out objective (`val_…loss`).
pub fn is_objective(name: &str) -> bool {
    name.starts_with(VALIDATION_PREFIX) && name.ends_with("loss")
}

/// One objective of one agent over its seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Plateau {
    /// The agent (or `encoder`).
    pub agent: String,
    /// The held-out metric.
    pub metric: String,
    /// The updates its phase ran ([`phase_updates`]).
    pub budget: usize,
    /// Per seed: (seed, plateau step or `None`, the mean of the window before it, the mean
    /// of the last window).
    pub seeds: Vec<(u64, Option<usize>, Option<f64>, f64)>,
}

impl Plateau {
    /// The latest plateau over the seeds, `None` when some seed still improves.
    pub fn latest(&self) -> Option<usize> {
        self.seeds
            .iter()
            .map(|s| s.1)
            .try_fold(0, |acc, p| p.map(|p| acc.max(p)))
    }
}

/// Every objective of every run in `runs`, by agent and metric name.
pub fn plateaus(runs: &[History]) -> Vec<Plateau> {
    let mut by: BTreeMap<(String, String), Plateau> = BTreeMap::new();
    for h in runs {
        let mut names: Vec<&String> = h
            .points
            .iter()
            .flat_map(|(_, m)| m.keys())
            .filter(|n| is_objective(n))
            .collect();
        names.sort();
        names.dedup();
        for name in names {
            let points: Vec<(usize, f64)> = h
                .points
                .iter()
                .filter_map(|(s, m)| m.get(name).map(|v| (*s, *v)))
                .collect();
            let Some(&(last, end)) = points.last() else {
                continue;
            };
            let budget = phase_updates(&points);
            let at = plateau_step(&points, budget);
            let w = horizon(budget);
            let value_at = at.and_then(|s| window_mean(&points, s.saturating_sub(w), s));
            let end = window_mean(&points, last.saturating_sub(w), last).unwrap_or(end);
            let entry = by
                .entry((h.agent.clone(), name.clone()))
                .or_insert_with(|| Plateau {
                    agent: h.agent.clone(),
                    metric: name.clone(),
                    budget,
                    seeds: Vec::new(),
                });
            entry.budget = entry.budget.max(budget);
            entry.seeds.push((h.seed, at, value_at, end));
        }
    }
    by.into_values().collect()
}

/// `budgets.md`: per agent and objective, the budget, each seed's plateau step and the
/// held-out value at the plateau and at the end (see the module docs for the rule).
pub fn markdown(runs: &[History]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Where the held-out losses stop improving\n\n\
         Plateau step: the first logged step after which the held-out loss improves by less \
         than {:.0} % over the next {:.0} % of the updates, comparing the mean of the next window \
         with the mean of the window before (`benchmark::budgets`); \"still improving\": no \
         such step, the budget is too short for it. Values: the window before each seed's \
         plateau and the last window, means over the seeds.\n",
        TOLERANCE * 100.0,
        HORIZON_SHARE * 100.0
    );
    let _ = writeln!(
        s,
        "| learner | held-out loss | budget | plateau step per seed | latest plateau | value at plateau | value at the end |"
    );
    let _ = writeln!(s, "|---|---|---:|---|---:|---:|---:|");
    for p in plateaus(runs) {
        let per_seed: Vec<String> = p
            .seeds
            .iter()
            .map(|(seed, at, _, _)| match at {
                Some(at) => format!("s{seed}: {at}"),
                None => format!("s{seed}: still improving"),
            })
            .collect();
        let mean = |v: &mut dyn Iterator<Item = f64>| {
            let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
            (n > 0).then(|| sum / n as f64)
        };
        let at = mean(&mut p.seeds.iter().filter_map(|s| s.2));
        let end = mean(&mut p.seeds.iter().map(|s| s.3)).unwrap_or(f64::NAN);
        let _ = writeln!(
            s,
            "| {} | `{}` | {} | {} | {} | {} | {} |",
            p.agent,
            p.metric,
            p.budget,
            per_seed.join(", "),
            p.latest()
                .map_or("still improving".to_string(), |l| l.to_string()),
            at.map_or("—".to_string(), format_value),
            format_value(end)
        );
    }
    s
}

/// A value with four significant digits.
fn format_value(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (3 - v.abs().log10().floor() as i32).clamp(0, 8) as usize;
    format!("{v:.digits$}")
}

/// Writes [`FILE`] into the results folder `out` when `runs` have held-out objectives
/// (nothing otherwise).
pub fn write(out: &std::path::Path, runs: &[History]) -> anyhow::Result<()> {
    if plateaus(runs).is_empty() {
        return Ok(());
    }
    crate::cache::write_atomic(&out.join(FILE), markdown(runs).as_bytes())
}
