//! Skill-data filtering: k-means finds known blobs and is a function of its seed, the quotas
//! fill water-style, and the selection keeps the asked share, balanced, every kept pair at
//! least its cluster's threshold apart.

use agent_core::filter::{kmeans, quotas, select};
use agent_core::rng::{agent_rng, standard_normal};

/// Three blobs in 4-d of 40, 80 and 160 points, σ = 0.1, centres 3 apart.
fn blobs() -> (Vec<f32>, Vec<usize>) {
    let mut rng = agent_rng(9);
    let (mut pts, mut ids) = (Vec::new(), Vec::new());
    for (b, &n) in [40usize, 80, 160].iter().enumerate() {
        for _ in 0..n {
            for d in 0..4 {
                let centre = if d == b { 3.0 } else { 0.0 };
                pts.push(centre + 0.1 * standard_normal(&mut rng));
            }
            ids.push(b);
        }
    }
    (pts, ids)
}

#[test]
fn kmeans_finds_the_blobs_and_follows_its_seed() {
    let (pts, ids) = blobs();
    let c = kmeans(&pts, 4, 3, 50, &mut agent_rng(1));
    // One cluster per blob: points of a blob share a label, blobs differ.
    for b in 0..3 {
        let labels: Vec<usize> = (0..ids.len())
            .filter(|&i| ids[i] == b)
            .map(|i| c.labels[i])
            .collect();
        assert!(labels.iter().all(|&l| l == labels[0]), "blob {b} split");
    }
    let mut sizes = c.sizes();
    sizes.sort_unstable();
    assert_eq!(sizes, vec![40, 80, 160]);
    assert_eq!(
        c,
        kmeans(&pts, 4, 3, 50, &mut agent_rng(1)),
        "same seed, other clusters"
    );
}

#[test]
fn quotas_fill_like_water() {
    assert_eq!(quotas(&[10, 100, 100], 90), vec![10, 40, 40]);
    assert_eq!(quotas(&[5, 5], 100), vec![5, 5]);
    assert_eq!(quotas(&[30, 30, 30], 45), vec![15, 15, 15]);
    assert_eq!(quotas(&[0, 50], 20), vec![0, 20]);
}

#[test]
fn selection_keeps_half_balanced_and_mutually_distant() {
    let (pts, _) = blobs();
    let c = kmeans(&pts, 4, 3, 50, &mut agent_rng(1));
    let s = select(&pts, &c, 0.5);
    assert_eq!(s.kept.len(), 140, "half of 280");
    let mut after = s.sizes_after.clone();
    after.sort_unstable();
    // 140 over clusters of 40, 80, 160: 40 kept whole, 50 and 50 from the others.
    assert_eq!(after, vec![40, 50, 50]);
    for k in 0..3 {
        let kept: Vec<usize> = s
            .kept
            .iter()
            .copied()
            .filter(|&i| c.labels[i] == k)
            .collect();
        let mut min = f32::INFINITY;
        for (a, &i) in kept.iter().enumerate() {
            for &j in &kept[a + 1..] {
                let d: f32 = (0..4)
                    .map(|d| (pts[i * 4 + d] - pts[j * 4 + d]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                min = min.min(d);
            }
        }
        assert!(
            min + 1e-6 >= s.thresholds[k],
            "cluster {k}: pair {min} closer than {}",
            s.thresholds[k]
        );
    }
}
