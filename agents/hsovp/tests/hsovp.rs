//! HsO-VP's rows end to end on cached frozen features: the filter keeps the asked share of
//! the skill windows, balanced; the high level starts as the priors' mixture (its action
//! equals the prior's most likely option's mean); every row trains and reloads to the same
//! actions (acting over episode slots is agent-core's `SkillPolicy`, tested with OPAL); the
//! ablations differ where they should (Raw is the priors, w/o BC keeps the stage's decoder,
//! the full row fine-tunes it).
//! Run: `cargo test --release -p agent-hsovp`.

use agent_core::candle_core::Device;
use agent_core::testing::{bev_task, cached_bev_features, skill_task};
use agent_core::{Algorithm, BatchSource};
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
