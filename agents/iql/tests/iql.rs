//! IQL: the checks every agent runs (`agent_core::testing::check_flat_agent`: the loss falls and
//! the policy finds a* on a tiny dataset, same seed → same weights, save + load → same actions end
//! to end and on cached frozen features, unknown config keys refused), and on mostly poor data the
//! rewards beat imitation.
//! Run: `cargo test --release -p agent-iql`.

use agent_core::testing::{check_flat_agent, flat_learner, tiny_encoder};
use agent_iql::IqlConfig;

fn config() -> IqlConfig {
    IqlConfig {
        lr: 1e-3,
        gamma: 0.5,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

/// The learner of the learning checks: the actor's cosine decay runs over `steps`, so they
/// match the 600 updates of the learning test.
fn learning_config() -> IqlConfig {
    IqlConfig {
        steps: 600,
        ..config()
    }
}

/// The four checks of every agent: it learns a* with `q_loss` falling, same seed → same
/// weights, save + load → same actions, unknown config keys refused.
#[test]
fn common_agent_checks() {
    check_flat_agent(config(), learning_config(), "q_loss", 600).unwrap();
}

/// On mostly poor data (30 % good actions, 70 % their mirror image, rewards that tell them
/// apart) imitation learns the behaviour's mean (BC's test lands there); IQL must use
/// the rewards and end with under half of that error. Fails with the algorithm replaced by
/// BC (checked with the weights or the critic term switched off).
#[test]
fn on_mostly_poor_data_the_rewards_beat_imitation() {
    agent_core::testing::check_rewards_beat_imitation(&flat_learner(learning_config()), "IQL")
        .unwrap();
}

/// The actor's weight (`advantage_of_imitated`): on data where the best action's label is
/// mostly seen in noise windows that spoiled its execution
/// ([`agent_core::testing::label_credit_check`]), weighting each label by its own advantage
/// puts the actor's mean near that action (share > 0.65 of the way, ≈ 0.8 expected); the
/// official weight, the executed action's advantage, credits those labels with the noise's
/// outcome and leaves it between the two labels (< 0.6, ≈ 0.47 expected).
#[test]
fn the_actor_weights_a_label_by_its_own_advantage_when_asked() {
    let run = |own: bool| {
        let cfg = IqlConfig {
            lr: 3e-3,
            hidden: vec![32, 32],
            steps: 1500,
            advantage_of_imitated: own,
            ..Default::default()
        };
        agent_core::testing::label_credit_check(&flat_learner(cfg), 1500).unwrap()
    };
    let (own, executed) = (run(true), run(false));
    eprintln!(
        "share of the way to the best label: own advantage {own:.3}, executed's {executed:.3}"
    );
    assert!(own > 0.65, "own advantage: {own:.3}");
    assert!(executed < 0.6, "executed action's advantage: {executed:.3}");
}
