//! BC: the loss falls and the policy finds a* on a tiny dataset, same seed → same weights,
//! save + load → same actions (end to end on rasters and on cached frozen features).

use agent_bc::{Bc, BcConfig, BcLearner};
use agent_core::testing::{
    bev_task, cached_bev_features, features_task, learn_check, save_load_actions, tiny_encoder,
};
use agent_core::{BatchSource, Learner};

fn config() -> BcConfig {
    BcConfig {
        lr: 1e-3,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

fn make(d: &dyn BatchSource, seed: u64) -> anyhow::Result<Box<dyn Learner>> {
    Ok(Box::new(BcLearner::new(&config(), d, seed)?))
}

#[test]
fn loss_falls_and_policy_learns_the_target() {
    let task = features_task(16);
    let data = task.dataset(1, 6, 50);
    let r = learn_check(&make, &task, &data, 600, 64, 3).unwrap();
    let (l0, l1) = (r.first["loss"], r.last["loss"]);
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
    let alg = Bc { config: config() };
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
    assert!(agent_bc::algorithm(&t).is_ok());
    let t: toml::Table = toml::from_str("lr = 3e-4\nlearning_rate = 1").unwrap();
    assert!(agent_bc::algorithm(&t).is_err());
}
