//! OPAL: on the synthetic skill task the skill model reconstructs held-out windows and its
//! latents separate the primitives (a random encoder's do not); the whole algorithm trains on
//! cached frozen features, a saved and reloaded policy acts the same, lockstep acting over
//! episode slots equals one policy per episode, and unknown config keys are refused. Held-out
//! episodes change no bit of the trained policy, both stages report on them at every log step,
//! and the held-out action error is the decoder's squared error at the posterior mean.
//! Run: `cargo test --release -p agent-opal`.

use std::path::Path;

use agent_core::candle_core::Device;
use agent_core::skills::{silhouette, window_actions_tensor, window_features};
use agent_core::testing::{bev_task, cached_bev_features, skill_task};
use agent_core::validation::ValidationSet;
use agent_core::{
    agent_rng, fit_windows, Algorithm, BatchSource, CachedFeatures, Metrics, StateInput,
    WindowLearner,
};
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
        None,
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

/// Every tensor of `part`.safetensors in `a` and `b` has the same bits.
fn assert_same_weights(a: &Path, b: &Path, part: &str) {
    let file = format!("{part}.safetensors");
    let load = |dir: &Path| {
        let mut t: Vec<_> =
            agent_core::candle_core::safetensors::load(dir.join(&file), &Device::Cpu)
                .unwrap()
                .into_iter()
                .collect();
        t.sort_by(|x, y| x.0.cmp(&y.0));
        t
    };
    let (x, y) = (load(a), load(b));
    assert_eq!(x.len(), y.len(), "{file}: tensor count");
    assert!(!x.is_empty(), "{file}: no tensor");
    for ((nx, tx), (ny, ty)) in x.iter().zip(&y) {
        assert_eq!(nx, ny, "{file}: tensor names");
        let bits = |t: &agent_core::candle_core::Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f32::to_bits)
                .collect()
        };
        assert!(bits(tx) == bits(ty), "{file}: {nx} differs");
    }
}

fn has_val(m: &Metrics) -> bool {
    m.keys().any(|k| k.starts_with("val_"))
}

/// The whole algorithm trained with held-out episodes (the same frozen encoder's features of
/// other episodes) gives the same bits, skill model and high level, as without them, and acts
/// the same; its history carries the skill model's held-out ELBO terms and action error at
/// every skill log step and the high level's held-out metrics at every high log step (none
/// without held-out data); the final metrics name the skill model's last held-out values.
#[test]
fn held_out_episodes_change_no_bit_and_both_stages_report_on_them() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let raw = bev_task().dataset(9, 2, 30);
    let held_out =
        CachedFeatures::build(&raw, data.frozen_encoder().unwrap().clone(), 128).unwrap();
    let alg = Opal {
        config: OpalConfig {
            skill_len: 3,
            skill_steps: 30,
            steps: 30,
            log_every: 10,
            ..small()
        },
        transfer: false,
    };
    let plain = alg.train(&data, 11, &mut |_| {}).unwrap();
    let mut phases = Vec::new();
    let validated = alg
        .train_with(&data, Some(&held_out), 11, &mut |p| {
            phases.push((p.phase.clone(), has_val(&p.metrics)))
        })
        .unwrap();
    assert!(
        phases.iter().any(|(p, _)| p == "skills") && phases.iter().any(|(p, _)| p == "high"),
        "{phases:?}"
    );
    assert!(
        phases.iter().all(|(_, v)| *v),
        "a report without held-out metrics: {phases:?}"
    );

    let root = std::env::temp_dir().join(format!("opal-held-out-{}", std::process::id()));
    let (a, b) = (root.join("plain"), root.join("validated"));
    plain.policy.save(&a).unwrap();
    validated.policy.save(&b).unwrap();
    assert_same_weights(&a, &b, "skills");
    assert_same_weights(&a, &b, "high");
    let _ = std::fs::remove_dir_all(&root);
    let (mut p, mut v) = (plain.policy, validated.policy);
    let (probe, _) = bev_task().probe(5, 8);
    let obs = bev_task().observations(&probe, 8);
    p.reset(0);
    v.reset(0);
    for o in &obs {
        assert_eq!(
            p.act(o).unwrap(),
            v.act(o).unwrap(),
            "the policies act differently"
        );
    }

    assert!(
        plain.history.iter().all(|(_, m)| !has_val(m)),
        "held-out metrics without held-out data"
    );
    let skill: Vec<&Metrics> = validated
        .history
        .iter()
        .map(|(_, m)| m)
        .filter(|m| m.contains_key("skill_nll"))
        .collect();
    let high: Vec<&Metrics> = validated
        .history
        .iter()
        .map(|(_, m)| m)
        .filter(|m| m.contains_key("q_loss"))
        .collect();
    assert_eq!((skill.len(), high.len()), (3, 3), "{:?}", validated.history);
    for m in &skill {
        for k in ["skill_nll", "skill_kl", "skill_loss", "skill_action_mse"] {
            let val = m.get(&format!("val_{k}")).copied();
            assert!(val.is_some_and(f64::is_finite), "no finite val_{k}: {m:?}");
        }
        assert!(m["val_skill_kl"] >= -1e-6, "{m:?}");
        let beta = alg.config.beta;
        let sum = m["val_skill_nll"] + beta * m["val_skill_kl"];
        assert!(
            (m["val_skill_loss"] - sum).abs() < 1e-4 * sum.abs().max(1.0),
            "{m:?}"
        );
    }
    for m in &high {
        assert!(
            has_val(m),
            "a high-level entry without held-out metrics: {m:?}"
        );
    }
    for k in ["val_skill_loss", "val_skill_action_mse", "skill_loss"] {
        assert!(
            validated.metrics.contains_key(k),
            "final metrics lack {k}: {:?}",
            validated.metrics
        );
    }
}

/// The skill model's held-out metrics on the synthetic skill task: `skill_action_mse` equals
/// the squared error, computed here, of the decoder's mean action at the posterior mean on the
/// validation set's windows (chunked and sampled: more windows than one chunk and than the
/// sample); the loss is NLL + β·KL; scoring twice gives the same numbers and changes no weight;
/// and fitting with the validation set gives the weights fitting without it gives.
#[test]
fn the_held_out_action_error_is_the_decoders_error_at_the_posterior_mean() {
    let task = skill_task(8, 10);
    let (train, _) = task.dataset(1, 20, 6);
    let (test, _) = task.dataset(2, 12, 8);
    let cfg = OpalConfig {
        gru_hidden: 16,
        hidden: vec![16, 16],
        latent_dim: 3,
        ..Default::default()
    };
    let set = ValidationSet::new(&test);
    let idx = set.window_indices(10);
    assert!(
        idx.len() < test.num_windows(10) && idx.len() > 256 / 10,
        "{}",
        idx.len()
    );
    let digest = |l: &SkillLearner| -> Vec<u64> {
        l.varmaps()
            .iter()
            .map(|(_, vm)| agent_core::weight_digest(vm).unwrap())
            .collect()
    };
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
    let z = learner.encode_mean(&b).unwrap();
    let input = StateInput::for_source(&test, &Default::default(), 0).unwrap();
    let f = window_features(&input, &b).unwrap();
    let (mu, _) = learner.nets().decode(&f, &z).unwrap();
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
    let sum = m["skill_nll"] + cfg.beta * m["skill_kl"];
    assert!(
        (m["skill_loss"] - sum).abs() < 1e-4 * sum.abs().max(1.0),
        "{m:?}"
    );
    assert!(m["skill_kl"] >= -1e-6, "{m:?}");
}

/// Stage 2's window returns discount each step of the window by the per-step γ = 0.99 (the
/// high level's γ^c = 0.99¹⁰ is its bootstrap, one a window): against a hand computation on
/// the skill task, and through the semi-MDP Bellman identity with the Monte-Carlo returns the
/// high level's held-out critic metrics read ([`agent_core::testing::check_window_returns`]).
#[test]
fn window_returns_discount_each_step_by_the_per_step_gamma() {
    let task = skill_task(8, 10);
    let (data, _) = task.dataset(1, 3, 4);
    let cfg = small();
    let high = cfg.high_config().unwrap();
    assert!((high.gamma() - 0.99f64.powi(10)).abs() < 1e-12);
    let learner = SkillLearner::new(&cfg, &data, 0).unwrap();
    let latent = learner.relabel(&data, &high).unwrap();
    agent_core::testing::check_window_returns(&data, &latent, 10, 0.99, high.gamma()).unwrap();
}

/// `episodes` episodes of `steps` steps (c = 10), each ending at an absorbing terminal, reward
/// 0.2 a step; a state is (time to go / steps, three standard-normal features), so the return
/// from a state is a function of it; the actions are standard-normal noise (the skill model's
/// latents carry nothing about the return, as the features' noise does not).
fn terminal_episodes(seed: u64, episodes: usize, steps: usize) -> agent_core::InMemoryDataset {
    use agent_core::{Episode, StateBatch};
    let mut rng = agent_rng(seed);
    let mut normal = || agent_core::rng::standard_normal(&mut rng);
    let eps = (0..episodes)
        .map(|_| {
            let mut obs = StateBatch::default();
            for t in 0..=steps {
                obs.features.extend([
                    (steps - t) as f32 / steps as f32,
                    normal(),
                    normal(),
                    normal(),
                ]);
                obs.measurements.push(0.0);
            }
            Episode {
                obs,
                actions: (0..2 * steps).map(|_| 0.5 * normal()).collect(),
                executed: Vec::new(),
                rewards: vec![0.2; steps],
                terminal: true,
                timeout: false,
            }
        })
        .collect();
    agent_core::InMemoryDataset::new(
        agent_core::DataSpec {
            state: agent_core::StateKind::Features { dim: 4 },
            measurement_dim: 1,
        },
        eps,
    )
}

/// The high level's critic on stage 2's relabelled windows: IQL (expectile 0.5, so that its
/// values are the data's, not an upper expectile; lr 3e-3 and τ 0.05 so that 4000 updates
/// reach the fixed point) trained on them approaches the held-out semi-MDP Monte-Carlo return
/// (`mc_loss` = mean |Q − G| on held-out episodes relabelled the same way) far closer than
/// the same IQL on the same windows with each step discounted by γ^c, whose fixed point is
/// Σ 0.904ᵗ rₜ a window instead of Σ 0.99ᵗ rₜ, about 30 % low. Measured: mean return 10.3,
/// `mc_loss` 0.18 (`mc_gap` +0.12) against 2.43 (`mc_gap` −2.25).
#[test]
fn the_high_level_critic_approaches_the_held_out_monte_carlo_return() {
    let (train, held_out) = (terminal_episodes(1, 24, 150), terminal_episodes(2, 8, 150));
    let cfg = small();
    let high = cfg.high_config().unwrap();
    let skill = SkillLearner::new(&cfg, &train, 0).unwrap();
    let iql = agent_iql::IqlConfig {
        gamma: high.gamma(),
        expectile: 0.5,
        hidden: vec![64, 64],
        actor_mean: agent_iql::ActorMean::Linear,
        lr: 3e-3,
        tau: 0.05,
        steps: 4000,
        ..Default::default()
    };
    let critic_gap = |train: &agent_core::LatentDataset<'_>,
                      held_out: &agent_core::LatentDataset<'_>|
     -> Metrics {
        let mut learner = agent_iql::IqlLearner::new(&iql, train, 5).unwrap();
        agent_core::fit(
            &mut learner,
            train,
            None,
            &mut agent_rng(6),
            iql.steps,
            64,
            iql.steps,
            "high",
            &mut |_| {},
        )
        .unwrap();
        agent_core::Learner::validate(&learner, &ValidationSet::new(held_out)).unwrap()
    };
    let fixed = critic_gap(
        &skill.relabel(&train, &high).unwrap(),
        &skill.relabel(&held_out, &high).unwrap(),
    );
    // The bug: γ^c at every step of the window.
    let wrong = critic_gap(
        &agent_core::relabel(&train, 10, high.gamma() as f32, 512, &mut |b| {
            skill.encode_mean(b)
        })
        .unwrap(),
        &agent_core::relabel(&held_out, 10, high.gamma() as f32, 512, &mut |b| {
            skill.encode_mean(b)
        })
        .unwrap(),
    );
    let mean_return = {
        let l = skill.relabel(&held_out, &high).unwrap();
        let g = ValidationSet::new(&l).returns(high.gamma());
        g.iter().map(|&x| x as f64).sum::<f64>() / g.len() as f64
    };
    eprintln!(
        "mean held-out return {mean_return:.3}; per-step γ: {fixed:?}; γ^c a step: {wrong:?}"
    );
    let (ok, bad) = (fixed["mc_loss"], wrong["mc_loss"]);
    assert!(
        ok < 0.5 * bad,
        "held-out mean |Q − G| {ok:.3} with the per-step γ, {bad:.3} with γ^c a step"
    );
    assert!(
        fixed["mc_gap"].abs() < 0.1 * mean_return,
        "held-out mean Q − G {:.3} for a mean return of {mean_return:.3}",
        fixed["mc_gap"]
    );
}

/// The high level's actor imitates the label latent weighted by that latent's own advantage
/// (agent-core's skills docs): OPAL's default high-level IQL, on data where the best label is
/// mostly seen in noise windows that spoiled its execution
/// ([`agent_core::testing::label_credit_check`]), puts its mean near that label (share > 0.65
/// of the way; the executed action's advantage leaves it near 0.47).
#[test]
fn the_high_level_actor_weights_its_label_by_the_labels_own_advantage() {
    let cfg = match small().high_config().unwrap() {
        agent_opal::HighConfig::Iql(c) => agent_iql::IqlConfig {
            lr: 3e-3,
            hidden: vec![32, 32],
            steps: 1500,
            ..c
        },
        other => panic!("the default high level is IQL: {other:?}"),
    };
    let make = |d: &dyn BatchSource, seed: u64| -> anyhow::Result<Box<dyn agent_core::Learner>> {
        Ok(Box::new(agent_iql::IqlLearner::new(&cfg, d, seed)?))
    };
    let share = agent_core::testing::label_credit_check(&make, 1500).unwrap();
    eprintln!("share of the way to the best label: {share:.3}");
    assert!(share > 0.65, "share {share:.3}");
}
