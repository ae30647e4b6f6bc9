//! [`DatasetSource`]: agent-core's [`BatchSource`] over recorded [`sim::dataset`] episodes,
//! rendering each batch's BEVs on demand.
//!
//! **Why render per batch.** The episodes are world snapshots (a few hundred bytes a step);
//! the rasters they stand for would be 61 kB a step at 64 px and 553 kB at 192 px. The source
//! keeps only the episodes (moved in, never copied) and renders the frames a batch needs,
//! in parallel on rayon, with one renderer per town whose static layers are shared (`Arc`),
//! so a frame costs tens of microseconds and memory stays at the dataset's size. A rendered
//! frame is bit-identical to what the environment showed live (`sim/tests/suite/dataset.rs`).
//!
//! **Contract** (agent-core `data.rs`, followed exactly and tested against its
//! [`agent_core::InMemoryDataset`]): transitions are indexed episode after episode, step
//! after step; transition i is (sₜ, aₜ = the expert's clean label, rₜ, sₜ₊₁, terminalₜ,
//! timeoutₜ) with sₜ₊₁ the real state after the step (episodes store T + 1 states);
//! windows of c steps have stride 1 and lie inside one episode (an episode of T steps has
//! max(0, T − c + 1) of them), window j's next state is s_{t+c} and its flags those of step
//! t+c−1. Several towns' datasets can be served as one source (episodes in the given order).

use std::ops::Range;
use std::sync::{Arc, Mutex};

use agent_core::{
    BatchSource, DataSpec, StateBatch, StateKind, TransitionBatch, WindowBatch, ACTION_DIM,
};
use rayon::prelude::*;
use sim::bev::{Bev, BevConfig, BevRenderer, Measurements, CHANNELS};
use sim::dataset::{Dataset, Episode};
use sim::map::LaneGraph;

/// Length of the measurement vector.
pub const MEASUREMENT_DIM: usize = 6;

/// One town's part of the source.
struct Part {
    renderer: BevRenderer,
}

/// A [`BatchSource`] over recorded episodes of one or more towns.
pub struct DatasetSource {
    config: BevConfig,
    parts: Vec<Part>,
    /// (part, episode) in transition order.
    episodes: Vec<(usize, Episode)>,
    /// Each episode's route, built once (rendering reads it every frame).
    routes: Vec<sim::geom::Polyline>,
    /// First transition of each episode, and the total at the end.
    starts: Vec<usize>,
    /// Per window length c: the first window of each episode, and the total at the end.
    window_starts: Mutex<Vec<(usize, Arc<Vec<usize>>)>>,
}

impl DatasetSource {
    /// A source over `datasets`, each with the lane graph of its town, rendering at `config`.
    pub fn new(datasets: Vec<(Arc<LaneGraph>, Dataset)>, config: BevConfig) -> Self {
        let mut parts = Vec::new();
        let mut episodes = Vec::new();
        for (graph, ds) in datasets {
            let p = parts.len();
            parts.push(Part {
                renderer: sim::dataset::renderer_for(&graph, config),
            });
            episodes.extend(ds.episodes.into_iter().map(|e| (p, e)));
        }
        let mut starts = vec![0];
        for (_, e) in &episodes {
            debug_assert_eq!(
                e.states.len(),
                e.steps.len() + 1,
                "an episode has T + 1 states"
            );
            starts.push(starts.last().unwrap() + e.steps.len());
        }
        let routes = episodes.iter().map(|(_, e)| e.route_polyline()).collect();
        Self {
            config,
            parts,
            episodes,
            routes,
            starts,
            window_starts: Mutex::new(Vec::new()),
        }
    }

    /// The BEV size served.
    pub fn bev_config(&self) -> BevConfig {
        self.config
    }

    /// Number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Episode `e` (in transition order).
    pub fn episode(&self, e: usize) -> &Episode {
        &self.episodes[e].1
    }

    /// (episode, step) of transition `i`.
    pub fn locate(&self, i: usize) -> (usize, usize) {
        assert!(
            i < self.len(),
            "transition {i} out of range (len {})",
            self.len()
        );
        let e = self.starts.partition_point(|&s| s <= i) - 1;
        (e, i - self.starts[e])
    }

    fn windows_of(&self, c: usize) -> Arc<Vec<usize>> {
        let mut cache = self.window_starts.lock().expect("not poisoned");
        if let Some((_, w)) = cache.iter().find(|(k, _)| *k == c) {
            return w.clone();
        }
        let mut w = vec![0];
        for (_, e) in &self.episodes {
            w.push(w.last().unwrap() + (e.steps.len() + 1).saturating_sub(c));
        }
        let w = Arc::new(w);
        cache.push((c, w.clone()));
        w
    }

    /// (episode, first step) of window `j` of length `c`.
    pub fn window_at(&self, j: usize, c: usize) -> (usize, usize) {
        let w = self.windows_of(c);
        assert!(j < *w.last().unwrap(), "window {j} out of range");
        let e = w.partition_point(|&s| s <= j) - 1;
        (e, j - w[e])
    }

    /// Renders state `k` of episode `e` into `bev` and returns its measurements.
    pub fn render_state(
        &self,
        renderer: &mut BevRenderer,
        e: usize,
        k: usize,
        bev: &mut Bev,
    ) -> [f32; MEASUREMENT_DIM] {
        self.episodes[e]
            .1
            .observation_on(&self.routes[e], k, renderer, bev)
            .to_array()
    }

    /// Renders the states `(episode, state)` in order into a [`StateBatch`], in parallel.
    pub fn render_states(&self, states: &[(usize, usize)]) -> StateBatch {
        let per = CHANNELS * self.config.size * self.config.size;
        let mut bev = vec![0u8; states.len() * per];
        let mut measurements = vec![0f32; states.len() * MEASUREMENT_DIM];
        bev.par_chunks_mut(per.max(1))
            .zip(measurements.par_chunks_mut(MEASUREMENT_DIM))
            .zip(states.par_iter())
            .for_each_init(
                || {
                    (
                        self.parts
                            .iter()
                            .map(|p| p.renderer.clone())
                            .collect::<Vec<_>>(),
                        Bev::new(self.config),
                    )
                },
                |(renderers, frame), ((out, m), &(e, k))| {
                    let part = self.episodes[e].0;
                    m.copy_from_slice(&self.render_state(&mut renderers[part], e, k, frame));
                    out.copy_from_slice(frame.data());
                },
            );
        StateBatch {
            bev,
            features: Vec::new(),
            measurements,
        }
    }

    /// Transitions at `indices`, with sₜ₊₁ rendered only when `next` is set.
    fn transitions_rendering(&self, indices: &[usize], next: bool) -> TransitionBatch {
        let at: Vec<(usize, usize)> = indices.iter().map(|&i| self.locate(i)).collect();
        let obs = self.render_states(&at);
        let next_obs = if next {
            let next: Vec<(usize, usize)> = at.iter().map(|&(e, t)| (e, t + 1)).collect();
            self.render_states(&next)
        } else {
            StateBatch::default()
        };
        let mut b = TransitionBatch {
            len: indices.len(),
            obs,
            next_obs,
            ..Default::default()
        };
        for &(e, t) in &at {
            let s = &self.episodes[e].1.steps[t];
            b.actions.extend_from_slice(&s.label.to_array());
            b.executed.extend_from_slice(&s.executed.to_array());
            b.rewards.push(s.reward);
            b.terminals.push(if s.terminal { 1.0 } else { 0.0 });
            b.timeouts.push(if s.timeout { 1.0 } else { 0.0 });
        }
        b
    }
}

impl BatchSource for DatasetSource {
    fn spec(&self) -> DataSpec {
        DataSpec {
            state: StateKind::Bev {
                channels: CHANNELS,
                size: self.config.size,
            },
            measurement_dim: MEASUREMENT_DIM,
        }
    }

    fn len(&self) -> usize {
        *self.starts.last().unwrap()
    }

    fn episodes(&self) -> Vec<Range<usize>> {
        self.starts.windows(2).map(|w| w[0]..w[1]).collect()
    }

    fn transitions(&self, indices: &[usize]) -> TransitionBatch {
        self.transitions_rendering(indices, true)
    }

    fn transitions_without_next(&self, indices: &[usize]) -> TransitionBatch {
        self.transitions_rendering(indices, false)
    }

    fn num_windows(&self, c: usize) -> usize {
        *self.windows_of(c).last().unwrap()
    }

    fn windows(&self, indices: &[usize], c: usize) -> WindowBatch {
        let at: Vec<(usize, usize)> = indices.iter().map(|&j| self.window_at(j, c)).collect();
        let states: Vec<(usize, usize)> = at
            .iter()
            .flat_map(|&(e, t)| (t..t + c).map(move |k| (e, k)))
            .collect();
        let next: Vec<(usize, usize)> = at.iter().map(|&(e, t)| (e, t + c)).collect();
        let mut b = WindowBatch {
            len: indices.len(),
            steps: c,
            obs: self.render_states(&states),
            next_obs: self.render_states(&next),
            ..Default::default()
        };
        b.actions.reserve(indices.len() * c * ACTION_DIM);
        b.executed.reserve(indices.len() * c * ACTION_DIM);
        for &(e, t) in &at {
            let steps = &self.episodes[e].1.steps[t..t + c];
            for s in steps {
                b.actions.extend_from_slice(&s.label.to_array());
                b.executed.extend_from_slice(&s.executed.to_array());
                b.rewards.push(s.reward);
            }
            let last = &steps[c - 1];
            b.terminals.push(if last.terminal { 1.0 } else { 0.0 });
            b.timeouts.push(if last.timeout { 1.0 } else { 0.0 });
        }
        b
    }

    /// The label actions of the windows, read from the steps: nothing is rendered.
    fn window_actions(&self, indices: &[usize], c: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(indices.len() * c * ACTION_DIM);
        for &j in indices {
            let (e, t) = self.window_at(j, c);
            for s in &self.episodes[e].1.steps[t..t + c] {
                out.extend_from_slice(&s.label.to_array());
            }
        }
        out
    }

    fn all_measurements(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len() * MEASUREMENT_DIM);
        for (_, e) in &self.episodes {
            for s in &e.states[..e.steps.len()] {
                out.extend_from_slice(&Measurements::new(s.control, s.ego, s.velocity).to_array());
            }
        }
        out
    }

    fn rewards(&self) -> Vec<f32> {
        self.episodes
            .iter()
            .flat_map(|(_, e)| e.steps.iter().map(|s| s.reward))
            .collect()
    }
}
