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
        hazard_weight: 0.0,
        ..Default::default()
    };
    let mut curve = Vec::new();
    let (f, _) =
        pretrain_featuriser(&raw, &cfg, 1, &mut |p| curve.push(p.metrics["bc_mse"])).unwrap();
    assert!(curve.last().unwrap() < &(0.5 * curve[0]), "{curve:?}");

    // Progress after every episode, up to every state (T + 1 per episode).
    let mut seen = Vec::new();
    let cached =
        CachedFeatures::build_with_progress(&raw, f.clone(), 50, &mut |d, t| seen.push((d, t)))
            .unwrap();
    let states = raw.len() + raw.episodes().len();
    assert_eq!(seen.len(), raw.episodes().len(), "{seen:?}");
    assert!(seen.windows(2).all(|w| w[0].0 < w[1].0), "{seen:?}");
    assert_eq!(seen.last(), Some(&(states, states)));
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
    assert_eq!(c.next_obs.features.len(), fresh.len());
    assert!(!fresh.is_empty());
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

/// A dataset of simulator-shaped 16 px BEVs: the route straight ahead, and in half of the
/// states a red stop line on it at a random distance (actions and rewards are noise).
fn stop_line_dataset(episodes: usize, steps: usize) -> agent_core::InMemoryDataset {
    use agent_core::{DataSpec, Episode};
    use rand::Rng;
    use sim::bev::{channel, value, BevConfig, CHANNELS};
    let config = BevConfig::new(16);
    let (n, px) = (config.size, config.pixels());
    let mut rng = agent_core::agent_rng(5);
    let eps = (0..episodes)
        .map(|_| {
            let mut ep = Episode::default();
            for t in 0..=steps {
                let mut bev = vec![0u8; CHANNELS * px];
                for y in 0..n {
                    bev[channel::ROUTE * px + y * n + n / 2] = value::ON;
                }
                if rng.random::<bool>() {
                    let y = rng.random_range(0..n / 2);
                    bev[(channel::LIGHTS + 3) * px + y * n + n / 2] = value::RED;
                }
                ep.obs.bev.extend(bev);
                ep.obs.measurements.push(rng.random());
                if t < steps {
                    ep.actions.extend([rng.random::<f32>() - 0.5, 0.0]);
                    ep.rewards.push(rng.random());
                }
            }
            ep.timeout = true;
            ep
        })
        .collect();
    let spec = DataSpec {
        state: StateKind::Bev {
            channels: CHANNELS,
            size: n,
        },
        measurement_dim: 1,
    };
    agent_core::InMemoryDataset::new(spec, eps)
}

#[test]
fn pretraining_learns_the_route_hazards_and_refuses_them_on_a_foreign_raster() {
    let raw = stop_line_dataset(3, 60);
    let cfg = PretrainConfig {
        encoder: agent_core::EncoderConfig {
            channels: sim::bev::CHANNELS,
            measurement_dim: 1,
            ..tiny_encoder()
        },
        steps: 300,
        lr: 1e-3,
        head_hidden: 32,
        reward_fit_samples: 128,
        log_every: 30,
        ..Default::default()
    };
    let mut curve = Vec::new();
    pretrain_featuriser(&raw, &cfg, 1, &mut |p| curve.push(p.metrics["hazard_mse"])).unwrap();
    // A half-present target at a random distance has a variance near 0.2.
    assert!(curve[0] > 0.05, "{curve:?}");
    assert!(curve.last().unwrap() < &(0.3 * curve[0]), "{curve:?}");

    let foreign = bev_task().dataset(3, 2, 10);
    let Err(err) = pretrain_featuriser(&foreign, &cfg, 1, &mut |_| {}) else {
        panic!("a 3-channel raster was accepted for the hazard targets");
    };
    assert!(err.to_string().contains("hazard_weight"), "{err}");
}

#[test]
fn the_step_profile_times_the_real_step_and_its_stages_add_up() {
    let raw = stop_line_dataset(2, 30);
    let cfg = PretrainConfig {
        encoder: agent_core::EncoderConfig {
            channels: sim::bev::CHANNELS,
            measurement_dim: 1,
            ..tiny_encoder()
        },
        batch: 8,
        head_hidden: 16,
        reward_fit_samples: 32,
        ..Default::default()
    };
    let p = agent_core::pretrain_step_profile(&raw, &cfg, 1, 2, 5).unwrap();
    assert_eq!((p.steps, p.batch), (5, 8));
    // The step is its serial parts; the halves' stages (CPU time) are timed inside them.
    let serial = [p.indices_ms, p.halves_ms, p.grad_sum_ms, p.adam_ms];
    let halves = [p.sample_ms, p.targets_ms, p.forward_ms, p.backward_ms];
    assert!(serial.iter().chain(&halves).all(|&s| s >= 0.0), "{p:?}");
    assert!(
        (serial.iter().sum::<f64>() - p.step_ms).abs() < 1e-9,
        "{p:?}"
    );
    assert!(halves.iter().sum::<f64>() > 0.0, "{p:?}");
    assert!((p.images_per_sec - 8e3 / p.step_ms).abs() < 1e-6 * p.images_per_sec);
    // Every trainable value of the real pre-training: the encoder and its three heads.
    let (f, _) = pretrain_featuriser(
        &raw,
        &PretrainConfig {
            steps: 1,
            ..cfg.clone()
        },
        1,
        &mut |_| {},
    )
    .unwrap();
    let encoder: usize = f.varmap().all_vars().iter().map(|v| v.elem_count()).sum();
    let fdim = f.feature_dim();
    let heads = (fdim * 16 + 16 + 16 * 2 + 2)
        + ((fdim + 2) * 16 + 16 + 16 + 1)
        + (fdim * 16 + 16 + 16 * sim::bev::HAZARD_KINDS + sim::bev::HAZARD_KINDS);
    assert_eq!(p.parameters, encoder + heads);
    // It refuses what the real step refuses.
    let bad = PretrainConfig {
        action_weights: vec![1.0],
        ..cfg
    };
    let err = agent_core::pretrain_step_profile(&raw, &bad, 1, 0, 1).unwrap_err();
    assert!(err.to_string().contains("action_weights"), "{err}");
}
