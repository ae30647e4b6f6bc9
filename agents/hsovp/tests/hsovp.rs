//! HsO-VP's rows end to end on cached frozen features: the filter keeps the asked share of
//! the skill windows, balanced; the high level starts as the priors' mixture (its action
//! equals the prior's most likely option's mean); every row trains and reloads to the same
//! actions (acting over episode slots is agent-core's `SkillPolicy`, tested with OPAL); the
//! ablations differ where they should (Raw is the priors, w/o BC keeps the stage's decoder,
//! the full row fine-tunes it). Held-out episodes change no bit of a trained row, and every
//! stage reports on them at every log step.
//! Run: `cargo test --release -p agent-hsovp`.

use std::path::Path;

use agent_core::candle_core::Device;
use agent_core::testing::{bev_task, cached_bev_features, skill_task};
use agent_core::{Algorithm, BatchSource, CachedFeatures, Metrics};
use agent_hsovp::{filter_windows, HsoVp, HsoVpConfig, SkillConfig, Variant};

fn small() -> HsoVpConfig {
    HsoVpConfig {
        skill: SkillConfig {
            skill_len: 3,
            options: 3,
            latent_dim: 2,
            gru_hidden: 8,
            hidden: vec![16, 16],
            steps: 20,
            ..Default::default()
        },
        steps: 20,
        bc_steps: 10,
        log_every: 10,
        encoder: agent_core::testing::tiny_encoder(),
        ..Default::default()
    }
}

#[test]
fn the_filter_keeps_half_of_the_windows_balanced() {
    let task = skill_task(8, 10);
    let (data, _) = task.dataset(1, 20, 6);
    let cfg = HsoVpConfig {
        skill: SkillConfig {
            skill_len: 10,
            ..Default::default()
        },
        ..Default::default()
    };
    let s = filter_windows(&data, &cfg, 3).unwrap();
    let n = data.num_windows(10);
    assert_eq!(s.kept.len(), (n as f64 * 0.5).round() as usize);
    assert_eq!(s.sizes_before.iter().sum::<usize>(), n);
    assert_eq!(s.sizes_after.iter().sum::<usize>(), s.kept.len());
    let max = *s.sizes_after.iter().max().unwrap();
    for (b, a) in s.sizes_before.iter().zip(&s.sizes_after) {
        assert!(
            a == b || *a == max || *a + 1 >= max,
            "unbalanced: {:?} → {:?}",
            s.sizes_before,
            s.sizes_after
        );
    }
    assert_eq!(
        s,
        filter_windows(&data, &cfg, 3).unwrap(),
        "same seed, another selection"
    );
}

#[test]
fn every_row_trains_reloads_and_the_ablations_differ() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let task = bev_task();
    let (probe, _) = task.probe(5, 6);
    let obs = task.observations(&probe, 6);
    let mut first = Vec::new();
    for variant in [Variant::Raw, Variant::WithoutBc, Variant::Full] {
        let alg = HsoVp {
            config: small(),
            variant,
        };
        assert_eq!(alg.name(), variant.name());
        let (a, b, _) = agent_core::testing::save_load_actions(&alg, &data, &obs, 4).unwrap();
        assert_eq!(a, b, "{variant:?}: reloaded policy acts differently");
        first.push(a);
    }
    assert_ne!(
        first[0], first[1],
        "w/o BC acts as Raw: the high level did not train"
    );
    assert_ne!(first[1], first[2], "the fine-tune changed nothing");
    // The caption of render names the option the high level took the skill from (K = 3).
    let alg = HsoVp {
        config: small(),
        variant: Variant::Full,
    };
    let mut policy = alg.train(&data, 4, &mut |_| {}).unwrap().policy;
    policy.reset(0);
    policy.act(&obs[0]).unwrap();
    policy.act(&obs[1]).unwrap();
    let status = policy.status().unwrap();
    let first_line = status.lines().next().unwrap();
    let option = first_line
        .strip_prefix("skill 1, step 2/3, option ")
        .unwrap_or_else(|| panic!("{status}"));
    assert!(option.parse::<usize>().unwrap() < 3, "{status}");
    let alg = HsoVp {
        config: small(),
        variant: Variant::Transfer,
    };
    assert!(alg.needs().transfer && alg.needs().skills);
}

/// The mixture actor copied from the priors acts as the priors: z = μ of the most likely
/// option of p(y|s), the option-gated head of p(z|s, y).
#[test]
fn the_high_level_starts_as_the_priors() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let cfg = small();
    let skill = agent_hsovp::SkillLearner::new(&cfg.skill, &data, 3).unwrap();
    let high = cfg.high_config().unwrap();
    let vm = agent_core::candle_nn::VarMap::new();
    let agent_core::StateKind::Features { dim } = data.spec().state else {
        panic!("a feature source")
    };
    let actor = agent_iql::Actor::new(
        &agent_core::ParamBuilder::new(&vm, agent_core::agent_rng(9), &Device::Cpu),
        dim,
        2,
        &high,
    )
    .unwrap();
    for (a, b) in [
        ("prior_trunk.", "actor.trunk."),
        ("prior_option.", "actor.option."),
        ("prior_z.", "actor.heads."),
    ] {
        agent_core::nn::copy_prefixed(skill.weights(), a, &vm, b).unwrap();
    }
    let b = data.transitions(&(0..20).collect::<Vec<_>>());
    let f = b.obs.features_tensor(20, &Device::Cpu).unwrap();
    let p = skill.nets().prior(&f).unwrap();
    let y = agent_core::dist::one_hot_argmax(&p.logits).unwrap();
    let (mu, _) = skill.nets().gate(&p.heads, &y).unwrap();
    let diff = (actor.mean(&f).unwrap() - mu)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    // The option it names is the priors' most likely one.
    let (_, option) = actor.mean_and_component(&f).unwrap();
    assert_eq!(
        option.unwrap().to_vec1::<u32>().unwrap(),
        p.logits.argmax(1).unwrap().to_vec1::<u32>().unwrap()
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

/// The full row (all four trained stages) with held-out episodes (the same frozen encoder's
/// features of other episodes) trains to the same bits, skill model with its fine-tuned
/// decoder and high level, as without them, and acts the same; its history carries the skill
/// model's held-out ELBO terms and action error, the high level's held-out metrics and the
/// fine-tune's held-out NLL at every log step of each (none without held-out data).
#[test]
fn held_out_episodes_change_no_bit_and_every_stage_reports_on_them() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let raw = bev_task().dataset(9, 2, 30);
    let held_out =
        CachedFeatures::build(&raw, data.frozen_encoder().unwrap().clone(), 128).unwrap();
    let mut cfg = small();
    cfg.skill.log_every = 10;
    let alg = HsoVp {
        config: cfg.clone(),
        variant: Variant::Full,
    };
    let plain = alg.train(&data, 11, &mut |_| {}).unwrap();
    let mut phases = Vec::new();
    let validated = alg
        .train_with(&data, Some(&held_out), 11, &mut |p| {
            phases.push((p.phase.clone(), has_val(&p.metrics)))
        })
        .unwrap();
    for phase in ["skills", "high", "decoder_bc"] {
        assert!(
            phases.iter().any(|(p, _)| p == phase),
            "no {phase}: {phases:?}"
        );
    }
    assert!(
        phases.iter().all(|(_, v)| *v),
        "a report without held-out metrics: {phases:?}"
    );

    let root = std::env::temp_dir().join(format!("hsovp-held-out-{}", std::process::id()));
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
    let entries = |key: &str| -> Vec<&Metrics> {
        validated
            .history
            .iter()
            .map(|(_, m)| m)
            .filter(|m| m.contains_key(key))
            .collect()
    };
    let (skill, high, bc) = (
        entries("skill_nll"),
        entries("q_loss"),
        entries("decoder_bc_nll"),
    );
    assert_eq!(
        (skill.len(), high.len(), bc.len()),
        (2, 2, 1),
        "{:?}",
        validated.history
    );
    let s = &cfg.skill;
    for m in &skill {
        for k in [
            "skill_nll",
            "skill_kl_y",
            "skill_kl_z",
            "skill_loss",
            "skill_action_mse",
        ] {
            let val = m.get(&format!("val_{k}")).copied();
            assert!(val.is_some_and(f64::is_finite), "no finite val_{k}: {m:?}");
        }
        assert!(
            m["val_skill_kl_y"] >= -1e-6 && m["val_skill_kl_z"] >= -1e-6,
            "{m:?}"
        );
        let sum =
            m["val_skill_nll"] + s.beta_y * m["val_skill_kl_y"] + s.beta_z * m["val_skill_kl_z"];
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
    for m in &bc {
        for k in ["val_decoder_bc_nll", "val_decoder_bc_action_mse"] {
            assert!(
                m.get(k).is_some_and(|v| v.is_finite()),
                "no finite {k}: {m:?}"
            );
        }
    }
    for k in [
        "val_skill_loss",
        "val_decoder_bc_nll",
        "skill_loss",
        "decoder_bc_action_mse",
    ] {
        assert!(
            validated.metrics.contains_key(k),
            "final metrics lack {k}: {:?}",
            validated.metrics
        );
    }
}

/// Stage 2's window returns discount each step of the window by the per-step γ = 0.99 (the
/// high level's γ^c = 0.99¹⁰ is its bootstrap, one a window): against a hand computation on
/// the skill task, and through the semi-MDP Bellman identity with the Monte-Carlo returns the
/// high level's held-out critic metrics read ([`agent_core::testing::check_window_returns`]).
#[test]
fn window_returns_discount_each_step_by_the_per_step_gamma() {
    let task = skill_task(8, 10);
    let (data, _) = task.dataset(1, 3, 4);
    let mut cfg = small();
    cfg.skill.skill_len = 10;
    cfg.encoder = Default::default();
    let high = cfg.high_config().unwrap();
    assert!((high.gamma - 0.99f64.powi(10)).abs() < 1e-12);
    let skill = agent_hsovp::SkillLearner::new(&cfg.skill, &data, 0).unwrap();
    let latent = agent_hsovp::relabel_windows(&skill, &data, &cfg, &high).unwrap();
    agent_core::testing::check_window_returns(&data, &latent, 10, 0.99, high.gamma).unwrap();
}

/// The high level's actor imitates the label latent weighted by that latent's own advantage
/// (agent-core's skills docs): HsO-VP's default high-level IQL (its mixture actor, acting with
/// the mean of its most likely component), on data where the best label is mostly seen in
/// noise windows that spoiled its execution ([`agent_core::testing::label_credit_check`]),
/// acts near that label (share > 0.65 of the way from the other label).
#[test]
fn the_high_level_actor_weights_its_label_by_the_labels_own_advantage() {
    let cfg = agent_iql::IqlConfig {
        lr: 3e-3,
        hidden: vec![32, 32],
        steps: 1500,
        ..HsoVpConfig::default().high_config().unwrap()
    };
    let make = |d: &dyn BatchSource, seed: u64| -> anyhow::Result<Box<dyn agent_core::Learner>> {
        Ok(Box::new(agent_iql::IqlLearner::new(&cfg, d, seed)?))
    };
    let share = agent_core::testing::label_credit_check(&make, 1500).unwrap();
    eprintln!("share of the way to the best label: {share:.3}");
    assert!(share > 0.65, "share {share:.3}");
}
