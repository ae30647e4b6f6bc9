//! What training reads: batches of transitions and of c-step windows.
//!
//! The dataset crate (a later issue) owns files, versions and rendering; agents only need
//! [`BatchSource`]. Implement it and every agent trains on it. The contract:
//!
//! - **Transitions** are indexed `0..len()` in a fixed order (episode after episode, step
//!   after step). Transition i is (sₜ, aₜ, rₜ, sₜ₊₁, terminalₜ, timeoutₜ).
//!   - `terminal` = a true absorbing end (collision, route deviation, …): no bootstrap;
//!   - `timeout` = truncation (time limit, route complete): TD targets still bootstrap from
//!     sₜ₊₁, so the TD mask is `1 − terminal` only (official IQL);
//!   - sₜ₊₁ of an episode's last step is the real observation after it, never a copy of sₜ.
//! - **Windows** of c steps (hierarchical agents) lie inside one episode (stride 1, never
//!   across a boundary; episodes shorter than c give none). Window j covers steps
//!   t … t+c−1 of one episode; its next state is s_{t+c}, and its `terminal` / `timeout` are
//!   those of step t+c−1. Since a terminal can only be an episode's last step, no window
//!   holds a terminal before its end: the window that ends at a terminal carries done = 1
//!   and the windows that would run past an episode's end are dropped (their return would
//!   be truncated and their next state missing), so every window return Σγᵗrₜ has c terms.
//!   [`window_starts`] maps windows to their first transition; [`BatchSource::window_actions`]
//!   is the actions-only view.
//! - **States** are either BEV rasters (u8, C·S·S each, channel-major, Roach's layout) or
//!   cached encoder features (f32, F each), plus the raw measurement vector (f32, M each);
//!   [`DataSpec`] says which. Normalise measurements with a [`crate::Normaliser`] fitted by
//!   [`BatchSource::measurement_normaliser`].
//! - Actions are `[steer, accel]` ∈ [−1, 1]² (sim's order), in two kinds: `actions`, the
//!   expert's noise-free label, and `executed`, the action that was applied (perturbed where
//!   noise was injected) and so produced rₜ and sₜ₊₁. Every TD target, Q-value and advantage
//!   is computed for `executed`; what an actor or a BC term imitates is each agent's setting
//!   ([`ActionSource`]). Sources without noise serve the same values in both.
//! - Sampling is seeded: [`BatchSource::sample_transitions`] and
//!   [`BatchSource::sample_windows`] draw indices uniformly with replacement from the caller's
//!   [`AgentRng`], so the same seed gives the same batches.
//!
//! [`InMemoryDataset`] is a complete implementation for tests and small runs.

use std::ops::Range;

use candle_core::{Device, Result, Tensor};

use crate::obs::Normaliser;
use crate::rng::{sample_indices, AgentRng};

/// The action dimension: `[steer, accel]`.
pub const ACTION_DIM: usize = 2;

/// How states are stored.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum StateKind {
    /// BEV rasters of `channels`×`size`×`size` u8.
    Bev {
        /// Channels C.
        channels: usize,
        /// Side S [px].
        size: usize,
    },
    /// Cached features of `dim` f32.
    Features {
        /// Width F.
        dim: usize,
    },
}

/// The shapes a source serves.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DataSpec {
    /// BEV or features.
    pub state: StateKind,
    /// Measurement vector length M.
    pub measurement_dim: usize,
}

impl DataSpec {
    /// Values per state in [`StateBatch::bev`] or [`StateBatch::features`].
    pub fn state_len(&self) -> usize {
        match self.state {
            StateKind::Bev { channels, size } => channels * size * size,
            StateKind::Features { dim } => dim,
        }
    }
}

/// n states, row after row (host memory; convert with the helpers below).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StateBatch {
    /// Rasters, n·C·S·S u8 (empty for feature sources).
    pub bev: Vec<u8>,
    /// Features, n·F f32 (empty for BEV sources).
    pub features: Vec<f32>,
    /// Raw measurements, n·M f32.
    pub measurements: Vec<f32>,
}

impl StateBatch {
    /// Cached features as an (n, F) tensor.
    pub fn features_tensor(&self, n: usize, device: &Device) -> Result<Tensor> {
        let f = self.features.len().checked_div(n).unwrap_or(0);
        Tensor::from_vec(self.features.clone(), (n, f), device)
    }
}

/// Which of a transition's two actions an actor or a behaviour-cloning term imitates (the
/// critics always read the executed one; see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSource {
    /// The expert's noise-free label: what the demonstrator meant.
    #[default]
    Label,
    /// The action that was executed: what produced the reward and the next state.
    Executed,
}

/// A batch of n transitions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransitionBatch {
    /// Batch size n.
    pub len: usize,
    /// sₜ.
    pub obs: StateBatch,
    /// aₜ, the expert's label, n·2.
    pub actions: Vec<f32>,
    /// The executed aₜ (which produced rₜ and sₜ₊₁), n·2.
    pub executed: Vec<f32>,
    /// rₜ, n.
    pub rewards: Vec<f32>,
    /// sₜ₊₁.
    pub next_obs: StateBatch,
    /// 1.0 where sₜ₊₁ is absorbing, n.
    pub terminals: Vec<f32>,
    /// 1.0 where the episode was truncated after this step, n.
    pub timeouts: Vec<f32>,
}

impl TransitionBatch {
    /// The width of an action: 2 for `[steer, accel]`, d_z for a source of latent skills
    /// ([`BatchSource::action_dim`]).
    pub fn action_dim(&self) -> usize {
        self.actions
            .len()
            .checked_div(self.len)
            .unwrap_or(ACTION_DIM)
    }
    /// Label actions as (n, |A|).
    pub fn actions_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.actions.clone(), (self.len, self.action_dim()), device)
    }
    /// Executed actions as (n, |A|): the actions every critic and TD target reads.
    pub fn executed_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.executed.clone(), (self.len, self.action_dim()), device)
    }
    /// The actions an actor imitates, as (n, 2).
    pub fn imitated_tensor(&self, source: ActionSource, device: &Device) -> Result<Tensor> {
        match source {
            ActionSource::Label => self.actions_tensor(device),
            ActionSource::Executed => self.executed_tensor(device),
        }
    }
    /// Rewards as (n, 1).
    pub fn rewards_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.rewards.clone(), (self.len, 1), device)
    }
    /// Terminal flags as (n, 1).
    pub fn terminals_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.terminals.clone(), (self.len, 1), device)
    }
}

/// A batch of n windows of c steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WindowBatch {
    /// Batch size n.
    pub len: usize,
    /// Window length c.
    pub steps: usize,
    /// sₜ … s_{t+c−1}, n·c states (window-major).
    pub obs: StateBatch,
    /// aₜ … a_{t+c−1}, the labels, n·c·2.
    pub actions: Vec<f32>,
    /// The executed aₜ … a_{t+c−1}, n·c·2.
    pub executed: Vec<f32>,
    /// rₜ … r_{t+c−1}, n·c.
    pub rewards: Vec<f32>,
    /// s_{t+c}, n states.
    pub next_obs: StateBatch,
    /// Terminal flag of step t+c−1, n.
    pub terminals: Vec<f32>,
    /// Timeout flag of step t+c−1, n.
    pub timeouts: Vec<f32>,
}

impl WindowBatch {
    /// Actions as (n, c, 2).
    pub fn actions_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(
            self.actions.clone(),
            (self.len, self.steps, ACTION_DIM),
            device,
        )
    }
    /// Σ_{k<c} γᵏ r_{t+k} per window, n (the high level's reward).
    pub fn discounted_returns(&self, gamma: f32) -> Vec<f32> {
        self.rewards
            .chunks(self.steps.max(1))
            .map(|r| r.iter().rev().fold(0.0, |acc, &x| x + gamma * acc))
            .collect()
    }
}

/// A dataset agents can train on (see the module docs for the contract).
pub trait BatchSource: Sync {
    /// Shapes of what it serves.
    fn spec(&self) -> DataSpec;
    /// Number of transitions.
    fn len(&self) -> usize;
    /// Whether there are no transitions.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The transitions of each episode, as index ranges (in order, covering `0..len()`).
    fn episodes(&self) -> Vec<Range<usize>>;
    /// The transitions at `indices`.
    fn transitions(&self, indices: &[usize]) -> TransitionBatch;
    /// Number of c-step windows.
    fn num_windows(&self, c: usize) -> usize;
    /// The c-step windows at `indices` (window indices in `0..num_windows(c)`).
    fn windows(&self, indices: &[usize], c: usize) -> WindowBatch;
    /// Raw measurements of every transition's sₜ (n·M), to fit the normaliser.
    fn all_measurements(&self) -> Vec<f32>;

    /// The reward of every transition, in order. Default: read through
    /// [`BatchSource::transitions_without_next`] in chunks; a source that renders its states
    /// overrides it.
    fn rewards(&self) -> Vec<f32> {
        let all: Vec<usize> = (0..self.len()).collect();
        all.chunks(4096)
            .flat_map(|c| self.transitions_without_next(c).rewards)
            .collect()
    }
    /// Per transition, the discounted Monte-Carlo return Σ_{k ≥ 0} γᵏ r_{t+k} to the end of
    /// its episode (what a critic of the data's actions estimates; see
    /// [`crate::validation`]). Default: from [`BatchSource::rewards`] and
    /// [`BatchSource::episodes`].
    fn monte_carlo_returns(&self, gamma: f64) -> Vec<f32> {
        crate::validation::discounted_returns_to_go(&self.rewards(), &self.episodes(), gamma)
    }

    /// The width of the actions it serves (default: [`ACTION_DIM`]; a source of relabelled
    /// skills serves d_z-dimensional latent actions).
    fn action_dim(&self) -> usize {
        ACTION_DIM
    }
    /// Per action dimension, the box (lo, hi) actions live in; `None`: [−1, 1] (driving
    /// actions). A source of latent skills gives the box of its relabelled latents.
    fn action_bounds(&self) -> Option<Vec<(f32, f32)>> {
        None
    }
    /// The label actions of the c-step windows at `indices`, n·c·|A| (window-major), without
    /// any state: the actions-only view for filtering and clustering. Default: the actions of
    /// [`BatchSource::windows`]; a source that renders its states overrides it.
    fn window_actions(&self, indices: &[usize], c: usize) -> Vec<f32> {
        self.windows(indices, c).actions
    }

    /// As [`BatchSource::transitions`], but `next_obs` may be left empty: for learners that
    /// never read sₜ₊₁ (behaviour cloning, the encoder's pre-training), so that a source that
    /// renders its states renders half as many. Default: [`BatchSource::transitions`].
    fn transitions_without_next(&self, indices: &[usize]) -> TransitionBatch {
        self.transitions(indices)
    }
    /// `batch` transitions drawn uniformly with replacement.
    fn sample_transitions(&self, rng: &mut AgentRng, batch: usize) -> TransitionBatch {
        self.transitions(&sample_indices(rng, self.len(), batch))
    }
    /// `batch` c-step windows drawn uniformly with replacement.
    fn sample_windows(&self, rng: &mut AgentRng, batch: usize, c: usize) -> WindowBatch {
        self.windows(&sample_indices(rng, self.num_windows(c), batch), c)
    }
    /// Mean / std of the measurements over the dataset.
    fn measurement_normaliser(&self) -> Normaliser {
        Normaliser::fit(&self.all_measurements(), self.spec().measurement_dim)
    }
    /// For a feature source: the frozen encoder that made the features (a policy trained on
    /// them runs it at evaluation). `None` for raster sources and bare feature sets.
    fn frozen_encoder(&self) -> Option<&crate::features::Featuriser> {
        None
    }
}

/// The transition index of the first step of every c-step window of `data`, in window order
/// (window j covers transitions `starts[j] .. starts[j] + c`, all in one episode; see the
/// module docs): what relabelling uses to serve a window's first and next state as one
/// transition's.
pub fn window_starts(data: &dyn BatchSource, c: usize) -> Vec<usize> {
    let mut starts = Vec::with_capacity(data.num_windows(c));
    for ep in data.episodes() {
        let n = (ep.len() + 1).saturating_sub(c.max(1));
        starts.extend((0..n).map(|k| ep.start + k));
    }
    starts
}

/// One episode for [`InMemoryDataset`]: T steps and T + 1 observations (the last is the
/// observation after the final step).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Episode {
    /// T + 1 states.
    pub obs: StateBatch,
    /// T label actions, T·2.
    pub actions: Vec<f32>,
    /// T executed actions, T·2; empty means "the same as `actions`" (data without noise).
    pub executed: Vec<f32>,
    /// T rewards.
    pub rewards: Vec<f32>,
    /// Whether the final step was absorbing.
    pub terminal: bool,
    /// Whether the episode was truncated after its final step.
    pub timeout: bool,
}

impl Episode {
    /// Steps T.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    /// Whether it has no steps.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// A [`BatchSource`] held in memory.
#[derive(Clone, Debug)]
pub struct InMemoryDataset {
    spec: DataSpec,
    episodes: Vec<Episode>,
    /// First transition index of each episode, plus the total at the end.
    starts: Vec<usize>,
}

impl InMemoryDataset {
    /// A dataset of `episodes`; panics if an episode's arrays disagree with `spec`.
    pub fn new(spec: DataSpec, episodes: Vec<Episode>) -> Self {
        let mut starts = vec![0];
        for e in &episodes {
            let t = e.len();
            let n_obs = t + 1;
            assert_eq!(e.actions.len(), t * ACTION_DIM, "actions of an episode");
            assert!(
                e.executed.is_empty() || e.executed.len() == t * ACTION_DIM,
                "executed actions of an episode"
            );
            assert_eq!(
                e.obs.measurements.len(),
                n_obs * spec.measurement_dim,
                "measurements of an episode"
            );
            match spec.state {
                StateKind::Bev { .. } => assert_eq!(
                    e.obs.bev.len(),
                    n_obs * spec.state_len(),
                    "rasters of an episode"
                ),
                StateKind::Features { .. } => assert_eq!(
                    e.obs.features.len(),
                    n_obs * spec.state_len(),
                    "features of an episode"
                ),
            }
            starts.push(starts.last().unwrap() + t);
        }
        let episodes = episodes
            .into_iter()
            .map(|mut e| {
                if e.executed.is_empty() {
                    e.executed = e.actions.clone();
                }
                e
            })
            .collect();
        Self {
            spec,
            episodes,
            starts,
        }
    }

    /// The episodes.
    pub fn episodes_ref(&self) -> &[Episode] {
        &self.episodes
    }

    fn locate(&self, i: usize) -> (usize, usize) {
        let e = self.starts.partition_point(|&s| s <= i) - 1;
        (e, i - self.starts[e])
    }

    fn push_state(&self, out: &mut StateBatch, e: usize, row: usize) {
        let ep = &self.episodes[e];
        let l = self.spec.state_len();
        match self.spec.state {
            StateKind::Bev { .. } => out
                .bev
                .extend_from_slice(&ep.obs.bev[row * l..(row + 1) * l]),
            StateKind::Features { .. } => out
                .features
                .extend_from_slice(&ep.obs.features[row * l..(row + 1) * l]),
        }
        let m = self.spec.measurement_dim;
        out.measurements
            .extend_from_slice(&ep.obs.measurements[row * m..(row + 1) * m]);
    }

    /// (episode, first step) of window `j` of length `c`.
    fn window_at(&self, j: usize, c: usize) -> (usize, usize) {
        let mut j = j;
        for (e, ep) in self.episodes.iter().enumerate() {
            let n = (ep.len() + 1).saturating_sub(c);
            if j < n {
                return (e, j);
            }
            j -= n;
        }
        panic!("window index out of range");
    }
}

impl BatchSource for InMemoryDataset {
    fn spec(&self) -> DataSpec {
        self.spec.clone()
    }

    fn len(&self) -> usize {
        *self.starts.last().unwrap()
    }

    fn episodes(&self) -> Vec<Range<usize>> {
        self.starts.windows(2).map(|w| w[0]..w[1]).collect()
    }

    fn transitions(&self, indices: &[usize]) -> TransitionBatch {
        let mut b = TransitionBatch {
            len: indices.len(),
            ..Default::default()
        };
        for &i in indices {
            let (e, t) = self.locate(i);
            let ep = &self.episodes[e];
            let last = t + 1 == ep.len();
            self.push_state(&mut b.obs, e, t);
            self.push_state(&mut b.next_obs, e, t + 1);
            b.actions
                .extend_from_slice(&ep.actions[t * ACTION_DIM..(t + 1) * ACTION_DIM]);
            b.executed
                .extend_from_slice(&ep.executed[t * ACTION_DIM..(t + 1) * ACTION_DIM]);
            b.rewards.push(ep.rewards[t]);
            b.terminals
                .push(if last && ep.terminal { 1.0 } else { 0.0 });
            b.timeouts.push(if last && ep.timeout { 1.0 } else { 0.0 });
        }
        b
    }

    fn num_windows(&self, c: usize) -> usize {
        self.episodes
            .iter()
            .map(|e| (e.len() + 1).saturating_sub(c))
            .sum()
    }

    fn windows(&self, indices: &[usize], c: usize) -> WindowBatch {
        let mut b = WindowBatch {
            len: indices.len(),
            steps: c,
            ..Default::default()
        };
        for &j in indices {
            let (e, t) = self.window_at(j, c);
            let ep = &self.episodes[e];
            for k in t..t + c {
                self.push_state(&mut b.obs, e, k);
            }
            self.push_state(&mut b.next_obs, e, t + c);
            b.actions
                .extend_from_slice(&ep.actions[t * ACTION_DIM..(t + c) * ACTION_DIM]);
            b.executed
                .extend_from_slice(&ep.executed[t * ACTION_DIM..(t + c) * ACTION_DIM]);
            b.rewards.extend_from_slice(&ep.rewards[t..t + c]);
            let last = t + c == ep.len();
            b.terminals
                .push(if last && ep.terminal { 1.0 } else { 0.0 });
            b.timeouts.push(if last && ep.timeout { 1.0 } else { 0.0 });
        }
        b
    }

    fn all_measurements(&self) -> Vec<f32> {
        let m = self.spec.measurement_dim;
        self.episodes
            .iter()
            .flat_map(|e| e.obs.measurements[..e.len() * m].iter().copied())
            .collect()
    }

    fn rewards(&self) -> Vec<f32> {
        self.episodes
            .iter()
            .flat_map(|e| e.rewards.iter().copied())
            .collect()
    }
}
