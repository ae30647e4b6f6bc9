//! OPAL: on the synthetic skill task the skill model reconstructs held-out windows and its
//! latents separate the primitives (a random encoder's do not); the whole algorithm trains on
//! cached frozen features, a saved and reloaded policy acts the same, lockstep acting over
//! episode slots equals one policy per episode, and unknown config keys are refused.
//! Run: `cargo test --release -p agent-opal`.

use agent_core::skills::{silhouette, window_actions_tensor, window_features};
use agent_core::testing::{bev_task, cached_bev_features, skill_task};
use agent_core::{agent_rng, fit_windows, Algorithm, BatchSource, StateInput};
use agent_opal::{Opal, OpalConfig, SkillLearner};

fn small() -> OpalConfig {
    OpalConfig {
        gru_hidden: 32,
        hidden: vec![32, 32],
        latent_dim: 4,
        skill_steps: 400,
        steps: 40,
        log_every: 50,
        encoder: agent_core::testing::tiny_encoder(),
        ..Default::default()
    }
}

/// (silhouette of the posterior means under the primitives, action MSE of the decoder with
/// them) on held-out aligned windows.
fn skill_quality(learner: &SkillLearner) -> (f64, f64) {
    let task = skill_task(16, 10);
    let (test, labels) = task.dataset(2, 12, 8);
    let (idx, lab) = task.aligned_windows(&labels);
    let b = test.windows(&idx, 10);
    let z = learner.encode_mean(&b).unwrap();
    let points = z.to_vec2::<f32>().unwrap();
    let input = StateInput::for_source(&test, &Default::default(), 0).unwrap();
    let f = window_features(&input, &b).unwrap();
    let a = window_actions_tensor(&b, agent_core::ActionSource::Label).unwrap();
    let (mu, _) = learner.nets().decode(&f, &z).unwrap();
    let mse = (mu - a)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    (silhouette(&points, &lab), mse)
}

/// Trained on the task's windows, the model reconstructs held-out windows to within twice the
/// action noise variance several times over (MSE < 0.02, measured 0.009; the primitives are ~0.5 apart, a decoder
/// that ignores z lands near 0.2) and its latents separate the four primitives (silhouette >
/// 0.5); an untrained model's latents do not (< 0.5) and its reconstruction is far off.
#[test]
fn skills_reconstruct_held_out_windows_and_separate_the_primitives() {
    let task = skill_task(16, 10);
    let (train, _) = task.dataset(1, 40, 8);
    let cfg = small();
    let untrained = SkillLearner::new(&cfg, &train, 3).unwrap();
    let (sil0, mse0) = skill_quality(&untrained);
    let mut learner = SkillLearner::new(&cfg, &train, 3).unwrap();
    let mut rng = agent_rng(4);
    let (m, _) = fit_windows(
        &mut learner,
        &train,
        &mut rng,
        400,
        64,
        10,
        100,
        "skills",
        &mut |_| {},
    )
    .unwrap();
    let (sil, mse) = skill_quality(&learner);
    eprintln!("untrained: silhouette {sil0:.3}, mse {mse0:.4}; trained: silhouette {sil:.3}, mse {mse:.4}; {m:?}");
    assert!(mse < 0.02, "held-out reconstruction MSE {mse}");
    assert!(sil > 0.5, "trained silhouette {sil}");
    assert!(
        sil0 < 0.5,
        "an untrained encoder separates too well: {sil0}"
    );
    assert!(
        mse0 > 0.05,
        "an untrained decoder reconstructs too well: {mse0}"
    );
}

/// The whole algorithm on cached frozen features: it trains, its checkpoint reloads to the
/// same actions, and acting for several episode slots at once equals one policy per episode,
/// step after step, across skill boundaries (c = 3) and with episodes ending at other times.
#[test]
fn trains_reloads_and_acts_in_lockstep_as_one_policy_per_episode() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let cfg = OpalConfig {
        skill_len: 3,
        skill_steps: 30,
        ..small()
    };
    let alg = Opal {
        config: cfg,
        transfer: false,
    };
    let task = bev_task();
    let (probe, _) = task.probe(5, 8);
    let obs = task.observations(&probe, 8);
    let (a, b, _) = agent_core::testing::save_load_actions(&alg, &data, &obs, 4).unwrap();
    assert_eq!(a, b, "reloaded policy acts differently");
    agent_core::testing::check_lockstep_matches_alone(&alg, &data, &obs, 4).unwrap();
    // The caption of render: the skill's number, the step in it and its latent (d_z = 4).
    let mut policy = alg.train(&data, 4, &mut |_| {}).unwrap().policy;
    policy.reset(0);
    policy.act(&obs[0]).unwrap();
    policy.act(&obs[1]).unwrap();
    let status = policy.status().unwrap();
    assert!(status.starts_with("skill 1, step 2/3\nz = ("), "{status}");
    assert!(status.ends_with(", …)"), "{status}");
    assert_eq!(status.matches(", ").count(), 1 + 3, "{status}");
}

/// Unknown keys are refused, at the top level and in the high level's table.
#[test]
fn unknown_config_keys_are_refused() {
    let bad: toml::Table = toml::from_str("nope = 1").unwrap();
    let err = agent_opal::algorithm(&bad).err().expect("refused");
    assert!(format!("{err:#}").contains("nope"), "{err:#}");
    let bad: toml::Table = toml::from_str("[high]\nexpectile_typo = 0.7").unwrap();
    let err = agent_opal::algorithm(&bad).err().expect("refused");
    assert!(format!("{err:#}").contains("expectile_typo"), "{err:#}");
    let good: toml::Table =
        toml::from_str("steps = 5\nbatch = 8\n[high]\nexpectile = 0.9").unwrap();
    let alg = agent_opal::transfer_algorithm(&good).unwrap();
    assert_eq!(alg.name(), "opal_tran");
    assert!(alg.needs().transfer && alg.needs().skills);
}

/// The `paper` mode: on BEV rasters the skill model trains its own encoder end to end, the
/// high level trains on that encoder's frozen features, and the saved policy (which runs it)
/// reloads to the same actions.
#[test]
fn trains_end_to_end_on_rasters_and_reloads() {
    let task = bev_task();
    let raw = task.dataset(2, 3, 30);
    let cfg = OpalConfig {
        skill_len: 3,
        skill_steps: 10,
        steps: 10,
        ..small()
    };
    let alg = Opal {
        config: cfg,
        transfer: false,
    };
    let (probe, _) = task.probe(5, 4);
    let obs = task.observations(&probe, 4);
    let (a, b, _) = agent_core::testing::save_load_actions(&alg, &raw, &obs, 4).unwrap();
    assert_eq!(a, b, "reloaded policy acts differently");
    assert!(a.iter().all(|x| x.steer.is_finite() && x.accel.is_finite()));
}

/// OPAL's own high level, CQL on the latents (`high_level = "cql"`): it trains on the
/// relabelled latents (CQL over a d_z-wide action in their box, its metrics logged) and
/// reloads to the same actions.
#[test]
fn the_cql_high_level_trains_in_the_latent_box_and_reloads() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let table: toml::Table = toml::from_str(
        "high_level = \"cql\"\nskill_len = 3\nskill_steps = 20\nsteps = 20\ngru_hidden = 16\nlatent_dim = 3\nhidden = [16, 16]\n[high]\nhidden = [16, 16]\ncql_n_actions = 2",
    )
    .unwrap();
    let alg = agent_opal::algorithm(&table).unwrap();
    let task = bev_task();
    let (probe, _) = task.probe(5, 6);
    let obs = task.observations(&probe, 6);
    let (a, b, _) = agent_core::testing::save_load_actions(alg.as_ref(), &data, &obs, 4).unwrap();
    assert_eq!(a, b, "reloaded policy acts differently");
    let trained = alg.train(&data, 4, &mut |_| {}).unwrap();
    assert!(
        trained.metrics.contains_key("cql_diff"),
        "{:?}",
        trained.metrics
    );
}
