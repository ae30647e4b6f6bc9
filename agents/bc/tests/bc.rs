//! BC: the checks every agent runs (`agent_core::testing::check_flat_agent`: the loss falls and
//! the policy finds a* on a tiny dataset, same seed → same weights, save + load → same actions end
//! to end and on cached frozen features, unknown config keys refused), its action-weight
//! validation, and on mostly poor data it imitates the behaviour's mean.
//! Run: `cargo test --release -p agent-bc`.

use agent_bc::{BcConfig, BcLearner};
use agent_core::testing::{check_flat_agent, features_task, flat_learner, tiny_encoder};

fn config() -> BcConfig {
    BcConfig {
        lr: 1e-3,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

/// The four checks of every agent: it learns a* with `loss` falling, same seed → same
/// weights, save + load → same actions, unknown config keys refused.
#[test]
fn common_agent_checks() {
    check_flat_agent(config(), config(), "loss", 600).unwrap();
}

#[test]
fn action_weights_need_one_value_per_action_dimension() {
    let task = features_task(16);
    let data = task.dataset(1, 2, 10);
    let cfg = BcConfig {
        action_weights: vec![1.0],
        ..config()
    };
    let err = BcLearner::new(&cfg, &data, 0)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("action_weights: 1 values"), "{err}");
}

/// On mostly poor data (30 % good actions, 70 % their mirror image) BC learns the behaviour's
/// mean, as imitation must: its error stays near the best imitator's. The reward-driven agents
/// run the same check and must beat this by a wide margin.
#[test]
fn on_mostly_poor_data_bc_imitates_the_mean_behaviour() {
    agent_core::testing::check_imitates_poor_data(&flat_learner(config()), "BC").unwrap();
}
