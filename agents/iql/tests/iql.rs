//! Iql: the loss falls and the policy finds a* on a tiny dataset, same seed → same weights,
//! save + load → same actions (end to end on rasters and on cached frozen features).

use agent_core::testing::{features_task, learn_check, tiny_encoder};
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

#[test]
fn loss_falls_and_policy_learns_the_target() {
    let task = features_task(16);
    let data = task.dataset(1, 6, 50);
    let r = learn_check(&make, &task, &data, 600, 64, 3).unwrap();
    let (l0, l1) = (r.first["q_loss"], r.last["q_loss"]);
    assert!(l1 < 0.6 * l0, "loss {l0} → {l1}");
    assert!(r.error_after < 0.3 * r.error_before, "{r:?}");
}

#[test]
fn same_seed_same_weights() {
    agent_core::testing::check_same_seed_same_weights(&make).unwrap();
}

#[test]
fn save_load_gives_identical_actions() {
    agent_core::testing::check_save_load(&Iql { config: config() }).unwrap();
}

#[test]
fn config_rejects_unknown_keys() {
    agent_core::testing::check_config_keys(agent_iql::algorithm, "lr = 3e-4\nbatch = 32").unwrap();
}

/// On mostly poor data (30 % good actions, 70 % their mirror image, rewards that tell them
/// apart) imitation learns the behaviour's mean (BC's test lands there); IQL must use
/// the rewards and end with under half of that error. Fails with the algorithm replaced by
/// BC (checked with the weights or the critic term switched off).
#[test]
fn on_mostly_poor_data_the_rewards_beat_imitation() {
    agent_core::testing::check_rewards_beat_imitation(&make, "IQL").unwrap();
}
