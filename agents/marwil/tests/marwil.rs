//! MARWIL: the checks every agent runs (`agent_core::testing::check_flat_agent`: the loss falls
//! and the policy finds a* on a tiny dataset, same seed → same weights, save + load → same actions
//! end to end and on cached frozen features, unknown config keys refused), its weights, normaliser
//! and returns against known values, and on mostly poor data the rewards beat imitation.
//! Run: `cargo test --release -p agent-marwil`.

use agent_core::testing::{check_flat_agent, flat_learner, tiny_encoder};
use agent_marwil::MarwilConfig;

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

/// The four checks of every agent: it learns a* with `vf_loss` falling, same seed → same
/// weights, save + load → same actions, unknown config keys refused.
#[test]
fn common_agent_checks() {
    check_flat_agent(config(), config(), "vf_loss", 600).unwrap();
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

/// On mostly poor data (30 % good actions, 70 % their mirror image, rewards that tell them
/// apart) imitation learns the behaviour's mean (BC's test lands there); MARWIL must use
/// the rewards and end with under half of that error. Fails with the algorithm replaced by
/// BC (checked with the weights or the critic term switched off).
///
/// The squared-advantage normaliser tracks its data here (ρ = 0.01 from c² = 1): at RLlib's
/// defaults (ρ = 1e-8 from c² = 100) the weights are exp(β·Â/10), nearly flat for this task's
/// advantages of about 3, and MARWIL stays BC (error 0.88 against the imitator's 0.68).
#[test]
fn on_mostly_poor_data_the_rewards_beat_imitation() {
    let make = flat_learner(MarwilConfig {
        moving_average_rate: 0.01,
        moving_average_start: 1.0,
        ..config()
    });
    agent_core::testing::check_rewards_beat_imitation(&make, "MARWIL").unwrap();
}
