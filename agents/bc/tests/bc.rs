//! BC: the loss falls and the policy finds a* on a tiny dataset, same seed → same weights,
//! save + load → same actions (end to end on rasters and on cached frozen features).

use agent_bc::{Bc, BcConfig, BcLearner};
use agent_core::testing::{features_task, learn_check, tiny_encoder};
use agent_core::{BatchSource, Learner};

fn config() -> BcConfig {
    BcConfig {
        lr: 1e-3,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

fn make(d: &dyn BatchSource, seed: u64) -> anyhow::Result<Box<dyn Learner>> {
    Ok(Box::new(BcLearner::new(&config(), d, seed)?))
}

#[test]
fn loss_falls_and_policy_learns_the_target() {
    let task = features_task(16);
    let data = task.dataset(1, 6, 50);
    let r = learn_check(&make, &task, &data, 600, 64, 3).unwrap();
    let (l0, l1) = (r.first["loss"], r.last["loss"]);
    assert!(l1 < 0.6 * l0, "loss {l0} → {l1}");
    assert!(r.error_after < 0.3 * r.error_before, "{r:?}");
}

#[test]
fn same_seed_same_weights() {
    agent_core::testing::check_same_seed_same_weights(&make).unwrap();
}

#[test]
fn save_load_gives_identical_actions() {
    agent_core::testing::check_save_load(&Bc { config: config() }).unwrap();
}

#[test]
fn config_rejects_unknown_keys() {
    agent_core::testing::check_config_keys(agent_bc::algorithm, "lr = 3e-4\nbatch = 32").unwrap();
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
    agent_core::testing::check_imitates_poor_data(&make, "BC").unwrap();
}
