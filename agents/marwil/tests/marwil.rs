//! Marwil: the loss falls and the policy finds a* on a tiny dataset, same seed → same weights,
//! save + load → same actions (end to end on rasters and on cached frozen features).

use agent_core::testing::{
    bev_task, cached_bev_features, features_task, learn_check, save_load_actions, tiny_encoder,
};
use agent_core::{BatchSource, Learner};
use agent_marwil::{Marwil, MarwilConfig, MarwilLearner};

fn config() -> MarwilConfig {
    MarwilConfig {
        lr: 1e-3,
        gamma: 0.5,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

fn make(d: &dyn BatchSource, seed: u64) -> anyhow::Result<Box<dyn Learner>> {
    Ok(Box::new(MarwilLearner::new(&config(), d, seed)?))
}

#[test]
fn loss_falls_and_policy_learns_the_target() {
    let task = features_task(16);
    let data = task.dataset(1, 6, 50);
    let r = learn_check(&make, &task, &data, 600, 64, 3).unwrap();
    let (l0, l1) = (r.first["vf_loss"], r.last["vf_loss"]);
    assert!(l1 < 0.6 * l0, "loss {l0} → {l1}");
    assert!(r.error_after < 0.3 * r.error_before, "{r:?}");
}

#[test]
fn same_seed_same_weights() {
    let task = features_task(16);
    let data = task.dataset(1, 3, 40);
    let a = learn_check(&make, &task, &data, 20, 64, 7).unwrap();
    let b = learn_check(&make, &task, &data, 20, 64, 7).unwrap();
    let c = learn_check(&make, &task, &data, 20, 64, 8).unwrap();
    assert_eq!(a.digest, b.digest);
    assert_ne!(a.digest, c.digest);
}

#[test]
fn save_load_gives_identical_actions() {
    let task = bev_task();
    let (probe, _) = task.probe(5, 8);
    let obs = task.observations(&probe, 8);
    let alg = Marwil { config: config() };
    // Paper preset: the encoder is trained end to end.
    let raw = task.dataset(2, 3, 30);
    let (a, b, single) = save_load_actions(&alg, &raw, &obs, 4).unwrap();
    assert_eq!(a, b);
    // One observation at a time agrees with the batch (up to matmul blocking).
    for (x, y) in a.iter().zip(&single) {
        assert!((x.steer - y.steer).abs() < 1e-5 && (x.accel - y.accel).abs() < 1e-5);
    }
    // Default preset: cached features of a frozen pre-trained encoder.
    let cached = cached_bev_features(2, 3, 30, 10).unwrap();
    let (a, b, _) = save_load_actions(&alg, &cached, &obs, 4).unwrap();
    assert_eq!(a, b);
}

#[test]
fn config_rejects_unknown_keys() {
    let t: toml::Table = toml::from_str("lr = 3e-4\nbatch = 32").unwrap();
    assert!(agent_marwil::algorithm(&t).is_ok());
    let t: toml::Table = toml::from_str("lr = 3e-4\nlearning_rate = 1").unwrap();
    assert!(agent_marwil::algorithm(&t).is_err());
}

/// RLlib `marwil_torch_learner.py`: c² ← c² + ρ(mean(Â²) − c²), then
/// w = exp(β Â / (√c² + 1e-8)), here capped.
#[test]
fn weights_and_normaliser_known_values() {
    use agent_core::candle_core::{Device, Tensor};
    use agent_marwil::{episode_returns, marwil_weights, SquaredAdvantageNorm};
    let adv = Tensor::new(&[1.0f32, -2.0, 30.0], &Device::Cpu).unwrap();
    let w = marwil_weights(&adv, 1.0, 100.0, 10.0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let want = [(0.1f64).exp(), (-0.2f64).exp(), 10.0];
    for (g, e) in w.iter().zip(want) {
        assert!((*g as f64 - e).abs() < 1e-5, "{w:?}");
    }
    // β = 0.5, c² = 4: exp(0.5·Â/2).
    let w = marwil_weights(&adv, 0.5, 4.0, 100.0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!((w[0] as f64 - 0.25f64.exp()).abs() < 1e-5);
    assert!((w[2] - 100.0).abs() < 1e-3, "exp(7.5) capped at 100");
    let mut n = SquaredAdvantageNorm {
        value: 100.0,
        rate: 0.5,
    };
    assert_eq!(n.update(20.0), 60.0);
    assert_eq!(n.update(60.0), 60.0);
    let mut n = SquaredAdvantageNorm {
        value: 100.0,
        rate: 1e-8,
    };
    assert!((n.update(0.0) - (100.0 - 1e-6)).abs() < 1e-12);
    // Returns: r = [1, 2, 3], γ = 0.5 → G = [2.75, 3.5, 3], bootstrap γ^{T−t} = [1/8, 1/4, 1/2].
    let (g, p) = episode_returns(&[1.0, 2.0, 3.0], 0.5, false);
    assert_eq!(g, vec![2.75, 3.5, 3.0]);
    assert_eq!(p, vec![0.125, 0.25, 0.5]);
    let (_, p) = episode_returns(&[1.0, 2.0, 3.0], 0.5, true);
    assert_eq!(p, vec![0.0; 3]);
}
