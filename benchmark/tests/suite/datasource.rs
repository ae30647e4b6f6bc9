//! `DatasetSource` follows agent-core's `BatchSource` contract exactly: it serves the same
//! transitions and c-step windows as an `InMemoryDataset` built from fully rendered episodes,
//! windows never cross an episode end, and episodes shorter than c give none.

use std::sync::Arc;

use agent_core::{BatchSource, DataSpec, InMemoryDataset, StateBatch, StateKind};
use benchmark::collect::{collect_episode, ChunkConfig};
use benchmark::datasource::{DatasetSource, MEASUREMENT_DIM};
use benchmark::preset::Preset;
use sim::bev::{BevConfig, CHANNELS};
use sim::dataset::{Dataset, Episode};

/// Episode `e` cut to `t` steps, ending in `terminal` or `timeout`.
fn cut(e: &Episode, t: usize, terminal: bool) -> Episode {
    let mut e = e.clone();
    e.steps.truncate(t);
    e.states.truncate(t + 1);
    for s in &mut e.steps {
        s.terminal = false;
        s.timeout = false;
    }
    let last = e.steps.last_mut().unwrap();
    last.terminal = terminal;
    last.timeout = !terminal;
    e
}

#[test]
fn windows_and_transitions_follow_the_contract() {
    let preset = Preset::named("smoke").unwrap();
    let town = &preset.data.towns[1];
    let mut data = preset.data.clone();
    data.max_episode_steps = 40;
    data.episodes_per_chunk = 2;
    let cfg = ChunkConfig::new(&data, town, 0, preset.max_speed).unwrap();
    let graph = Arc::new(sim::map::town::load_embedded(&town.name).unwrap().graph);
    let a = collect_episode(&graph, &cfg, 0).unwrap();
    let b = collect_episode(&graph, &cfg, 1).unwrap();
    assert_eq!(a.states.len(), a.steps.len() + 1);
    // Lengths 25 (terminal), 10 (= c: one window), 7 (< c: none), 12 (timeout).
    let eps = vec![
        cut(&a, 25, true),
        cut(&b, 10, false),
        cut(&a, 7, false),
        cut(&b, 12, false),
    ];
    let size = 32;
    let src = DatasetSource::new(
        vec![(
            graph.clone(),
            Dataset {
                config: "{}".into(),
                episodes: eps.clone(),
            },
        )],
        BevConfig::new(size),
    );
    // The reference: every state rendered up front into an InMemoryDataset.
    let spec = DataSpec {
        state: StateKind::Bev {
            channels: CHANNELS,
            size,
        },
        measurement_dim: MEASUREMENT_DIM,
    };
    assert_eq!(src.spec(), spec);
    let mut renderer = sim::dataset::renderer_for(&graph, BevConfig::new(size));
    let mem_eps: Vec<agent_core::Episode> = eps
        .iter()
        .map(|e| {
            let mut obs = StateBatch::default();
            for k in 0..e.states.len() {
                let o = e.render(k, &mut renderer);
                obs.bev.extend_from_slice(o.bev.data());
                obs.measurements
                    .extend_from_slice(&o.measurements.to_array());
            }
            let last = e.steps.last().unwrap();
            agent_core::Episode {
                obs,
                actions: e.steps.iter().flat_map(|s| s.label.to_array()).collect(),
                executed: e.steps.iter().flat_map(|s| s.executed.to_array()).collect(),
                rewards: e.steps.iter().map(|s| s.reward).collect(),
                terminal: last.terminal,
                timeout: last.timeout,
            }
        })
        .collect();
    let mem = InMemoryDataset::new(spec, mem_eps);

    assert_eq!(src.len(), 25 + 10 + 7 + 12);
    assert_eq!(src.episodes(), mem.episodes());
    assert_eq!(src.episodes(), vec![0..25, 25..35, 35..42, 42..54]);
    let all: Vec<usize> = (0..src.len()).collect();
    assert_eq!(src.transitions(&all), mem.transitions(&all));
    assert_eq!(src.all_measurements(), mem.all_measurements());
    // Exactly one terminal (the end of the first episode) and flags only at episode ends.
    let t = src.transitions(&all);
    assert_eq!(t.terminals.iter().sum::<f32>(), 1.0);
    assert_eq!(t.terminals[24], 1.0);
    assert_eq!(t.timeouts[34] + t.timeouts[41] + t.timeouts[53], 3.0);

    for c in [1, 3, 10, 12] {
        // Windows per episode: max(0, T − c + 1).
        let expect: usize = [25usize, 10, 7, 12]
            .iter()
            .map(|&n| (n + 1).saturating_sub(c))
            .sum();
        assert_eq!(src.num_windows(c), expect, "c = {c}");
        assert_eq!(src.num_windows(c), mem.num_windows(c), "c = {c}");
        let idx: Vec<usize> = (0..src.num_windows(c)).collect();
        assert_eq!(src.windows(&idx, c), mem.windows(&idx, c), "c = {c}");
        assert_eq!(
            src.window_actions(&idx, c),
            src.windows(&idx, c).actions,
            "the actions-only view, c = {c}"
        );
        // No window crosses an episode end.
        for &j in &idx {
            let (e, t0) = src.window_at(j, c);
            assert!(
                t0 + c <= src.episode(e).steps.len(),
                "window {j} of c = {c} crosses the end of episode {e}"
            );
        }
    }
    // c = 10: episode 1 (10 steps) gives exactly one window, episode 2 (7 steps) none.
    // 16 + 1 + 0 + 3 windows.
    assert_eq!(src.num_windows(10), 20);
    assert_eq!(src.window_at(16, 10), (1, 0));
    assert_eq!(src.window_at(17, 10), (3, 0));
    // Window 15 ends with the terminal step of episode 0: its flag is set, its next state is
    // the real state after it.
    let w = src.windows(&[15], 10);
    assert_eq!(w.terminals, vec![1.0]);
    let after = src.episode(0).render(25, &mut renderer);
    assert_eq!(w.next_obs.bev, after.bev.data());
}
