//! Iql: the loss falls and the policy finds a* on a tiny dataset, same seed → same weights,
//! save + load → same actions (end to end on rasters and on cached frozen features).

use agent_core::testing::tiny_encoder;
use agent_core::{BatchSource, Learner};
use agent_iql::{Iql, IqlConfig, IqlLearner};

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

fn make(d: &dyn BatchSource, seed: u64) -> anyhow::Result<Box<dyn Learner>> {
    // The actor's cosine decay runs over `steps`: match the 600 updates of the learning test.
    let cfg = IqlConfig {
        steps: 600,
        ..config()
    };
    Ok(Box::new(IqlLearner::new(&cfg, d, seed)?))
}

/// The four checks of every agent: it learns a* with `q_loss` falling, same seed → same
/// weights, save + load → same actions, unknown config keys refused.
#[test]
fn common_agent_checks() {
    agent_core::testing::AgentChecks {
        make: &make,
        algorithm: &Iql { config: config() },
        factory: agent_iql::algorithm,
        good_toml: "lr = 3e-4\nbatch = 32",
        loss: "q_loss",
        learn_steps: 600,
    }
    .run()
    .unwrap();
}

/// On mostly poor data (30 % good actions, 70 % their mirror image, rewards that tell them
/// apart) imitation learns the behaviour's mean (BC's test lands there); IQL must use
/// the rewards and end with under half of that error. Fails with the algorithm replaced by
/// BC (checked with the weights or the critic term switched off).
#[test]
fn on_mostly_poor_data_the_rewards_beat_imitation() {
    agent_core::testing::check_rewards_beat_imitation(&make, "IQL").unwrap();
}
