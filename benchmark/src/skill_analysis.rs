//! The skill analysis of a leaderboard run (the paper's Fig. 4 and §V-D): do HsO-VP's
//! discrete options separate skills where OPAL's continuous latents do not?
//!
//! One fixed sample of windows is embedded by both skill models of training seed 0 (the
//! shared stages their rows trained, `agent_opal::skill_embedding` and
//! `agent_hsovp::skill_embedding`), and the run writes into `results/<preset>/`:
//!
//! - `skills.png`: t-SNE maps of the latents (the paper's Fig. 4 (a), (b)): OPAL's z and
//!   HsO-VP's z coloured by the action clusters of the windows (the same labels for both
//!   models, so the two maps compare), and HsO-VP's z coloured by its option y; below them a
//!   panel per option with the ego paths of its windows (Fig. 4 (c)) and its share of them.
//! - `skills.json`: silhouette scores of each model's z under the action clusters, under
//!   k-means of its own z (as many clusters as options) and, for HsO-VP, under its options;
//!   the mutual information between the options and the action clusters; the KL of the
//!   posterior to the prior per latent dimension (posterior collapse shows as KL ≈ 0) and, for
//!   HsO-VP, of q(y|τ) to p(y|s₀); the options' shares.
//!
//! Choices, each fixed so that runs compare:
//!
//! - **The windows**: [`SAMPLE_WINDOWS`] windows of the traffic-free `skills` role (what both
//!   models learned from), a seeded uniform sample without replacement, unfiltered (HsO-VP's
//!   filter is part of its method, so it does not choose the windows it is judged on).
//! - **The action clusters**: k-means of the windows' c-step label actions into as many
//!   clusters as HsO-VP has options, seeded, with the same code as HsO-VP's filter
//!   (`agent_core::filter::kmeans`): the "kind of manoeuvre" a window is, independent of both
//!   models.
//! - **t-SNE**: bhtsne's exact t-SNE on squared Euclidean distances (perplexity 30 or less for
//!   small samples, 1000 epochs, its defaults otherwise), started from one seeded embedding
//!   shared by all maps and run on one thread: bhtsne's parallel sums follow rayon's work
//!   stealing, so only a one-thread run gives the same map on every run.
//! - **Paths**: the ego positions of a window's c + 1 states in the frame of its first state
//!   (forward up, left to the left), from the recorded poses of the data.

use std::path::Path;

use agent_core::rng::{agent_rng, derive_seed};
use agent_core::skills::silhouette;
use agent_core::{BatchSource, SkillEmbedding, StageStore};
use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use serde::Serialize;

use crate::charts::{scatter_and_paths_png, PathPanel, ScatterPanel};
use crate::datasource::DatasetSource;

/// Windows in the analysis sample (fewer when the skill data have fewer).
pub const SAMPLE_WINDOWS: usize = 1000;

/// The training seed whose skill models are analysed.
pub const SEED: u64 = 0;

/// Seed of the sample, the action clusters and the t-SNE start.
const ANALYSIS_SEED: u64 = 2024;

/// Paths drawn per option panel at most.
const PATHS_PER_OPTION: usize = 60;

/// Lloyd iterations of the k-means partitions.
const KMEANS_ITERATIONS: usize = 100;

/// What one model's latents show.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelReport {
    /// d_z.
    pub latent_dim: usize,
    /// Per latent dimension, the mean KL(q ‖ p) [nats]; ≈ 0 is a collapsed dimension.
    pub kl_per_dim: Vec<f64>,
    /// Dimensions with a KL below 0.01 nats.
    pub collapsed_dims: usize,
    /// Silhouette of z under the action clusters (null: fewer than two clusters).
    pub silhouette_action_clusters: Option<f64>,
    /// Silhouette of z under k-means of z itself into as many clusters as HsO-VP's options.
    pub silhouette_own_kmeans: Option<f64>,
    /// The t-SNE map's final KL divergence.
    pub tsne_kl: Option<f64>,
}

/// What HsO-VP's options show beyond its latents.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OptionReport {
    /// Options of the model (K).
    pub options: usize,
    /// Options that label at least one window of the sample.
    pub options_used: usize,
    /// Each option's share of the windows.
    pub shares: Vec<f64>,
    /// Silhouette of z under the options (null: fewer than two used).
    pub silhouette_options: Option<f64>,
    /// Mean KL(q(y|τ) ‖ p(y|s₀)) [nats].
    pub kl_options: f64,
    /// Mutual information between the options and the action clusters [nats].
    pub mutual_information_action_clusters: f64,
    /// The same, normalised by √(H(options)·H(clusters)) (0 when either entropy is 0).
    pub normalised_mutual_information: f64,
}

/// `skills.json`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    /// Windows analysed.
    pub windows: usize,
    /// Their length c.
    pub skill_len: usize,
    /// Windows each action cluster holds.
    pub action_cluster_sizes: Vec<usize>,
    /// OPAL's latents.
    pub opal: ModelReport,
    /// HsO-VP's latents.
    pub hsovp: ModelReport,
    /// HsO-VP's options.
    pub hsovp_options: OptionReport,
}

/// The skill analysis' inputs: the skills role as training data (features or rasters) and as
/// recorded episodes (for the paths), the stage store the rows trained their skill models
/// in, and each model's agent table.
pub struct Inputs<'a> {
    /// The skills role as the models read it.
    pub skills: &'a dyn BatchSource,
    /// The same episodes, for their poses.
    pub episodes: &'a DatasetSource,
    /// The shared stages.
    pub stages: &'a dyn StageStore,
    /// OPAL's agent table.
    pub opal: toml::Table,
    /// HsO-VP's agent table.
    pub hsovp: toml::Table,
}

/// Whether a run of `agents` has both skill models to compare.
pub fn wanted(agents: &[&str]) -> bool {
    agents.contains(&"opal") && agents.iter().any(|a| a.starts_with("hsovp"))
}

/// The first registered HsO-VP row among `agents` (whose table holds the skill model's).
pub fn hsovp_row<'a>(agents: &[&'a str]) -> Option<&'a str> {
    agents.iter().copied().find(|a| a.starts_with("hsovp"))
}

/// Runs the analysis; returns `skills.json` and `skills.png`.
pub fn analyse(inputs: &Inputs<'_>) -> Result<(Report, Vec<u8>)> {
    let c = agent_core::skills::SKILL_LEN;
    let n_all = inputs.skills.num_windows(c);
    anyhow::ensure!(
        n_all >= 20,
        "the skill data have {n_all} windows of {c} steps: too few to analyse (20 at least)"
    );
    let mut rng = agent_rng(ANALYSIS_SEED);
    let mut all: Vec<usize> = (0..n_all).collect();
    all.shuffle(&mut rng);
    let mut sample: Vec<usize> = all.into_iter().take(SAMPLE_WINDOWS).collect();
    sample.sort_unstable();
    let n = sample.len();

    let opal =
        agent_opal::skill_embedding(&inputs.opal, inputs.skills, inputs.stages, SEED, &sample)
            .context("OPAL's skill model")?;
    let hsovp =
        agent_hsovp::skill_embedding(&inputs.hsovp, inputs.skills, inputs.stages, SEED, &sample)
            .context("HsO-VP's skill model")?;
    let options = hsovp
        .options
        .clone()
        .context("HsO-VP's embedding has no options")?;
    let k = skill_options(&inputs.hsovp)?;
    anyhow::ensure!(
        options.iter().all(|&o| (o as usize) < k),
        "an option index beyond the model's {k} options"
    );

    let actions = inputs.skills.window_actions(&sample, c);
    let clusters = agent_core::filter::kmeans(
        &actions,
        actions.len() / n,
        k.min(n),
        KMEANS_ITERATIONS,
        &mut agent_rng(derive_seed(ANALYSIS_SEED, 1)),
    );
    let cluster_labels = clusters.labels.clone();
    let options: Vec<usize> = options.iter().map(|&o| o as usize).collect();

    let mut init_rng = agent_rng(derive_seed(ANALYSIS_SEED, 2));
    let init: Vec<f32> = (0..2 * n)
        .map(|_| 1e-4 * agent_core::rng::standard_normal(&mut init_rng))
        .collect();
    let (opal_map, opal_kl) = tsne(&opal, &init)?;
    let (hsovp_map, hsovp_kl) = tsne(&hsovp, &init)?;

    let own_kmeans = |e: &SkillEmbedding, salt: u64| -> Option<f64> {
        let km = agent_core::filter::kmeans(
            &e.z,
            e.dim,
            k.min(n),
            KMEANS_ITERATIONS,
            &mut agent_rng(derive_seed(ANALYSIS_SEED, salt)),
        );
        silhouette_of(e, &km.labels)
    };
    let model = |e: &SkillEmbedding, tsne_kl: f64, salt: u64| ModelReport {
        latent_dim: e.dim,
        collapsed_dims: e.kl_per_dim.iter().filter(|&&v| v < 0.01).count(),
        kl_per_dim: e.kl_per_dim.clone(),
        silhouette_action_clusters: silhouette_of(e, &cluster_labels),
        silhouette_own_kmeans: own_kmeans(e, salt),
        tsne_kl: tsne_kl.is_finite().then_some(tsne_kl),
    };
    let shares: Vec<f64> = (0..k)
        .map(|o| options.iter().filter(|&&y| y == o).count() as f64 / n as f64)
        .collect();
    let (mi, nmi) = mutual_information(&options, &cluster_labels);
    let report = Report {
        windows: n,
        skill_len: c,
        action_cluster_sizes: clusters.sizes(),
        opal: model(&opal, opal_kl, 3),
        hsovp: model(&hsovp, hsovp_kl, 4),
        hsovp_options: OptionReport {
            options: k,
            options_used: shares.iter().filter(|&&s| s > 0.0).count(),
            shares: shares.clone(),
            silhouette_options: silhouette_of(&hsovp, &options),
            kl_options: hsovp.kl_options.unwrap_or(f64::NAN),
            mutual_information_action_clusters: mi,
            normalised_mutual_information: nmi,
        },
    };

    let paths: Vec<Vec<(f64, f64)>> = sample
        .iter()
        .map(|&j| ego_path(inputs.episodes, j, c))
        .collect();
    let png = figure(
        &report,
        [&opal_map, &hsovp_map],
        &cluster_labels,
        &options,
        &paths,
    )?;
    Ok((report, png))
}

/// The options of the skill model in an HsO-VP agent table.
fn skill_options(table: &toml::Table) -> Result<usize> {
    let cfg: agent_hsovp::HsoVpConfig = agent_core::config_from_toml(table)?;
    Ok(cfg.skill.options)
}

/// The silhouette of `e`'s latents under `labels` (relabelled 0..m in order of first use),
/// `None` with fewer than two distinct labels.
fn silhouette_of(e: &SkillEmbedding, labels: &[usize]) -> Option<f64> {
    let mut seen: Vec<usize> = Vec::new();
    let dense: Vec<usize> = labels
        .iter()
        .map(|l| match seen.iter().position(|s| s == l) {
            Some(i) => i,
            None => {
                seen.push(*l);
                seen.len() - 1
            }
        })
        .collect();
    (seen.len() >= 2).then(|| silhouette(&e.rows(), &dense))
}

/// Mutual information I(a; b) [nats] of two labellings and its normalisation by
/// √(H(a)·H(b)).
pub fn mutual_information(a: &[usize], b: &[usize]) -> (f64, f64) {
    assert_eq!(a.len(), b.len(), "one label of each kind per window");
    let n = a.len() as f64;
    if a.is_empty() {
        return (0.0, 0.0);
    }
    let ka = a.iter().max().map_or(0, |m| m + 1);
    let kb = b.iter().max().map_or(0, |m| m + 1);
    let mut joint = vec![0.0; ka * kb];
    for (&x, &y) in a.iter().zip(b) {
        joint[x * kb + y] += 1.0;
    }
    let pa: Vec<f64> = (0..ka)
        .map(|x| (0..kb).map(|y| joint[x * kb + y]).sum::<f64>() / n)
        .collect();
    let pb: Vec<f64> = (0..kb)
        .map(|y| (0..ka).map(|x| joint[x * kb + y]).sum::<f64>() / n)
        .collect();
    let mut mi = 0.0;
    for x in 0..ka {
        for y in 0..kb {
            let p = joint[x * kb + y] / n;
            if p > 0.0 {
                mi += p * (p / (pa[x] * pb[y])).ln();
            }
        }
    }
    let entropy = |p: &[f64]| -> f64 { p.iter().filter(|&&v| v > 0.0).map(|&v| -v * v.ln()).sum() };
    let (ha, hb) = (entropy(&pa), entropy(&pb));
    let nmi = if ha > 0.0 && hb > 0.0 {
        mi / (ha * hb).sqrt()
    } else {
        0.0
    };
    (mi.max(0.0), nmi.clamp(0.0, 1.0))
}

/// The t-SNE map of `e`'s latents from the start `init` (see the module docs), and its
/// final KL divergence.
fn tsne(e: &SkillEmbedding, init: &[f32]) -> Result<(Vec<(f64, f64)>, f64)> {
    let rows = e.rows();
    let samples: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
    let n = samples.len();
    // bhtsne requires n − 1 ≥ 3·perplexity.
    let perplexity = (30.0f32).min(((n - 1) as f32 / 3.0 - 1.0).max(1.0));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .context("building the t-SNE thread")?;
    let (flat, kl) = pool.install(|| {
        let mut t = bhtsne::tSNE::<f32, &[f32], 2>::new(&samples);
        t.perplexity(perplexity)
            .epochs(1000)
            .initial_embedding(init.to_vec())
            .exact(|a, b| a.iter().zip(b.iter()).map(|(x, y)| (x - y) * (x - y)).sum());
        (t.embedding(), t.kl_divergence())
    });
    let map = flat.chunks(2).map(|p| (p[0] as f64, p[1] as f64)).collect();
    Ok((map, kl.map_or(f64::NAN, f64::from)))
}

/// The ego path of window `j` of `c` steps: positions of its c + 1 states in the frame of
/// the first, as (left-negative horizontal, forward) metres.
fn ego_path(episodes: &DatasetSource, j: usize, c: usize) -> Vec<(f64, f64)> {
    let (e, t) = episodes.window_at(j, c);
    let states = &episodes.episode(e).states;
    let origin = states[t].ego;
    let (sin, cos) = origin.yaw.sin_cos();
    states[t..=(t + c).min(states.len() - 1)]
        .iter()
        .map(|s| {
            let d = s.ego.pos - origin.pos;
            let forward = d.x * cos + d.y * sin;
            let left = -d.x * sin + d.y * cos;
            (-left as f64, forward as f64)
        })
        .collect()
}

/// At most `k` of `items`, evenly spaced (neighbouring windows of one episode are near
/// copies of each other, so the first k would show one manoeuvre).
fn spread<T>(items: Vec<T>, k: usize) -> Vec<T> {
    let n = items.len();
    if n <= k {
        return items;
    }
    items
        .into_iter()
        .enumerate()
        .filter(|(i, _)| (i * k) % n < k)
        .map(|(_, t)| t)
        .collect()
}

/// `skills.png`: the three maps and the option panels.
fn figure(
    report: &Report,
    [opal_map, hsovp_map]: [&[(f64, f64)]; 2],
    clusters: &[usize],
    options: &[usize],
    paths: &[Vec<(f64, f64)>],
) -> Result<Vec<u8>> {
    let coloured = |map: &[(f64, f64)], labels: &[usize]| -> Vec<(f64, f64, usize)> {
        map.iter()
            .zip(labels)
            .map(|(&(x, y), &l)| (x, y, l))
            .collect()
    };
    let sil = |s: Option<f64>| s.map_or("n/a".to_string(), |v| format!("{v:.2}"));
    let scatters = [
        ScatterPanel {
            title: format!(
                "OPAL z, by action cluster (silhouette {})",
                sil(report.opal.silhouette_action_clusters)
            ),
            points: coloured(opal_map, clusters),
        },
        ScatterPanel {
            title: format!(
                "HsO-VP z, by action cluster (silhouette {})",
                sil(report.hsovp.silhouette_action_clusters)
            ),
            points: coloured(hsovp_map, clusters),
        },
        ScatterPanel {
            title: format!(
                "HsO-VP z, by option y (silhouette {})",
                sil(report.hsovp_options.silhouette_options)
            ),
            points: coloured(hsovp_map, options),
        },
    ];
    let k = report.hsovp_options.options;
    let panels: Vec<PathPanel> = (0..k)
        .map(|o| PathPanel {
            title: format!(
                "option {o}: {:.1} % of windows",
                100.0 * report.hsovp_options.shares.get(o).copied().unwrap_or(0.0)
            ),
            paths: spread(
                options
                    .iter()
                    .zip(paths)
                    .filter(|(&y, _)| y == o)
                    .map(|(_, p)| p.clone())
                    .collect(),
                PATHS_PER_OPTION,
            ),
            class: o,
        })
        .collect();
    let reach = paths
        .iter()
        .flatten()
        .fold(1.0f64, |m, &(x, y)| m.max(x.abs()).max(y.abs()));
    let side = (reach * 1.1).ceil();
    scatter_and_paths_png(
        &format!(
            "Skills of training seed {SEED}: t-SNE of {} traffic-free windows of {} steps (top); each HsO-VP option's ego paths (bottom)",
            report.windows, report.skill_len
        ),
        &scatters,
        &panels,
        ((-side / 2.0, side / 2.0), (-0.05 * side, side)),
        ("right [m]", "forward [m]"),
        (1500, 900),
    )
}

/// Writes `skills.json` and `skills.png` into `out`.
pub fn write(out: &Path, report: &Report, png: &[u8]) -> Result<()> {
    crate::cache::write_atomic(
        &out.join("skills.json"),
        (serde_json::to_string_pretty(report)? + "\n").as_bytes(),
    )?;
    crate::cache::write_atomic(&out.join("skills.png"), png)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_keeps_k_evenly_spaced_items() {
        assert_eq!(spread((0..10).collect(), 5), vec![0, 2, 4, 6, 8]);
        assert_eq!(spread((0..3).collect(), 5), vec![0, 1, 2]);
        assert_eq!(spread((0..100).collect::<Vec<_>>(), 60).len(), 60);
    }

    #[test]
    fn mutual_information_of_equal_and_independent_labellings() {
        let a = [0, 0, 1, 1, 2, 2];
        let (mi, nmi) = mutual_information(&a, &a);
        assert!((mi - 3f64.ln()).abs() < 1e-12, "{mi}");
        assert!((nmi - 1.0).abs() < 1e-12);
        // Every pair once: knowing one says nothing of the other.
        let (mi, nmi) = mutual_information(&[0, 0, 1, 1], &[0, 1, 0, 1]);
        assert!(mi.abs() < 1e-12 && nmi.abs() < 1e-12, "{mi} {nmi}");
        // A constant labelling carries no information.
        assert_eq!(mutual_information(&[0, 0, 0], &[0, 1, 2]).1, 0.0);
    }
}
