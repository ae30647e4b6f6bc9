//! Skill-data filtering (HsO-VP §IV-B): the c-step action vectors of the traffic-free windows
//! are clustered by k-means, and each cluster keeps a set of representative, mutually distant
//! windows, so that the clusters end balanced and about half of the windows are kept.
//!
//! - **k-means** ([`kmeans`]): k-means++ seeding and Lloyd iterations, written here rather
//!   than taken from `linfa-clustering`: its parallel initialisation draws from one generator
//!   per rayon thread (so its seeding depends on the thread count) and it brings its own `rand`
//!   generation; this one draws every random number from the caller's [`AgentRng`] and sums
//!   in a fixed order, so the same seed gives the same clusters on any thread count.
//! - **Selection** ([`select`]): the kept share is split over the clusters by water-filling (a
//!   cluster smaller than its equal share keeps all of its windows, the rest is shared among
//!   the others), and within a cluster the windows are picked by farthest-point sampling from
//!   the one nearest the centroid (the representative): each next pick is the window farthest
//!   from those kept. The distance of the last pick to the kept set is the cluster's
//!   threshold: every kept pair is at least that far apart, which is the paper's "threshold on
//!   pairwise distance" made to hit the quota.

use crate::rng::AgentRng;
use rand::Rng;

/// Squared Euclidean distance.
fn dist2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The result of [`kmeans`].
#[derive(Clone, Debug, PartialEq)]
pub struct Clusters {
    /// k centroids of width `dim`, row after row.
    pub centroids: Vec<f32>,
    /// The cluster of each point.
    pub labels: Vec<usize>,
    /// Width of a point.
    pub dim: usize,
    /// Lloyd iterations run.
    pub iterations: usize,
}

impl Clusters {
    /// The number of points in each cluster.
    pub fn sizes(&self) -> Vec<usize> {
        let k = self.centroids.len() / self.dim.max(1);
        let mut s = vec![0; k];
        for &l in &self.labels {
            s[l] += 1;
        }
        s
    }
}

/// k-means of `points` (n rows of `dim`): k-means++ seeding from `rng`, then Lloyd iterations
/// until no label changes or `max_iter`. An empty cluster takes the point farthest from its
/// centroid.
pub fn kmeans(
    points: &[f32],
    dim: usize,
    k: usize,
    max_iter: usize,
    rng: &mut AgentRng,
) -> Clusters {
    let n = points.len() / dim.max(1);
    assert!(k >= 1 && n >= k, "k-means: {n} points for {k} clusters");
    let row = |i: usize| &points[i * dim..(i + 1) * dim];
    // k-means++: the first centroid uniform, each next with probability ∝ D².
    let mut centroids: Vec<f32> = row(rng.random_range(0..n)).to_vec();
    let mut d2: Vec<f32> = (0..n).map(|i| dist2(row(i), &centroids[..dim])).collect();
    while centroids.len() < k * dim {
        let total: f64 = d2.iter().map(|&x| x as f64).sum();
        let next = if total <= 0.0 {
            rng.random_range(0..n)
        } else {
            let mut target = rng.random::<f64>() * total;
            let mut pick = n - 1;
            for (i, &x) in d2.iter().enumerate() {
                target -= x as f64;
                if target <= 0.0 {
                    pick = i;
                    break;
                }
            }
            pick
        };
        let c = row(next).to_vec();
        for (i, d) in d2.iter_mut().enumerate() {
            *d = d.min(dist2(row(i), &c));
        }
        centroids.extend(c);
    }
    let nearest = |centroids: &[f32], p: &[f32]| -> usize {
        (0..k)
            .min_by(|&a, &b| {
                dist2(p, &centroids[a * dim..(a + 1) * dim])
                    .total_cmp(&dist2(p, &centroids[b * dim..(b + 1) * dim]))
            })
            .expect("k ≥ 1")
    };
    let mut labels: Vec<usize> = (0..n).map(|i| nearest(&centroids, row(i))).collect();
    let mut iterations = 0;
    for _ in 0..max_iter {
        iterations += 1;
        let mut sums = vec![0f64; k * dim];
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for (s, &x) in sums[l * dim..(l + 1) * dim].iter_mut().zip(row(i)) {
                *s += x as f64;
            }
        }
        for c in 0..k {
            if counts[c] == 0 {
                // The point farthest from its own centroid starts the empty cluster.
                let far = (0..n)
                    .max_by(|&a, &b| {
                        let da = dist2(row(a), &centroids[labels[a] * dim..(labels[a] + 1) * dim]);
                        let db = dist2(row(b), &centroids[labels[b] * dim..(labels[b] + 1) * dim]);
                        da.total_cmp(&db)
                    })
                    .expect("n ≥ 1");
                centroids[c * dim..(c + 1) * dim].copy_from_slice(row(far));
            } else {
                for d in 0..dim {
                    centroids[c * dim + d] = (sums[c * dim + d] / counts[c] as f64) as f32;
                }
            }
        }
        let next: Vec<usize> = (0..n).map(|i| nearest(&centroids, row(i))).collect();
        let changed = next != labels;
        labels = next;
        if !changed {
            break;
        }
    }
    Clusters {
        centroids,
        labels,
        dim,
        iterations,
    }
}

/// What [`select`] kept.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Selection {
    /// The kept points, ascending.
    pub kept: Vec<usize>,
    /// Points per cluster before.
    pub sizes_before: Vec<usize>,
    /// Points per cluster kept.
    pub sizes_after: Vec<usize>,
    /// Per cluster, the smallest distance between two kept points (the threshold met; 0 for
    /// a cluster that kept fewer than two).
    pub thresholds: Vec<f32>,
}

/// The per-cluster quotas of `total` kept points: equal shares, a cluster smaller than its
/// share keeping all of it and the rest shared among the others (water-filling).
pub fn quotas(sizes: &[usize], total: usize) -> Vec<usize> {
    let mut q = vec![0; sizes.len()];
    let mut open: Vec<usize> = (0..sizes.len()).filter(|&c| sizes[c] > 0).collect();
    let mut left = total.min(sizes.iter().sum());
    while left > 0 && !open.is_empty() {
        let share = (left / open.len()).max(1);
        let mut next = Vec::new();
        for &c in &open {
            if left == 0 {
                break;
            }
            let take = share.min(sizes[c] - q[c]).min(left);
            q[c] += take;
            left -= take;
            if q[c] < sizes[c] {
                next.push(c);
            }
        }
        open = next;
    }
    q
}

/// Keeps about `keep_share` of the clustered `points` (see the module docs).
pub fn select(points: &[f32], clusters: &Clusters, keep_share: f64) -> Selection {
    let dim = clusters.dim;
    let row = |i: usize| &points[i * dim..(i + 1) * dim];
    let sizes = clusters.sizes();
    let total = (keep_share.clamp(0.0, 1.0) * clusters.labels.len() as f64).round() as usize;
    let quota = quotas(&sizes, total);
    let mut kept = Vec::new();
    let mut thresholds = Vec::new();
    for (c, &q) in quota.iter().enumerate() {
        let members: Vec<usize> = (0..clusters.labels.len())
            .filter(|&i| clusters.labels[i] == c)
            .collect();
        if q == 0 || members.is_empty() {
            thresholds.push(0.0);
            continue;
        }
        let centroid = &clusters.centroids[c * dim..(c + 1) * dim];
        let first = *members
            .iter()
            .min_by(|&&a, &&b| dist2(row(a), centroid).total_cmp(&dist2(row(b), centroid)))
            .expect("members");
        // Distance of every member to the kept set.
        let mut to_kept: Vec<f32> = members.iter().map(|&i| dist2(row(i), row(first))).collect();
        let mut picked = vec![first];
        let mut last = 0.0f32;
        while picked.len() < q {
            let (j, &d) = to_kept
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .expect("members");
            if d <= 0.0 && picked.len() >= members.len() {
                break;
            }
            let p = members[j];
            picked.push(p);
            last = d;
            for (t, &i) in to_kept.iter_mut().zip(&members) {
                *t = t.min(dist2(row(i), row(p)));
            }
        }
        thresholds.push(last.sqrt());
        kept.extend(picked);
    }
    kept.sort_unstable();
    let mut sizes_after = vec![0; sizes.len()];
    for &i in &kept {
        sizes_after[clusters.labels[i]] += 1;
    }
    Selection {
        kept,
        sizes_before: sizes,
        sizes_after,
        thresholds,
    }
}
