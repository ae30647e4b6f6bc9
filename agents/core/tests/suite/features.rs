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

#[test]
fn measurement_inputs_select_what_the_encoder_reads() {
    use agent_core::{Normaliser, Observation};
    let cfg = agent_core::EncoderConfig {
        measurement_inputs: vec![1],
        ..tiny_encoder()
    };
    let f = Featuriser::new(&cfg, Normaliser::identity(2), 3).unwrap();
    let bev = vec![7u8; cfg.channels * cfg.size * cfg.size];
    let obs = |m0: f32, m1: f32| Observation {
        bev: bev.clone(),
        measurements: vec![m0, m1],
    };
    let feat = |o: Observation| {
        f.encode_observations(&[o])
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    // Entry 0 is not read; entry 1 is.
    assert_eq!(feat(obs(0.0, 1.0)), feat(obs(5.0, 1.0)));
    assert_ne!(feat(obs(0.0, 1.0)), feat(obs(0.0, -1.0)));
    // An index past the vector is refused with the index named.
    let bad = agent_core::EncoderConfig {
        measurement_inputs: vec![2],
        ..tiny_encoder()
    };
    let err = Featuriser::new(&bad, Normaliser::identity(2), 3)
        .err()
        .expect("entry 2 of a 2-entry vector");
    assert!(err.to_string().contains("entry 2"), "{err}");
}
