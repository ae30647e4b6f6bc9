//! HsO-VP's two-branch skill model on the synthetic skill task (four known primitives): its
//! options separate the primitives on held-out windows, the continuous heads are selected by
//! the option (decoding with another option's head is worse), the decoder reads z (a shuffled
//! z reconstructs worse), and both KLs stay non-negative while the loss falls. Each check
//! fails with the branch it tests wired wrong. On held-out windows the action error is the
//! decoder's squared error with the relabelling latent, and scoring them changes no bit.
//! Run: `cargo test --release -p agent-hsovp`.

use agent_core::candle_core::{Device, Tensor};
use agent_core::testing::skill_task;
use agent_core::validation::ValidationSet;
use agent_core::{agent_rng, fit_windows, BatchSource, WindowLearner};
use agent_hsovp::{SkillConfig, SkillLearner};

/// Small networks, and the settings under which the options carry the primitives on this
/// task (temperature 1, β_z = 1; at the paper's τ = 0.1, β_z = 0.01 they collapse to two,
/// see the model's docs).
fn small() -> SkillConfig {
    SkillConfig {
        options: 6,
        latent_dim: 4,
        gru_hidden: 32,
        hidden: vec![32, 32],
        lr: 1e-3,
        steps: STEPS,
        temperature: 1.0,
        temperature_start: 1.0,
        beta_z: 1.0,
        ..Default::default()
    }
}

/// Updates of the trained model.
const STEPS: usize = 2000;

fn mse(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64
}

/// Purity of options `y` against `labels`: per option its most common label's share,
/// weighted by the option's size.
fn purity(y: &[u32], labels: &[usize]) -> f64 {
    let mut total = 0;
    for o in 0..=*y.iter().max().unwrap() {
        let mut counts = [0usize; 8];
        for (yy, l) in y.iter().zip(labels) {
            if *yy == o {
                counts[*l] += 1;
            }
        }
        total += counts.iter().max().unwrap();
    }
    total as f64 / y.len() as f64
}

#[test]
fn options_separate_primitives_and_every_branch_is_used() {
    let task = skill_task(16, 10);
    let (train, _) = task.dataset(1, 40, 8);
    let (test, labels) = task.dataset(2, 12, 8);
    let (idx, lab) = task.aligned_windows(&labels);
    let b = test.windows(&idx, 10);
    let cfg = small();
    let untrained = SkillLearner::new(&cfg, &train, 3).unwrap();
    let (y0, _) = untrained.relabel(&b).unwrap();
    let mut learner = SkillLearner::new(&cfg, &train, 3).unwrap();
    let (_, history) = fit_windows(
        &mut learner,
        &train,
        None,
        &mut agent_rng(4),
        STEPS,
        64,
        10,
        250,
        "skills",
        &mut |_| {},
    )
    .unwrap();
    for (step, m) in &history {
        assert!(
            m["skill_kl_y"] >= -1e-6 && m["skill_kl_z"] >= -1e-6,
            "step {step}: {m:?}"
        );
    }
    let first = history.first().unwrap().1["skill_nll"];
    let last = history.last().unwrap().1["skill_nll"];
    assert!(last < first - 1.0, "the NLL did not fall: {first} → {last}");

    let (y, z) = learner.relabel(&b).unwrap();
    let (p0, p) = (purity(&y0, &lab), purity(&y, &lab));
    let mut table = vec![[0usize; 4]; 6];
    for (yy, l) in y.iter().zip(&lab) {
        table[*yy as usize][*l] += 1;
    }
    // The decoder with the right skill, a shuffled one, and the skill of another option.
    let (f, a) = learner.window_inputs(&b).unwrap();
    let dec = learner.nets().decoder();
    let right = mse(&dec.decode(&f, &z).unwrap().0, &a);
    let n = z.dim(0).unwrap();
    let order: Vec<u32> = (0..n as u32).map(|i| (i + 7) % n as u32).collect();
    let shuffled = z
        .index_select(&Tensor::from_vec(order, n, &Device::Cpu).unwrap(), 0)
        .unwrap();
    let wrong_z = mse(&dec.decode(&f, &shuffled).unwrap().0, &a);
    let q = learner.nets().posterior(&f, &a).unwrap();
    let (k, _) = learner.nets().shape();
    let other: Vec<f32> = y
        .iter()
        .flat_map(|&o| (0..k).map(move |j| if j == (o as usize + 1) % k { 1.0 } else { 0.0 }))
        .collect();
    let other = Tensor::from_vec(other, (n, k), &Device::Cpu).unwrap();
    let (mu_other, _) = learner.nets().gate(&q.heads, &other).unwrap();
    let wrong_head = mse(&dec.decode(&f, &mu_other).unwrap().0, &a);
    eprintln!(
        "options × primitives {table:?}; purity untrained {p0:.3} trained {p:.3}; mse right {right:.4}, shuffled z {wrong_z:.4}, other option's head {wrong_head:.4}; nll {first:.2} → {last:.2}"
    );
    assert!(
        p > 0.9,
        "options do not separate the primitives: purity {p}"
    );
    assert!(p0 < 0.9, "an untrained encoder separates too well: {p0}");
    assert!(right < 0.02, "held-out reconstruction {right}");
    assert!(
        wrong_z > 3.0 * right,
        "the decoder ignores z: {wrong_z} vs {right}"
    );
    assert!(
        wrong_head > 2.0 * right,
        "the continuous heads ignore the option: {wrong_head} vs {right}"
    );
}

/// The held-out metrics on the skill task: `skill_action_mse` equals the squared error,
/// computed here, of the decoder's mean action with the relabelling latent (y*, μ_{y*}) on
/// the validation set's windows (sampled and chunked: more windows than one chunk and than
/// the sample); the loss is NLL + β_y·KL_y + β_z·KL_z; scoring twice gives the same numbers
/// and changes no weight; and fitting with the validation set gives the weights fitting
/// without it gives.
#[test]
fn the_held_out_action_error_is_the_decoders_error_with_the_relabelled_skill() {
    let task = skill_task(8, 10);
    let (train, _) = task.dataset(1, 20, 6);
    let (test, _) = task.dataset(2, 12, 8);
    let cfg = SkillConfig {
        options: 3,
        latent_dim: 3,
        gru_hidden: 16,
        hidden: vec![16, 16],
        lr: 1e-3,
        steps: 60,
        temperature_start: 1.0,
        ..Default::default()
    };
    let set = ValidationSet::new(&test);
    let idx = set.window_indices(10);
    assert!(
        idx.len() < test.num_windows(10) && idx.len() > 256 / 10,
        "{}",
        idx.len()
    );
    let digest = |l: &SkillLearner| agent_core::weight_digest(l.weights()).unwrap();
    let mut fitted = Vec::new();
    for validation in [None, Some(&set)] {
        let mut learner = SkillLearner::new(&cfg, &train, 3).unwrap();
        let (_, history) = fit_windows(
            &mut learner,
            &train,
            validation,
            &mut agent_rng(4),
            60,
            32,
            10,
            20,
            "skills",
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(
            history
                .iter()
                .all(|(_, m)| m.contains_key("val_skill_loss")),
            validation.is_some(),
            "{history:?}"
        );
        fitted.push(learner);
    }
    assert_eq!(
        digest(&fitted[0]),
        digest(&fitted[1]),
        "validation changed the weights"
    );
    let learner = &fitted[1];
    let before = digest(learner);
    let m = learner.validate(&set).unwrap();
    assert_eq!(m, learner.validate(&set).unwrap(), "two scorings differ");
    assert_eq!(before, digest(learner), "scoring changed a weight");

    let b = test.windows(&idx, 10);
    let (_, z) = learner.relabel(&b).unwrap();
    let (f, _) = learner.window_inputs(&b).unwrap();
    let mu = learner.nets().decoder().decode(&f, &z).unwrap().0;
    let mu = mu.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(mu.len(), b.actions.len());
    let mse = mu
        .iter()
        .zip(&b.actions)
        .map(|(&p, &a)| ((p - a) as f64).powi(2))
        .sum::<f64>()
        / mu.len() as f64;
    eprintln!("held-out {m:?}; by hand: action mse {mse:.6}");
    let got = m["skill_action_mse"];
    assert!(
        (got - mse).abs() < 1e-4 * mse.max(1e-3),
        "{got} vs {mse} by hand"
    );
    let sum = m["skill_nll"] + cfg.beta_y * m["skill_kl_y"] + cfg.beta_z * m["skill_kl_z"];
    assert!(
        (m["skill_loss"] - sum).abs() < 1e-4 * sum.abs().max(1.0),
        "{m:?}"
    );
    assert!(
        m["skill_kl_y"] >= -1e-6 && m["skill_kl_z"] >= -1e-6,
        "{m:?}"
    );
}
