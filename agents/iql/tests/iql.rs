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
