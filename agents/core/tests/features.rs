//! The `default` preset's state input: pre-training learns, the cached source follows the data
//! contract and carries its encoder, and a saved encoder encodes identically.

use agent_core::testing::{bev_task, tiny_encoder};
use agent_core::{
    pretrain_featuriser, BatchSource, CachedFeatures, Featuriser, PretrainConfig, StateKind,
};

#[test]
fn pretraining_learns_and_the_cache_follows_the_source() {
    let raw = bev_task().dataset(3, 4, 40);
    let cfg = PretrainConfig {
        encoder: tiny_encoder(),
        steps: 300,
        lr: 1e-3,
        head_hidden: 32,
        reward_fit_samples: 256,
        log_every: 30,
        ..Default::default()
    };
    let mut curve = Vec::new();
    let (f, _) =
        pretrain_featuriser(&raw, &cfg, 1, &mut |p| curve.push(p.metrics["bc_mse"])).unwrap();
    assert!(curve.last().unwrap() < &(0.5 * curve[0]), "{curve:?}");

    let cached = CachedFeatures::build(&raw, f.clone(), 50).unwrap();
    assert_eq!(
        cached.spec().state,
        StateKind::Features {
            dim: f.feature_dim()
        }
    );
    assert_eq!(cached.len(), raw.len());
    assert_eq!(cached.episodes(), raw.episodes());
    assert!(cached.frozen_encoder().is_some());
    let idx = [0, 39, 40, 159];
    let (c, r) = (cached.transitions(&idx), raw.transitions(&idx));
    assert_eq!(
        (&c.actions, &c.rewards, &c.terminals, &c.timeouts),
        (&r.actions, &r.rewards, &r.terminals, &r.timeouts)
    );
    assert_eq!(c.obs.measurements, r.obs.measurements);
    // Cached features equal a fresh encoding of the same states (next states included).
    let fresh = f
        .encode(&r.next_obs, 4)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for (a, b) in c.next_obs.features.iter().zip(&fresh) {
        assert!((a - b).abs() < 1e-5);
    }

    let dir = std::env::temp_dir().join(format!("featuriser-{}", std::process::id()));
    f.save(&dir).unwrap();
    let g = Featuriser::load(&dir).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let a = f
        .encode(&r.obs, 4)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let b = g
        .encode(&r.obs, 4)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(a, b);
    assert_eq!(g.normaliser(), f.normaliser());
}
