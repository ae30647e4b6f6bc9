//! CQL: the checks every agent runs (`agent_core::testing::check_flat_agent`: the loss falls and
//! the policy finds a* on a tiny dataset, same seed → same weights, save + load → same actions end
//! to end and on cached frozen features, unknown config keys refused), its conservative term
//! against known values, on mostly poor data the rewards beat imitation, and the critics learn
//! the reward as `reward_scale` and `reward_bias` make it.
//! Run: `cargo test --release -p agent-cql`.

use agent_core::testing::{check_flat_agent, flat_learner, tiny_encoder};
use agent_cql::CqlConfig;

fn config() -> CqlConfig {
    CqlConfig {
        policy_lr: 1e-3,
        qf_lr: 1e-3,
        gamma: 0.5,
        cql_n_actions: 4,
        hidden: vec![64, 64],
        steps: 30,
        encoder: tiny_encoder(),
        ..Default::default()
    }
}

/// The four checks of every agent: it learns a* with `cql_diff` falling, same seed → same
/// weights, save + load → same actions, unknown config keys refused.
#[test]
fn common_agent_checks() {
    // CQL's own objective: the conservative gap (weighted by cql_alpha) falls.
    check_flat_agent(config(), config(), "cql_diff", 400).unwrap();
}

/// CORL `_q_loss`: with importance sampling,
/// cat = [q_rand − log(0.5^|A|), q_next − logπ_next, q_curr − logπ_curr],
/// ood = T·logsumexp(cat / T), diff = mean(clamp(ood − q_data)).
#[test]
fn conservative_term_known_values() {
    use agent_core::candle_core::{Device, Tensor};
    let d = Device::Cpu;
    let t = |v: &[f32], c: usize| Tensor::from_vec(v.to_vec(), (v.len() / c, c), &d).unwrap();
    let q_data = Tensor::new(&[0.5f32, 1.0], &d).unwrap();
    let q_rand = t(&[1.0, 0.0, 2.0, 1.0], 2);
    let q_next = t(&[2.0, 1.0, 0.0, 0.5], 2);
    let q_curr = t(&[3.0, -1.0, 1.0, 1.0], 2);
    let lp_next = t(&[0.0, -0.5, 1.0, 0.0], 2);
    let lp_curr = t(&[-1.0, 0.0, 0.5, 2.0], 2);
    let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
    let c = 2.0 * 2f64.ln(); // −|A| log 0.5
    let row0 = lse(&[1.0 + c, 0.0 + c, 2.0, 1.5, 4.0, -1.0]) - 0.5;
    let row1 = lse(&[2.0 + c, 1.0 + c, -1.0, 0.5, 0.5, -1.0]) - 1.0;
    let got = agent_cql::cql_diff(
        &q_data,
        &q_rand,
        &q_next,
        &q_curr,
        &lp_next,
        &lp_curr,
        true,
        1.0,
        (None, None),
    )
    .unwrap()
    .to_scalar::<f32>()
    .unwrap() as f64;
    assert!((got - 0.5 * (row0 + row1)).abs() < 1e-5, "{got}");
    // Clipped from above at 0.1: both rows clip.
    let got = agent_cql::cql_diff(
        &q_data,
        &q_rand,
        &q_next,
        &q_curr,
        &lp_next,
        &lp_curr,
        true,
        1.0,
        (None, Some(0.1)),
    )
    .unwrap()
    .to_scalar::<f32>()
    .unwrap();
    assert!((got - 0.1).abs() < 1e-6);
    // Without importance sampling, temperature 2: T·logsumexp([q_rand, q_data, q_next, q_curr]/T).
    let row0 = 2.0 * lse(&[0.5, 0.0, 0.25, 1.0, 0.5, 1.5, -0.5]) - 0.5;
    let row1 = 2.0 * lse(&[1.0, 0.5, 0.5, 0.0, 0.25, 0.5, 0.5]) - 1.0;
    let got = agent_cql::cql_diff(
        &q_data,
        &q_rand,
        &q_next,
        &q_curr,
        &lp_next,
        &lp_curr,
        false,
        2.0,
        (None, None),
    )
    .unwrap()
    .to_scalar::<f32>()
    .unwrap() as f64;
    assert!((got - 0.5 * (row0 + row1)).abs() < 1e-5, "{got}");
}

/// On mostly poor data (30 % good actions, 70 % their mirror image, rewards that tell them
/// apart) imitation learns the behaviour's mean (BC's test lands there); CQL must use
/// the rewards and end with under half of that error. Fails with the algorithm replaced by
/// BC (checked with the weights or the critic term switched off).
///
/// The conservative weight is 1 here: CQL's penalty lifts Q by about cql_alpha·log of the
/// behaviour density, so at the Gym default of 10 the 70 % mode (−a*) outweighs the reward gap
/// of about 3 and the policy goes there (error 1.44, the mode's 4·E[a*²]): conservatism turns
/// into imitation of the behaviour's mode, as CQL's analysis predicts for large α.
#[test]
fn on_mostly_poor_data_the_rewards_beat_imitation() {
    let make = flat_learner(CqlConfig {
        cql_alpha: 1.0,
        ..config()
    });
    agent_core::testing::check_rewards_beat_imitation(&make, "CQL").unwrap();
}

/// On latent actions (a relabelled source of width 3 whose latents span [−4, 6] in dim 0):
/// the actor's mode and samples stay in the source's box, and the uniform proposal's
/// log-density is −Σ log(hi − lo); 2-d driving actions keep [−1, 1] (|A|·log ½).
#[test]
fn latent_actions_live_in_the_relabelled_box() {
    use agent_core::candle_core::{Device, Tensor};
    use agent_core::{relabel, BatchSource, Learner};
    let data = agent_core::testing::features_task(8).dataset(1, 4, 20);
    let latent = relabel(&data, 3, 0.9, 16, &mut |b| {
        let rows: Vec<f32> = (0..b.len)
            .flat_map(|i| {
                let f = b.obs.features[i * 3 * 8];
                [1.0 + 5.0 * f.tanh(), f, -f]
            })
            .collect();
        Ok(Tensor::from_vec(rows, (b.len, 3), &Device::Cpu)?)
    })
    .unwrap();
    let bounds = latent.action_bounds().unwrap();
    assert_eq!(bounds.len(), 3);
    let cfg = agent_cql::CqlConfig {
        hidden: vec![16, 16],
        steps: 10,
        batch: 16,
        ..Default::default()
    };
    let mut learner = agent_cql::CqlLearner::new(&cfg, &latent, 3).unwrap();
    let mut rng = agent_core::agent_rng(1);
    agent_core::fit(
        &mut learner,
        &latent,
        None,
        &mut rng,
        10,
        16,
        5,
        "t",
        &mut |_| {},
    )
    .unwrap();
    let b = latent.transitions(&(0..latent.len()).collect::<Vec<_>>());
    let f = b.obs.features_tensor(b.len, &Device::Cpu).unwrap();
    let mode = learner.actor().mode(&f).unwrap().to_vec2::<f32>().unwrap();
    for row in &mode {
        for (d, &v) in row.iter().enumerate() {
            assert!(
                v > bounds[d].0 && v < bounds[d].1,
                "dim {d}: {v} outside {:?}",
                bounds[d]
            );
        }
    }
    let want: f64 = -bounds
        .iter()
        .map(|(lo, hi)| ((hi - lo) as f64).ln())
        .sum::<f64>();
    assert!((learner.actor().log_uniform() - want).abs() < 1e-6);
    let flat = agent_cql::CqlLearner::new(&cfg, &data, 3).unwrap();
    assert!((flat.actor().log_uniform() - 2.0 * 0.5f64.ln()).abs() < 1e-12);
    let _ = learner.act(&b.obs, b.len).unwrap();
}

/// `reward_scale` and `reward_bias` are what the critics learn from: with γ = 0 and no
/// conservative term Q(s, a) regresses on the reward alone, so Q of the data's actions ends near
/// the mean of r·scale + bias (here 10·r − 5, CORL's AntMaze setting), and near the mean of r
/// with the defaults.
#[test]
fn the_critics_learn_the_scaled_reward() {
    use agent_core::BatchSource;
    let data = agent_core::testing::features_task(8).dataset(1, 4, 20);
    let all = data.transitions(&(0..data.len()).collect::<Vec<_>>());
    let mean_r = all.rewards.iter().map(|&r| r as f64).sum::<f64>() / all.len as f64;
    let q_data = |reward_scale: f64, reward_bias: f64| {
        let cfg = CqlConfig {
            gamma: 0.0,
            cql_alpha: 0.0,
            reward_scale,
            reward_bias,
            ..config()
        };
        let mut learner = agent_cql::CqlLearner::new(&cfg, &data, 3).unwrap();
        let mut rng = agent_core::agent_rng(2);
        let (last, _) = agent_core::fit(
            &mut learner,
            &data,
            None,
            &mut rng,
            600,
            32,
            100,
            "t",
            &mut |_| {},
        )
        .unwrap();
        last["q_data"]
    };
    let (plain, scaled) = (q_data(1.0, 0.0), q_data(10.0, -5.0));
    let want = 10.0 * mean_r - 5.0;
    assert!(
        (plain - mean_r).abs() < 0.1,
        "q_data {plain} against the mean reward {mean_r}"
    );
    assert!(
        (scaled - want).abs() < 0.5,
        "q_data {scaled} against the mean scaled reward {want}"
    );
}
