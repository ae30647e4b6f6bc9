//! Dataset contract, normaliser and config tests.

use agent_core::*;

/// Two feature episodes: lengths 5 (timeout) and 3 (terminal); feature = (episode, step).
/// Episode 0 gives no executed actions (so they are its labels); episode 1's executed actions
/// are its labels + 1 (noise injected everywhere).
fn dataset() -> InMemoryDataset {
    let spec = DataSpec {
        state: StateKind::Features { dim: 2 },
        measurement_dim: 1,
    };
    let ep = |e: usize, t: usize, terminal: bool| Episode {
        obs: StateBatch {
            features: (0..=t).flat_map(|k| [e as f32, k as f32]).collect(),
            measurements: (0..=t).map(|k| k as f32).collect(),
            ..Default::default()
        },
        actions: (0..t)
            .flat_map(|k| [k as f32 / 10.0, -(k as f32) / 10.0])
            .collect(),
        executed: if terminal {
            (0..t)
                .flat_map(|k| [k as f32 / 10.0 + 1.0, -(k as f32) / 10.0 + 1.0])
                .collect()
        } else {
            Vec::new()
        },
        rewards: (0..t).map(|k| (10 * e + k) as f32).collect(),
        terminal,
        timeout: !terminal,
    };
    InMemoryDataset::new(spec, vec![ep(0, 5, false), ep(1, 3, true)])
}

#[test]
fn transitions_follow_the_contract() {
    let d = dataset();
    assert_eq!(d.len(), 8);
    assert_eq!(d.episodes(), vec![0..5, 5..8]);
    let b = d.transitions(&[0, 4, 7]);
    // s' of the last step is the real final observation; flags only on last steps.
    assert_eq!(b.obs.features, [0.0, 0.0, 0.0, 4.0, 1.0, 2.0]);
    assert_eq!(b.next_obs.features, [0.0, 1.0, 0.0, 5.0, 1.0, 3.0]);
    assert_eq!(b.terminals, [0.0, 0.0, 1.0]);
    assert_eq!(b.timeouts, [0.0, 1.0, 0.0]);
    assert_eq!(b.rewards, [0.0, 4.0, 12.0]);
    assert_eq!(
        b.actions_tensor(&candle_core::Device::Cpu).unwrap().dims(),
        &[3, 2]
    );
    // Labels and executed actions travel side by side; where none were given they agree.
    assert_eq!(b.actions, [0.0, 0.0, 0.4, -0.4, 0.2, -0.2]);
    assert_eq!(b.executed, [0.0, 0.0, 0.4, -0.4, 1.2, 0.8]);
    let dev = candle_core::Device::Cpu;
    let pick = |s| {
        b.imitated_tensor(s, &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(pick(ActionSource::Label), b.actions);
    assert_eq!(pick(ActionSource::Executed), b.executed);
}

#[test]
fn windows_stay_inside_episodes() {
    let d = dataset();
    // c = 3: 5 − 3 + 1 = 3 windows, then 3 − 3 + 1 = 1.
    assert_eq!(d.num_windows(3), 4);
    assert_eq!(d.num_windows(4), 2);
    assert_eq!(d.num_windows(6), 0);
    let w = d.windows(&[0, 2, 3], 3);
    assert_eq!(w.obs.features.len(), 3 * 3 * 2);
    // Window 2: steps 2..5 of episode 0, next state s_5, timeout.
    assert_eq!(&w.obs.features[6..12], &[0.0, 2.0, 0.0, 3.0, 0.0, 4.0]);
    assert_eq!(&w.next_obs.features[2..4], &[0.0, 5.0]);
    // Window 3: the whole of episode 1, terminal.
    assert_eq!(&w.obs.features[12..14], &[1.0, 0.0]);
    assert_eq!(w.terminals, [0.0, 0.0, 1.0]);
    assert_eq!(w.timeouts, [0.0, 1.0, 0.0]);
    assert_eq!(w.executed.len(), w.actions.len());
    assert_eq!(&w.executed[12..14], &[1.0, 1.0]);
    assert_eq!(&w.actions[12..14], &[0.0, 0.0]);
    // Σ γᵏ r: window 0 rewards (0, 1, 2) with γ = 0.5 → 0 + 0.5 + 0.5.
    assert_eq!(w.discounted_returns(0.5)[0], 1.0);
}

#[test]
fn seeded_sampling_is_reproducible() {
    let d = dataset();
    let a = d.sample_transitions(&mut agent_rng(1), 16);
    let b = d.sample_transitions(&mut agent_rng(1), 16);
    let c = d.sample_transitions(&mut agent_rng(2), 16);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(
        d.sample_windows(&mut agent_rng(1), 4, 3),
        d.sample_windows(&mut agent_rng(1), 4, 3)
    );
}

#[test]
fn normaliser() {
    let n = Normaliser::fit(&[1.0, 10.0, 3.0, 10.0], 2);
    assert_eq!(n.mean, [2.0, 10.0]);
    assert_eq!(n.std[0], 1.0);
    assert_eq!(n.std[1], obs::MIN_STD); // a constant column stays finite
    let t = n
        .tensor(&[3.0, 10.0], 1, &candle_core::Device::Cpu)
        .unwrap();
    assert_eq!(t.to_vec2::<f32>().unwrap(), [[1.0, 0.0]]);
    // Over the dataset's sₜ only (not the final observations): steps 0..5 and 0..3.
    let d = dataset().measurement_normaliser();
    assert!((d.mean[0] - (10.0 + 3.0) / 8.0).abs() < 1e-6);
    let bev = obs::bev_to_tensor(&[0, 255, 51, 0], 1, 2, 2, &candle_core::Device::Cpu).unwrap();
    assert_eq!(
        bev.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        [0.0, 1.0, 0.2, 0.0]
    );
}

#[test]
fn configs_take_defaults_and_reject_unknown_keys() {
    let c: EncoderConfig = config_from_toml_str("size = 192\n").unwrap();
    assert_eq!(
        c,
        EncoderConfig {
            size: 192,
            ..Default::default()
        }
    );
    let err = config_from_toml_str::<EncoderConfig>("size = 192\nwidht = 3\n").unwrap_err();
    assert!(err.to_string().contains("widht"), "{err}");
    let table: toml::Table = toml::from_str("lr = 3e-4").unwrap();
    let a: AdamConfig = config_from_toml(&table).unwrap();
    assert_eq!((a.lr, a.weight_decay), (3e-4, 0.0));
    // Defaults round-trip through TOML.
    let text = toml::to_string(&EncoderConfig::default()).unwrap();
    assert_eq!(
        config_from_toml_str::<EncoderConfig>(&text).unwrap(),
        EncoderConfig::default()
    );
}

/// Windows of c = 3: episode 0 (5 steps) gives 3, episode 1 (3 steps, terminal) gives 1,
/// which ends at the terminal and carries done = 1; none crosses the boundary; the
/// actions-only view equals the windows' actions; relabelled, window j is one transition from
/// its first state to the state c steps later, with the discounted return of its c rewards and
/// its latent as the action.
#[test]
fn windows_relabel_into_latent_transitions() {
    let d = dataset();
    let c = 3;
    assert_eq!(d.num_windows(c), 4);
    assert_eq!(window_starts(&d, c), vec![0, 1, 2, 5]);
    let all: Vec<usize> = (0..4).collect();
    let w = d.windows(&all, c);
    assert_eq!(w.terminals, vec![0.0, 0.0, 0.0, 1.0]);
    assert_eq!(w.timeouts, vec![0.0, 0.0, 1.0, 0.0]);
    assert_eq!(d.window_actions(&all, c), w.actions);
    // Every window's states are of one episode, in step order.
    for j in 0..4 {
        let f = &w.obs.features[j * c * 2..(j + 1) * c * 2];
        assert!(
            f.chunks(2).all(|s| s[0] == f[0]),
            "window {j} crosses episodes"
        );
    }
    let gamma = 0.5f32;
    let mut calls = 0;
    let latent = relabel(&d, c, gamma, 3, &mut |b| {
        calls += 1;
        // A latent that names the window: its first state's (episode, step) and a 1.
        let rows: Vec<f32> = (0..b.len)
            .flat_map(|i| {
                [
                    b.obs.features[i * c * 2],
                    b.obs.features[i * c * 2 + 1],
                    1.0,
                ]
            })
            .collect();
        Ok(candle_core::Tensor::from_vec(
            rows,
            (b.len, 3),
            &candle_core::Device::Cpu,
        )?)
    })
    .unwrap();
    assert_eq!(
        calls, 3,
        "4 windows in chunks of 3, the second (episode 1's, noisy) encoded twice"
    );
    assert_eq!(latent.len(), 4);
    assert_eq!(latent.action_dim(), 3);
    assert_eq!(latent.episodes(), vec![0..3, 3..4]);
    let t = latent.transitions(&[1, 3]);
    assert_eq!(t.obs.features, vec![0.0, 1.0, 1.0, 0.0]);
    assert_eq!(t.next_obs.features, vec![0.0, 4.0, 1.0, 3.0]);
    assert_eq!(t.actions, vec![0.0, 1.0, 1.0, 1.0, 0.0, 1.0]);
    assert_eq!(
        t.actions_tensor(&candle_core::Device::Cpu).unwrap().dims(),
        &[2, 3]
    );
    // Rewards of episode 0 are 0, 1, 2, ...; of episode 1, 10, 11, 12.
    assert_eq!(
        t.rewards,
        vec![
            1.0 + 0.5 * 2.0 + 0.25 * 3.0,
            10.0 + 0.5 * 11.0 + 0.25 * 12.0
        ]
    );
    assert_eq!(t.terminals, vec![0.0, 1.0]);
    assert_eq!(latent.latent_bounds()[1], (0.0, 2.0));
}

/// Relabelled windows carry two latents: `executed`, encoded from the window's executed
/// actions (what produced its return and next state: what a critic scores), and `actions`,
/// encoded from its labels. The encoder is handed a batch whose two action fields agree, so
/// an encoder that reads either (a skill model imitating labels or executed actions) encodes
/// the same actions; windows without noise are encoded once; the latent box covers both.
#[test]
fn relabelling_encodes_the_executed_and_the_label_actions_apart() {
    let d = dataset();
    let c = 3;
    for read_executed in [false, true] {
        let mut calls = 0;
        // The latent is the window's first action, as the encoder reads it.
        let latent = relabel(&d, c, 0.5, 3, &mut |b| {
            calls += 1;
            let a = if read_executed {
                &b.executed
            } else {
                &b.actions
            };
            let rows: Vec<f32> = (0..b.len)
                .flat_map(|i| [a[i * c * 2], a[i * c * 2 + 1]])
                .collect();
            Ok(candle_core::Tensor::from_vec(
                rows,
                (b.len, 2),
                &candle_core::Device::Cpu,
            )?)
        })
        .unwrap();
        // Window 1 is of episode 0 (no noise), window 3 of episode 1 (executed = label + 1).
        let t = latent.transitions(&[1, 3]);
        assert_eq!(
            t.actions,
            vec![0.1, -0.1, 0.0, 0.0],
            "labels ({read_executed})"
        );
        assert_eq!(
            t.executed,
            vec![0.1, -0.1, 1.0, 1.0],
            "executed ({read_executed})"
        );
        assert_eq!(
            calls, 3,
            "chunks [0, 1, 2] (no noise: once) and [3] (twice)"
        );
        assert_eq!(latent.latent_bounds(), vec![(0.0, 1.0), (-0.2, 1.0)]);
    }
}
