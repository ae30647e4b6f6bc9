//! Known-value tests of the distributions and losses (algorithms.md §2).

use agent_core::candle_core::{Device, Tensor, Var};
use agent_core::dist::*;
use agent_core::{agent_rng, rng};

fn t(v: &[f32]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}
fn t2(v: &[f32], cols: usize) -> Tensor {
    Tensor::from_vec(v.to_vec(), (v.len() / cols, cols), &Device::Cpu).unwrap()
}
fn scalar(x: &Tensor) -> f32 {
    x.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0]
}
fn close(a: f32, b: f32, tol: f32) {
    assert!((a - b).abs() <= tol, "{a} vs {b}");
}

#[test]
fn gaussian_log_prob_known_value() {
    // x = (0.5, −1), μ = 0, σ = (1, 2):
    // (−0.125 − 0 − 0.9189385) + (−0.125 − ln 2 − 0.9189385) = −2.7810242
    let lp = gaussian_log_prob(
        &t2(&[0.5, -1.0], 2),
        &t2(&[0.0, 0.0], 2),
        &t2(&[0.0, 2f32.ln()], 2),
    )
    .unwrap();
    assert_eq!(lp.dims(), &[1]);
    close(scalar(&lp), -2.781_024_2, 1e-5);
}

#[test]
fn tanh_gaussian_log_prob_known_value() {
    // u = 0.5, μ = 0, σ = 1: log N = −0.125 − 0.9189385; log(1 − tanh² 0.5) = −0.2402265
    // → log π(tanh 0.5) = −1.0439385 + 0.2402265 = −0.8037095
    let (mean, ls) = (t2(&[0.0], 1), t2(&[0.0], 1));
    let pre = tanh_gaussian_log_prob_pre(&t2(&[0.5], 1), &mean, &ls).unwrap();
    close(scalar(&pre), -0.803_709_5, 1e-5);
    let a = t2(&[0.5f32.tanh()], 1);
    close(
        scalar(&tanh_gaussian_log_prob(&a, &mean, &ls).unwrap()),
        -0.803_709_5,
        1e-4,
    );
    // Dataset actions at exactly ±1 stay finite thanks to the atanh clamp.
    let edge = tanh_gaussian_log_prob(
        &t2(&[1.0, -1.0], 2),
        &t2(&[0.0, 0.0], 2),
        &t2(&[0.0, 0.0], 2),
    )
    .unwrap();
    assert!(scalar(&edge).is_finite());
}

#[test]
fn stable_helpers() {
    let sp = softplus(&t(&[0.0, 100.0, -100.0]))
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    close(sp[0], std::f32::consts::LN_2, 1e-6);
    close(sp[1], 100.0, 1e-4);
    assert!(sp[2] >= 0.0 && sp[2] < 1e-30);
    let at = atanh_clamped(&t(&[0.5, 1.0]))
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    close(at[0], 0.549_306_1, 1e-6);
    assert!(at[1].is_finite() && at[1] > 6.0);
    // log(1 − tanh² u) by the stable identity, against the direct formula at moderate u.
    let u = t(&[-3.0, 0.0, 0.7]);
    for (x, got) in [-3.0f64, 0.0, 0.7]
        .iter()
        .zip(log1m_tanh_sq(&u).unwrap().to_vec1::<f32>().unwrap())
    {
        close(got, (1.0 - x.tanh().powi(2)).ln() as f32, 1e-5);
    }
}

#[test]
fn gaussian_kls_known_values() {
    // KL(N(1, 1) ‖ N(0, 2²)) = ln 2 + (1 + 1) / 8 − ½ = 0.4431472
    let kl = gaussian_kl(
        &t2(&[1.0], 1),
        &t2(&[0.0], 1),
        &t2(&[0.0], 1),
        &t2(&[2f32.ln()], 1),
    )
    .unwrap();
    close(scalar(&kl), 0.443_147_2, 1e-6);
    // Identical Gaussians: 0.
    let (m, s) = (t2(&[0.3, -1.2], 2), t2(&[-0.5, 0.4], 2));
    close(scalar(&gaussian_kl(&m, &s, &m, &s).unwrap()), 0.0, 1e-6);
    // KL(N(1, 1) ‖ N(0, 1)) = ½; the standard-normal form agrees with the general one.
    close(
        scalar(&gaussian_kl_standard(&t2(&[1.0], 1), &t2(&[0.0], 1)).unwrap()),
        0.5,
        1e-6,
    );
    let general = gaussian_kl(&m, &s, &t2(&[0.0, 0.0], 2), &t2(&[0.0, 0.0], 2)).unwrap();
    close(
        scalar(&gaussian_kl_standard(&m, &s).unwrap()),
        scalar(&general),
        1e-6,
    );
    // The per-dimension terms sum to the whole, and their mean over rows is what the skill
    // analysis reports per dimension.
    let terms = gaussian_kl_terms(&m, &s, &t2(&[0.0, 0.0], 2), &t2(&[0.0, 0.0], 2)).unwrap();
    close(scalar(&terms.sum_all().unwrap()), scalar(&general), 1e-6);
    let q = (t2(&[1.0, 0.0, 3.0, 0.0], 2), t2(&[0.0, 0.0, 0.0, 0.0], 2));
    let p = (t2(&[0.0; 4], 2), t2(&[0.0; 4], 2));
    let per_dim = agent_core::skills::mean_kl_per_dim(&q.0, &q.1, &p.0, &p.1).unwrap();
    // Rows (1, 0) and (3, 0) against N(0, 1): dimension 0 has KLs ½ and 9/2, dimension 1 none.
    assert!(
        (per_dim[0] - 2.5).abs() < 1e-6 && per_dim[1].abs() < 1e-9,
        "{per_dim:?}"
    );
    // Never negative on random inputs.
    let mut r = agent_rng(3);
    let d = &Device::Cpu;
    let args: Vec<Tensor> = (0..4)
        .map(|_| rng::normal_tensor(&mut r, (32, 3), d).unwrap())
        .collect();
    let kl = gaussian_kl(&args[0], &args[1], &args[2], &args[3])
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(kl.iter().all(|&x| x >= -1e-6));
}

#[test]
fn categorical_kl_known_value() {
    // q = (½, ½), p = (¼, ¾): ½ ln 2 + ½ ln(2/3) = 0.1438410
    let q = t2(&[0.5f32.ln(), 0.5f32.ln()], 2);
    let p = t2(&[0.25f32.ln() + 3.0, 0.75f32.ln() + 3.0], 2); // logits: any offset
    close(scalar(&categorical_kl(&q, &p).unwrap()), 0.143_841_04, 1e-6);
    close(scalar(&categorical_kl(&p, &p).unwrap()), 0.0, 1e-6);
}

#[test]
fn expectile_loss_known_values() {
    let u = t(&[1.0, -2.0, 0.5, -0.25]);
    // τ = 0.5 is ½ MSE.
    let half_mse = 0.5 * (1.0 + 4.0 + 0.25 + 0.0625) / 4.0;
    close(scalar(&expectile_loss(&u, 0.5).unwrap()), half_mse, 1e-6);
    // τ = 0.7: (0.7·1 + 0.3·4 + 0.7·0.25 + 0.3·0.0625) / 4
    let expect = (0.7 + 1.2 + 0.175 + 0.01875) / 4.0;
    close(scalar(&expectile_loss(&u, 0.7).unwrap()), expect, 1e-6);
}

#[test]
fn gumbel_softmax_soft_hard_and_gradients() {
    let d = &Device::Cpu;
    let mut r = agent_rng(11);
    let logits = Var::from_tensor(&rng::normal_tensor(&mut r, (16, 6), d).unwrap()).unwrap();
    let g = rng::gumbel_tensor(&mut r, (16, 6), d).unwrap();
    // Soft: rows sum to 1, all entries in (0, 1].
    let soft = gumbel_softmax(logits.as_tensor(), &g, 0.1, false).unwrap();
    for row in soft.to_vec2::<f32>().unwrap() {
        close(row.iter().sum(), 1.0, 1e-5);
        assert!(row.iter().all(|&x| (0.0..=1.0).contains(&x)));
    }
    // Hard: exactly one-hot, at the soft sample's argmax.
    let hard = gumbel_softmax(logits.as_tensor(), &g, 0.1, true).unwrap();
    for (h, s) in hard
        .to_vec2::<f32>()
        .unwrap()
        .iter()
        .zip(soft.to_vec2::<f32>().unwrap())
    {
        assert_eq!(h.iter().filter(|&&x| x == 1.0).count(), 1);
        assert_eq!(h.iter().filter(|&&x| x == 0.0).count(), 5);
        let am = s
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.partial_cmp(b.1).unwrap())
            .unwrap()
            .0;
        assert_eq!(h[am], 1.0);
    }
    // Gradients flow through the soft part (temperature 1 so they are not vanishingly small).
    let w = rng::normal_tensor(&mut r, (16, 6), d).unwrap();
    for hard_flag in [false, true] {
        let y = gumbel_softmax(logits.as_tensor(), &g, 1.0, hard_flag).unwrap();
        let loss = (y * &w).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let gl = grads
            .get(logits.as_tensor())
            .expect("gradient reaches the logits");
        let norm: f32 = gl.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(norm > 1e-6, "hard={hard_flag}: gradient norm {norm}");
    }
    // The straight-through gradient equals the soft one.
    let gs = (gumbel_softmax(logits.as_tensor(), &g, 1.0, false).unwrap() * &w)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gh = (gumbel_softmax(logits.as_tensor(), &g, 1.0, true).unwrap() * &w)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let a = gs
        .get(logits.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let b = gh
        .get(logits.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for (x, y) in a.iter().zip(&b) {
        close(*x, *y, 1e-6);
    }
}

#[test]
fn seeded_noise_is_reproducible() {
    let d = &Device::Cpu;
    let a = rng::normal_tensor(&mut agent_rng(5), 1000, d)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let b = rng::normal_tensor(&mut agent_rng(5), 1000, d)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let c = rng::normal_tensor(&mut agent_rng(6), 1000, d)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
    let mean = a.iter().sum::<f32>() / 1000.0;
    let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 1000.0;
    assert!(
        mean.abs() < 0.1 && (var - 1.0).abs() < 0.15,
        "mean {mean} var {var}"
    );
    let u = rng::uniform_tensor(&mut agent_rng(5), 1000, -2.0, 3.0, d)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(u.iter().all(|&x| (-2.0..3.0).contains(&x)));
    let g = rng::gumbel_tensor(&mut agent_rng(5), 1000, d)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let gm = g.iter().sum::<f32>() / 1000.0; // Euler–Mascheroni 0.5772
    assert!(
        g.iter().all(|x| x.is_finite()) && (gm - 0.5772).abs() < 0.15,
        "gumbel mean {gm}"
    );
}

#[test]
fn weighted_mse_known_value_and_unit_weights_equal_mse() {
    // Errors (1, 2) and (−1, 0): weights (3, 1) give (3·1 + 4 + 3·1 + 0) / 4 = 2.5.
    let pred = t2(&[1.0, 2.0, -1.0, 0.0], 2);
    let target = t2(&[0.0; 4], 2);
    close(
        scalar(&weighted_mse(&pred, &target, &[3.0, 1.0]).unwrap()),
        2.5,
        1e-6,
    );
    assert_eq!(
        scalar(&weighted_mse(&pred, &target, &[1.0, 1.0]).unwrap()),
        scalar(&mse(&pred, &target).unwrap())
    );
    let err = weighted_mse(&pred, &target, &[1.0])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("1 loss weights for 2 action dimensions"),
        "{err}"
    );
}

#[test]
fn cosine_decay_lr_known_values() {
    use agent_core::cosine_decay_lr;
    assert_eq!(cosine_decay_lr(1e-4, 0, 100), 1e-4);
    assert!((cosine_decay_lr(1e-4, 50, 100) - 0.5e-4).abs() < 1e-12);
    assert!((cosine_decay_lr(1e-4, 25, 100) - 1e-4 * (0.5 + 0.5 * 0.5f64.sqrt())).abs() < 1e-12);
    assert!(cosine_decay_lr(1e-4, 100, 100).abs() < 1e-20);
    assert!(
        cosine_decay_lr(1e-4, 150, 100).abs() < 1e-20,
        "stays at 0 past the end"
    );
}

/// y = r + γ(1 − terminal)·V(s′): the terminal transition takes its reward only, the timeout
/// and the mid-episode ones bootstrap; mismatched lengths are an error.
#[test]
fn td_target_bootstraps_timeouts_but_not_terminals() {
    let next_v = t(&[10.0, 20.0, 30.0]);
    // Mid-episode, terminal, timeout (a timeout's terminal flag is 0).
    let y = td_target(&[1.0, 2.0, 3.0], &[0.0, 1.0, 0.0], &next_v, 0.5).unwrap();
    assert_eq!(y.to_vec1::<f32>().unwrap(), [6.0, 2.0, 18.0]);
    let err = td_target(&[1.0, 2.0], &[0.0, 1.0, 0.0], &next_v, 0.5).unwrap_err();
    assert!(err.to_string().contains("2 rewards"), "{err}");
}
