//! Statistics a reader can trust: interquartile means with stratified-bootstrap confidence
//! intervals, and probabilities of improvement, from the per-episode rows.
//!
//! **Why.** A mean ± std over three seeds says little about whether planner A is better than
//! planner B: one training run moved IQL by 15 driving-score points between two CPUs. Agarwal
//! et al., "Deep Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS
//! 2021; the `rliable` library) recommend, for few runs, (1) the *interquartile mean* (IQM),
//! the mean of the middle 50 % of all scores, robust to the outlier episodes a mean follows
//! and less wasteful than a median; (2) *stratified bootstrap* confidence intervals, which
//! resample the runs of each task independently, so the interval reflects run-to-run
//! variability without mixing tasks of different difficulty; and (3) the *probability of
//! improvement* P(X > Y), the chance that a run of X on a task beats a run of Y on it, which
//! says how often an ordering holds rather than by how much the averages differ.
//!
//! **What is what here.** A *task* (rliable's stratum) is an evaluation route of the table;
//! its *runs* are the evaluation seeds (with `training.seeds > 1`, training seed k paired with
//! evaluation seed k, so a run covers training and evaluation). The score is the per-episode
//! driving score. Per planner and table:
//!
//! - IQM: `scipy.stats.trim_mean(scores, 0.25)` over all routes × seeds, as rliable's
//!   `aggregate_iqm` — the ⌊n/4⌋ lowest and highest scores are dropped, the rest averaged;
//! - its 95 % interval: [`RESAMPLES`] stratified resamples (per route, its seeds drawn with
//!   replacement), the IQM of each, and the 2.5th and 97.5th percentiles of those (linear
//!   interpolation, NumPy's default; rliable's `percentile` method);
//! - P(X > Y): per route, the Mann–Whitney U statistic of X's seeds against Y's divided by
//!   the number of pairs (a tie counts ½), averaged over the routes both planners have
//!   (rliable's `probability_of_improvement`); its interval resamples X's and Y's seeds
//!   independently within each route (rliable's `StratifiedIndependentBootstrap`).
//!
//! **Determinism.** Every bootstrap draws from its own ChaCha8 stream seeded from [`SEED`],
//! the table and the planner (or pair), never from a global generator, and the work units
//! are independent, so the intervals are bit-identical on every run and thread count.
//! Pairs (X, Y) and (Y, X) share one bootstrap: P(Y > X) = 1 − P(X > Y) on every resample.
//!
//! **Resamples.** rliable uses 50,000; we use [`RESAMPLES`] = 10,000, whose Monte Carlo
//! error on a percentile (well under 0.1 driving-score points on the default preset) is far
//! below the intervals' widths, and which keeps the statistics of the default leaderboard
//! (5 policies, 2 tables, 72 episodes each) well under a second on one core.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::rng::mix;

use crate::eval::EpisodeRow;

/// Bootstrap resamples per interval (rliable uses 50,000; see the module docs).
pub const RESAMPLES: usize = 10_000;

/// Confidence level of the intervals.
pub const CONFIDENCE: f64 = 0.95;

/// Root seed of every bootstrap stream.
pub const SEED: u64 = 0x5EED_0B00_7572_4150;

/// An ordering "holds" when its probability of improvement is at least this (issue 19);
/// below it an ordering whose interval stays above ½ "leans", any other is within noise.
pub const HOLDS_AT: f64 = 0.75;

/// The scores of one planner in one table, by stratum: `(route, the seeds' scores)`, routes
/// ascending, seeds in ascending seed order.
pub type Strata = Vec<(usize, Vec<f64>)>;

/// A point estimate with its confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The statistic on the data.
    pub point: f64,
    /// Lower end of the interval.
    pub lo: f64,
    /// Upper end of the interval.
    pub hi: f64,
}

/// The interquartile mean: the mean of `values` after dropping the ⌊n/4⌋ lowest and the
/// ⌊n/4⌋ highest (`scipy.stats.trim_mean(values, 0.25)`); NaN for no values.
pub fn iqm(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    iqm_in_place(&mut v)
}

/// [`iqm`] that sorts `v` in place (the bootstrap's buffer).
fn iqm_in_place(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// The `q`-quantile (0 ≤ q ≤ 1) of ascending `sorted`, linearly interpolated between the
/// closest ranks (NumPy's default `linear` method); NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let i = h.floor() as usize;
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] + (h - i as f64) * (sorted[j] - sorted[i])
}

/// P(X > Y) of one task: the fraction of (x, y) pairs with x > y, a tie counting ½ (the
/// Mann–Whitney U statistic over the number of pairs); NaN if either side is empty.
pub fn pairwise_win_rate(x: &[f64], y: &[f64]) -> f64 {
    if x.is_empty() || y.is_empty() {
        return f64::NAN;
    }
    let mut u = 0.0;
    for a in x {
        for b in y {
            u += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    u / (x.len() * y.len()) as f64
}

/// The tasks two planners share, as pairs of score lists (routes in `x`'s order).
fn shared<'a>(x: &'a Strata, y: &'a Strata) -> Vec<(&'a [f64], &'a [f64])> {
    x.iter()
        .filter_map(|(r, xs)| {
            y.iter()
                .find(|(q, _)| q == r)
                .map(|(_, ys)| (xs.as_slice(), ys.as_slice()))
        })
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .collect()
}

/// rliable's probability of improvement of `x` over `y`: [`pairwise_win_rate`] averaged over
/// the routes both have; NaN when they share none.
pub fn probability_of_improvement(x: &Strata, y: &Strata) -> f64 {
    let tasks = shared(x, y);
    if tasks.is_empty() {
        return f64::NAN;
    }
    tasks
        .iter()
        .map(|(a, b)| pairwise_win_rate(a, b))
        .sum::<f64>()
        / tasks.len() as f64
}

/// All scores of `s`, stratum after stratum.
pub fn flatten(s: &Strata) -> Vec<f64> {
    s.iter().flat_map(|(_, v)| v.iter().copied()).collect()
}

/// Draws `src.len()` values of `src` with replacement into `out`.
fn resample_into(rng: &mut ChaCha8Rng, src: &[f64], out: &mut Vec<f64>) {
    let n = src.len() as u32;
    out.extend((0..n).map(|_| src[rng.random_range(0..n) as usize]));
}

/// The percentile interval of bootstrap statistics `samples` (sorted in place).
fn interval(point: f64, samples: &mut [f64]) -> Estimate {
    samples.sort_unstable_by(f64::total_cmp);
    let tail = (1.0 - CONFIDENCE) / 2.0;
    Estimate {
        point,
        lo: percentile(samples, tail),
        hi: percentile(samples, 1.0 - tail),
    }
}

/// The IQM of `s` with its stratified-bootstrap interval: `resamples` resamples, each route's
/// seeds drawn with replacement, from the stream of `seed`.
pub fn bootstrap_iqm(s: &Strata, resamples: usize, seed: u64) -> Estimate {
    let point = iqm(&flatten(s));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut buf = Vec::with_capacity(flatten(s).len());
    let mut samples: Vec<f64> = (0..resamples)
        .map(|_| {
            buf.clear();
            for (_, v) in s {
                resample_into(&mut rng, v, &mut buf);
            }
            iqm_in_place(&mut buf)
        })
        .collect();
    interval(point, &mut samples)
}

/// P(X > Y) with its stratified independent-bootstrap interval, and P(Y > X) from the same
/// resamples: per shared route, X's and Y's seeds drawn with replacement independently.
pub fn bootstrap_improvement(
    x: &Strata,
    y: &Strata,
    resamples: usize,
    seed: u64,
) -> (Estimate, Estimate) {
    let tasks = shared(x, y);
    let point = probability_of_improvement(x, y);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut bx, mut by) = (Vec::new(), Vec::new());
    let mut samples: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut sum = 0.0;
            for (a, b) in &tasks {
                bx.clear();
                by.clear();
                resample_into(&mut rng, a, &mut bx);
                resample_into(&mut rng, b, &mut by);
                sum += pairwise_win_rate(&bx, &by);
            }
            sum / tasks.len() as f64
        })
        .collect();
    let mut reverse: Vec<f64> = samples.iter().map(|p| 1.0 - p).collect();
    (
        interval(point, &mut samples),
        interval(1.0 - point, &mut reverse),
    )
}

/// The driving scores of `policy` in `town`, by route (see [`Strata`]).
pub fn strata_of(rows: &[EpisodeRow], policy: &str, town: &str) -> Strata {
    let mut of: Vec<&EpisodeRow> = rows
        .iter()
        .filter(|r| r.policy == policy && r.town == town)
        .collect();
    of.sort_by_key(|r| (r.route, r.seed));
    let mut s: Strata = Vec::new();
    for r in of {
        match s.last_mut() {
            Some((route, v)) if *route == r.route => v.push(r.score.driving_score),
            _ => s.push((r.route, vec![r.score.driving_score])),
        }
    }
    s
}

/// One planner's IQM in one table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerStats {
    /// Policy id.
    pub policy: String,
    /// Label in the tables.
    pub label: String,
    /// Routes (strata).
    pub routes: usize,
    /// Episodes (routes × seeds).
    pub episodes: usize,
    /// IQM of the driving score with its interval.
    pub iqm: Estimate,
}

/// The probability that `x` improves on `y`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Improvement {
    /// Policy id of X.
    pub x: String,
    /// Policy id of Y.
    pub y: String,
    /// P(X > Y) with its interval.
    pub p: Estimate,
}

/// What a pair's probability of improvement says about its order (X the planner with
/// P(X > Y) ≥ ½).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// P(X > Y) ≥ [`HOLDS_AT`]: X ranks above Y.
    Holds,
    /// P(X > Y) < [`HOLDS_AT`], but its whole interval lies above ½: X is more often better,
    /// not by enough for the ranking to hold.
    Leans,
    /// P(X > Y) < [`HOLDS_AT`] and its interval reaches ½: the order is within noise.
    WithinNoise,
}

/// The order of one pair of planners: `x` first when an order holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ordering {
    /// The planner ranked first (the better one when the order holds).
    pub x: String,
    /// The other planner.
    pub y: String,
    /// P(x > y) with its interval.
    pub p: Estimate,
    /// Whether the order holds.
    pub verdict: Verdict,
}

/// The statistics of one table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TableStats {
    /// "Table I" or "Table II".
    pub table: String,
    /// The evaluation town.
    pub town: String,
    /// Per planner, in the leaderboard's order.
    pub planners: Vec<PlannerStats>,
    /// P(X > Y) for every ordered pair of different planners.
    pub improvement: Vec<Improvement>,
    /// Every unordered pair once, with its verdict (rank stability).
    pub orderings: Vec<Ordering>,
}

/// How the statistics were made (written first in `stats.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Method {
    /// What the statistic is computed on.
    pub score: String,
    /// The strata and the runs.
    pub strata: String,
    /// Bootstrap resamples per interval.
    pub resamples: usize,
    /// Confidence level.
    pub confidence: f64,
    /// The interval method.
    pub interval: String,
    /// Root seed of the bootstrap streams.
    pub seed: u64,
    /// The threshold at which an ordering holds.
    pub holds_at: f64,
    /// The reference.
    pub reference: String,
}

/// Everything in `stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// How.
    pub method: Method,
    /// Per table.
    pub tables: Vec<TableStats>,
}

/// A table to compute: title and town.
#[derive(Clone, Debug)]
pub struct TableInput {
    /// "Table I" or "Table II".
    pub title: String,
    /// Town of its rows.
    pub town: String,
}

/// The stream seed of one work unit: the table, the planner (or pair) and a kind tag.
fn unit_seed(table: usize, kind: u64, a: usize, b: usize) -> u64 {
    mix(mix(SEED ^ mix(table as u64)) ^ mix(kind << 56 ^ (a as u64) << 28 ^ b as u64))
}

/// The statistics of `rows` for `tables`, per planner of `policies` that has rows there (in
/// that order; `label` names them), with `resamples` bootstrap resamples per interval.
pub fn compute(
    rows: &[EpisodeRow],
    tables: &[TableInput],
    policies: &[String],
    label: &dyn Fn(&str) -> String,
    resamples: usize,
) -> Stats {
    let tables = tables
        .iter()
        .enumerate()
        .map(|(ti, t)| {
            let strata: Vec<(&String, Strata)> = policies
                .iter()
                .map(|p| (p, strata_of(rows, p, &t.town)))
                .filter(|(_, s)| !s.is_empty())
                .collect();
            let planners: Vec<PlannerStats> = strata
                .par_iter()
                .enumerate()
                .map(|(i, (p, s))| (p, s, bootstrap_iqm(s, resamples, unit_seed(ti, 1, i, 0))))
                .collect::<Vec<_>>()
                .into_iter()
                .map(|(p, s, iqm)| PlannerStats {
                    policy: p.to_string(),
                    label: label(p),
                    routes: s.len(),
                    episodes: s.iter().map(|(_, v)| v.len()).sum(),
                    iqm,
                })
                .collect();
            let pairs: Vec<(usize, usize)> = (0..strata.len())
                .flat_map(|i| (i + 1..strata.len()).map(move |j| (i, j)))
                .collect();
            let both: Vec<(Estimate, Estimate)> = pairs
                .par_iter()
                .map(|&(i, j)| {
                    bootstrap_improvement(
                        &strata[i].1,
                        &strata[j].1,
                        resamples,
                        unit_seed(ti, 2, i, j),
                    )
                })
                .collect();
            let find = |i: usize, j: usize| -> Estimate {
                let k = pairs
                    .iter()
                    .position(|&q| q == (i.min(j), i.max(j)))
                    .expect("every pair computed");
                if i < j {
                    both[k].0
                } else {
                    both[k].1
                }
            };
            let mut improvement = Vec::new();
            for i in 0..strata.len() {
                for j in (0..strata.len()).filter(|&j| j != i) {
                    improvement.push(Improvement {
                        x: strata[i].0.clone(),
                        y: strata[j].0.clone(),
                        p: find(i, j),
                    });
                }
            }
            let orderings = pairs
                .iter()
                .map(|&(i, j)| {
                    let p = find(i, j);
                    let (x, y, p) = if p.point >= 0.5 {
                        (i, j, p)
                    } else {
                        (j, i, find(j, i))
                    };
                    Ordering {
                        x: strata[x].0.clone(),
                        y: strata[y].0.clone(),
                        p,
                        verdict: if p.point >= HOLDS_AT {
                            Verdict::Holds
                        } else if p.lo > 0.5 {
                            Verdict::Leans
                        } else {
                            Verdict::WithinNoise
                        },
                    }
                })
                .collect();
            TableStats {
                table: t.title.clone(),
                town: t.town.clone(),
                planners,
                improvement,
                orderings,
            }
        })
        .collect();
    Stats {
        method: Method {
            score: "driving score of each episode (%)".into(),
            strata: "each evaluation route is a stratum; its runs are the seeds (training seed k \
                     with evaluation seed k), resampled with replacement within it"
                .into(),
            resamples,
            confidence: CONFIDENCE,
            interval: "percentile (linear interpolation)".into(),
            seed: SEED,
            holds_at: HOLDS_AT,
            reference: "Agarwal et al., Deep Reinforcement Learning at the Edge of the \
                        Statistical Precipice, NeurIPS 2021 (rliable)"
                .into(),
        },
        tables,
    }
}

/// `n` with a comma every three digits.
fn thousands(n: usize) -> String {
    let d = n.to_string();
    let mut s = String::new();
    for (i, c) in d.chars().enumerate() {
        if i > 0 && (d.len() - i) % 3 == 0 {
            s.push(',');
        }
        s.push(c);
    }
    s
}

fn ci(e: &Estimate, digits: usize) -> String {
    format!("{:.d$} [{:.d$}, {:.d$}]", e.point, e.lo, e.hi, d = digits)
}

/// The statistics as markdown: the IQM table, one P(row > column) matrix per table and the
/// rank-stability lines.
pub fn markdown(stats: &Stats, chart: Option<&str>) -> String {
    let m = &stats.method;
    let mut s = String::from("## Statistics: IQM and probability of improvement\n\n");
    s += &format!(
        "Interquartile mean (IQM) of the per-episode driving score over routes × seeds, with a \
         {:.0} % stratified-bootstrap confidence interval ({} resamples; each route a stratum, \
         its seeds resampled with replacement; seeded, so the intervals are the same on every \
         run), and the probability of improvement P(X > Y) (per route, the chance that a seed \
         of X beats a seed of Y, ties ½, averaged over routes), after Agarwal et al., NeurIPS \
         2021 (rliable).{}\n\n",
        m.confidence * 100.0,
        thousands(m.resamples),
        chart
            .map(|c| format!(" Intervals per planner: `{c}`; all numbers: `stats.json`."))
            .unwrap_or_default()
    );
    // IQM table: one row per planner, one column per table.
    let mut planners: Vec<(String, String)> = Vec::new();
    for t in &stats.tables {
        for p in &t.planners {
            if !planners.iter().any(|q| q.0 == p.policy) {
                planners.push((p.policy.clone(), p.label.clone()));
            }
        }
    }
    s += "| Planner |";
    for t in &stats.tables {
        s += &format!(" {} IQM [95 % CI] |", t.table);
    }
    s += "\n|---|";
    s += &"---|".repeat(stats.tables.len());
    s.push('\n');
    for (id, label) in &planners {
        s += &format!("| {label} |");
        for t in &stats.tables {
            let cell = t
                .planners
                .iter()
                .find(|p| &p.policy == id)
                .map(|p| ci(&p.iqm, 1))
                .unwrap_or_else(|| "—".into());
            s += &format!(" {cell} |");
        }
        s.push('\n');
    }
    for t in &stats.tables {
        let label = |id: &str| {
            t.planners
                .iter()
                .find(|p| p.policy == id)
                .map(|p| p.label.clone())
                .unwrap_or_else(|| id.to_string())
        };
        s += &format!("\n**{}, P(row > column)** [95 % CI]:\n\n| |", t.table);
        for p in &t.planners {
            s += &format!(" {} |", p.label);
        }
        s += "\n|---|";
        s += &"---|".repeat(t.planners.len());
        s.push('\n');
        for x in &t.planners {
            s += &format!("| {} |", x.label);
            for y in &t.planners {
                let cell = t
                    .improvement
                    .iter()
                    .find(|i| i.x == x.policy && i.y == y.policy)
                    .map(|i| ci(&i.p, 2))
                    .unwrap_or_else(|| "—".into());
                s += &format!(" {cell} |");
            }
            s.push('\n');
        }
        let line = |v: Verdict, sep: &str| -> String {
            let items: Vec<String> = t
                .orderings
                .iter()
                .filter(|o| o.verdict == v)
                .map(|o| format!("{} {sep} {} ({})", label(&o.x), label(&o.y), ci(&o.p, 2)))
                .collect();
            if items.is_empty() {
                "none".into()
            } else {
                items.join(", ")
            }
        };
        s += &format!(
            "\n**Rank stability, {}.** Orderings that hold (P(X > Y) ≥ {:.2}): {}. Leaning but \
             not holding (P < {:.2}, interval above 0.5): {}. Within noise (P < {:.2}, \
             interval reaching 0.5): {}.\n",
            t.table,
            m.holds_at,
            line(Verdict::Holds, ">"),
            m.holds_at,
            line(Verdict::Leans, "≳"),
            m.holds_at,
            line(Verdict::WithinNoise, "≈")
        );
    }
    s
}
