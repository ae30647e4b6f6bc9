//! The held-out validation split: which episodes of each data town no update ever reads.
//!
//! **Why by episode and by seed.** Consecutive steps of one episode are nearly the same
//! state, so a split by transition would leak every held-out state's neighbours into the
//! training batches; whole episodes are held out instead. Which ones is a function of the
//! episode seeds alone (the `round(share · n)` episodes whose mixed seed is smallest), so the
//! split is fixed by the preset, the same on every machine and for every agent, independent of
//! the order episodes were collected in, and each town (and each role: training, skills,
//! transfer) is split the same way. A town of two or more episodes keeps at least one of each
//! side when the share is above zero; a town of one episode holds none out.

use sim::dataset::Dataset;

/// Per episode of `dataset`, whether it is held out at `share` (see the module docs).
pub fn held_out(dataset: &Dataset, share: f64) -> Vec<bool> {
    let n = dataset.episodes.len();
    let count = held_out_count(n, share);
    let mut order: Vec<(u64, usize)> = dataset
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (sim::rng::mix(e.meta.seed ^ SPLIT_SALT), i))
        .collect();
    order.sort_unstable();
    let mut out = vec![false; n];
    for &(_, i) in &order[..count] {
        out[i] = true;
    }
    out
}

/// How many of `n` episodes are held out at `share`: round(share · n), at least one and at
/// most n − 1 when share > 0 and n ≥ 2, none otherwise.
pub fn held_out_count(n: usize, share: f64) -> usize {
    if share <= 0.0 || n < 2 {
        return 0;
    }
    ((share * n as f64).round() as usize).clamp(1, n - 1)
}

/// The episodes of `dataset` whose flag in `held` equals `side`, in order (the training part
/// with `false`, the held-out part with `true`).
pub fn part(dataset: &Dataset, held: &[bool], side: bool) -> Dataset {
    Dataset {
        config: dataset.config.clone(),
        episodes: dataset
            .episodes
            .iter()
            .zip(held)
            .filter(|(_, &h)| h == side)
            .map(|(e, _)| e.clone())
            .collect(),
    }
}

/// Mixed into the seeds before ranking them, so the split is not the order of the seeds'
/// own hash used elsewhere.
const SPLIT_SALT: u64 = 0x5ec0_0e5d_1a7a_0001;
