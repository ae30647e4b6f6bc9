//! The held-out validation machinery: the fixed sample, the Monte-Carlo returns, the critic
//! and actor metrics against hand computations.

use agent_core::candle_core::{Device, Tensor};
use agent_core::data::{DataSpec, Episode, InMemoryDataset, StateBatch, StateKind};
use agent_core::validation::{
    action_errors, critic_metrics, discounted_returns_to_go, fixed_sample, CriticPrediction,
    ValidationSet,
};
use agent_core::BatchSource;

/// A chain of `len` steps: state t is the feature [t], every step pays `reward`, the last is
/// terminal; the label action of step t is [t/10, −t/10].
fn chain(len: usize, reward: f32) -> InMemoryDataset {
    let spec = DataSpec {
        state: StateKind::Features { dim: 1 },
        measurement_dim: 1,
    };
    let ep = Episode {
        obs: StateBatch {
            features: (0..=len).map(|t| t as f32).collect(),
            measurements: vec![0.0; len + 1],
            ..Default::default()
        },
        actions: (0..len)
            .flat_map(|t| [t as f32 / 10.0, -(t as f32) / 10.0])
            .collect(),
        rewards: vec![reward; len],
        terminal: true,
        ..Default::default()
    };
    InMemoryDataset::new(spec, vec![ep])
}

#[test]
fn the_sample_is_fixed_distinct_sorted_and_capped() {
    let a = fixed_sample(10_000, 1024);
    assert_eq!(
        a,
        fixed_sample(10_000, 1024),
        "a constant seed: the same sample"
    );
    assert_eq!(a.len(), 1024);
    assert!(a.windows(2).all(|w| w[0] < w[1]), "sorted and distinct");
    assert!(*a.last().unwrap() < 10_000);
    assert_eq!(
        fixed_sample(5, 1024),
        vec![0, 1, 2, 3, 4],
        "all of a small source"
    );
    // Not the first indices: spread over the source.
    assert!(
        a[0] < 100 && *a.last().unwrap() > 9_900,
        "{} … {}",
        a[0],
        a.last().unwrap()
    );
}

#[test]
fn monte_carlo_returns_match_the_closed_form_per_episode() {
    let r = [1.0f32, 2.0, 3.0, 10.0, 20.0];
    let g = discounted_returns_to_go(&r, &[0..3, 3..5], 0.5);
    assert_eq!(
        g,
        vec![
            1.0 + 0.5 * (2.0 + 0.5 * 3.0),
            2.0 + 0.5 * 3.0,
            3.0,
            20.0,
            20.0
        ]
    );
    let data = chain(6, 1.0);
    let g = data.monte_carlo_returns(0.9);
    for (t, v) in g.iter().enumerate() {
        let want = (1.0 - 0.9f64.powi((6 - t) as i32)) / (1.0 - 0.9);
        assert!((*v as f64 - want).abs() < 1e-5, "t = {t}: {v} vs {want}");
    }
}

#[test]
fn a_critic_equal_to_the_true_return_has_zero_gap_and_td_error() {
    let gamma = 0.9;
    let len = 40;
    let data = chain(len, 1.0);
    let v = ValidationSet::new(&data);
    // Q(s_t, a_t) = Σ_{k<len−t} γᵏ, read off the state feature t.
    let truth = |t: f32| ((1.0 - 0.9f64.powi(len as i32 - t as i32)) / (1.0 - gamma)) as f32;
    let m = critic_metrics(&v, gamma, &mut |b| {
        let q: Vec<f32> = b.obs.features.iter().map(|&t| truth(t)).collect();
        let target = (0..b.len)
            .map(|i| {
                let boot = (1.0 - b.terminals[i]) * truth(b.next_obs.features[i]);
                b.rewards[i] + gamma as f32 * boot
            })
            .collect();
        Ok(CriticPrediction { q, target })
    })
    .unwrap();
    for k in ["td_error", "mc_gap", "mc_loss"] {
        assert!(
            m[k].abs() < 1e-9,
            "{k} = {} for the true critic: {m:?}",
            m[k]
        );
    }
    // A critic that is 1 too high everywhere: gap +1, |gap| 1, TD error (1 − γ)² (0.01)
    // except at the terminal step, whose target has no bootstrap (error 1).
    let m = critic_metrics(&v, gamma, &mut |b| {
        let q: Vec<f32> = b.obs.features.iter().map(|&t| truth(t) + 1.0).collect();
        let target = (0..b.len)
            .map(|i| {
                let boot = (1.0 - b.terminals[i]) * (truth(b.next_obs.features[i]) + 1.0);
                b.rewards[i] + gamma as f32 * boot
            })
            .collect();
        Ok(CriticPrediction { q, target })
    })
    .unwrap();
    assert!((m["mc_gap"] - 1.0).abs() < 1e-5, "{m:?}");
    assert!((m["mc_loss"] - 1.0).abs() < 1e-5, "{m:?}");
    let td = ((len - 1) as f64 * 0.01 + 1.0) / len as f64;
    assert!(
        (m["td_error"] - td).abs() < 1e-5,
        "{} vs {td}",
        m["td_error"]
    );
}

#[test]
fn action_errors_match_a_hand_computation() {
    // Three states, a constant prediction [0.1, 0.2]: per-dimension squared errors against the
    // labels [t/10, −t/10], t = 0, 1, 2.
    let data = chain(3, 0.0);
    let v = ValidationSet::new(&data);
    let m = action_errors(&v, &[20.0, 1.0], &mut |_, n| {
        Tensor::from_vec([0.1f32, 0.2].repeat(n), (n, 2), &Device::Cpu).map_err(Into::into)
    })
    .unwrap();
    let steer: f64 = [0.0f64, 0.1, 0.2]
        .iter()
        .map(|a| (0.1 - a).powi(2))
        .sum::<f64>()
        / 3.0;
    let accel: f64 = [0.0f64, -0.1, -0.2]
        .iter()
        .map(|a| (0.2 - a).powi(2))
        .sum::<f64>()
        / 3.0;
    assert!((m["action_mse_steer"] - steer).abs() < 1e-6, "{m:?}");
    assert!((m["action_mse_accel"] - accel).abs() < 1e-6, "{m:?}");
    // agent_core::dist::weighted_mse: the mean over transitions and dimensions of w·e².
    let weighted = (20.0 * steer + accel) / 2.0;
    assert!(
        (m["action_loss"] - weighted).abs() < 1e-6,
        "{} vs {weighted}",
        m["action_loss"]
    );
}

#[test]
fn chunked_means_weigh_chunks_by_their_size() {
    // 300 transitions: chunks of 256 and 44; the mean of the state feature is the mean of
    // 0..300 whatever the chunking.
    let data = chain(300, 0.0);
    let v = ValidationSet::new(&data);
    let m = v
        .mean_over_transitions(&mut |b, _| {
            let mean = b.obs.features.iter().map(|&x| x as f64).sum::<f64>() / b.len as f64;
            Ok(agent_core::Metrics::from([("f".to_string(), mean)]))
        })
        .unwrap();
    assert!((m["f"] - 149.5).abs() < 1e-9, "{m:?}");
}
