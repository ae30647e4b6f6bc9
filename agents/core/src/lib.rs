//! `agent-core`: the learning machinery every planner (BC, MARWIL, CQL, IQL, IRIS, OPAL,
//! HsO-VP) builds on, in candle.
//!
//! - [`algorithm`]: the [`Algorithm`] / [`LearnedPolicy`] traits, typed configs from TOML,
//!   progress and metrics, and [`SimPolicy`] to drive the simulator;
//! - [`data`]: what training reads, [`BatchSource`] (seeded batches of transitions and c-step
//!   windows), with [`InMemoryDataset`];
//! - [`obs`]: observation → tensor (u8 BEV → f32/255, measurement [`Normaliser`]);
//! - [`encoder`]: the fast BEV encoder + measurement MLP → 256-d feature, and its throughput
//!   benchmark;
//! - [`nn`]: seeded parameter builder, linear / MLP / Gaussian / tanh-Gaussian heads, twin
//!   critics (and the GRUs, re-exported);
//! - [`lean`]: candle's dense layer, bias add, grouped broadcast add and ReLU as one-node,
//!   one-pass custom ops with the same bits (candle's backward of them was a third of a CQL
//!   update);
//! - [`gru`]: GRU, bidirectional and stacked GRU, the recurrence as one fused op with its own
//!   backward through time;
//! - [`dist`]: log-probs, KLs, expectile loss, capped exponential advantage weights, TD
//!   targets, Gumbel-softmax;
//! - [`optim`]: Adam (weight decay 0 unless asked), gradient clipping, Polyak targets,
//!   weight digests;
//! - [`alloc`]: the allocator settings that keep freed tensor memory for reuse;
//! - [`rng`]: the seeded generator and noise tensors (candle's CPU generator cannot be seeded);
//! - [`checkpoint`]: safetensors + config JSON;
//! - [`numerics`]: why every matmul gives the same bits on every x86-64 AVX2+FMA machine
//!   (the patched reduction blocking), and the check of this machine's class;
//! - [`features`]: the planners' state input (own encoder end to end, or the `default`
//!   preset's pre-trained frozen encoder and its cached features);
//! - [`filter`]: skill-data filtering (k-means over c-step action vectors, balanced
//!   farthest-point selection);
//! - [`skills`]: the hierarchical planners' machinery: the window loop, relabelled latent
//!   data, the stateful lockstep [`skills::SkillPolicy`];
//! - [`train`]: the shared [`Learner`] loop; [`policy`]: [`FlatPolicy`] (encoder → head);
//!   [`flat`]: [`FlatAlgorithm`], the `Algorithm` plumbing of every flat planner;
//! - [`validation`]: the fixed held-out sample every learner scores at every log step, and
//!   the critics' Monte-Carlo gap;
//! - [`testing`]: small synthetic datasets with a learnable signal, for agents' tests.
//!
//! Determinism contract: the same seed and the same data give bit-identical weights, whatever
//! the thread count and the CPU's cache sizes, on every x86-64 machine with AVX2 + FMA (tested;
//! see [`numerics`]).
#![warn(missing_docs)]

pub mod algorithm;
pub mod alloc;
pub mod checkpoint;
pub mod data;
pub mod dist;
pub mod encoder;
pub mod features;
pub mod filter;
pub mod flat;
pub mod fused;
pub mod gru;
pub mod lean;
pub mod nn;
pub mod numerics;
pub mod obs;
pub mod optim;
pub mod policy;
pub mod rng;
pub mod skills;
pub mod sparse;
pub mod testing;
pub mod train;
pub mod validation;

pub use algorithm::{
    config_from_toml, config_from_toml_str, Algorithm, DataNeeds, FolderStages, HeldOut,
    LearnedPolicy, Metrics, Progress, ProgressFn, SimPolicy, StageStore, Trained, TrainingData,
};
pub use data::window_starts;
pub use data::{
    ActionSource, BatchSource, DataSpec, Episode, InMemoryDataset, StateBatch, StateKind,
    TransitionBatch, WindowBatch, ACTION_DIM,
};
pub use encoder::{encoder_train_throughput, EncoderConfig, PatchLayout, StateEncoder, Throughput};
pub use features::{
    pretrain_featuriser, pretrain_featuriser_validated, pretrain_step_profile, CachedFeatures,
    Featuriser, PretrainConfig, PretrainProfile, StateInput,
};
pub use flat::{flat_algorithm, FlatAgent, FlatAlgorithm, PolicyParts, Schedule};
pub use nn::{
    Activation, BiGru, GaussianHead, Gru, Init, Linear, Mlp, ParamBuilder, StackedGru,
    TanhGaussianHead, TwinQ,
};
pub use obs::{Normaliser, Observation};
pub use optim::{
    clip_grad_norm, cosine_decay_lr, grad_norm, polyak_update, target_copy, weight_digest, Adam,
    AdamConfig,
};
pub use policy::{load_flat_policy, FlatPolicy, HeadFn};
pub use rng::{agent_rng, AgentRng};
pub use skills::{
    embed_windows, fit_windows, relabel, LatentDataset, SkillEmbedding, SkillPolicy, SkillShape,
    WindowLearner, WindowSubset,
};
pub use train::{fit, learner_digest, updates_per_sec, Learner};
pub use validation::{critic_metrics, CriticPrediction, ValidationSet};

/// Re-exports of candle so agent crates use the same versions.
pub use candle_core;
pub use candle_nn;
