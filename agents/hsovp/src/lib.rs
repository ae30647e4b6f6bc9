//! # HsO-VP: hierarchical skills for offline vehicle planning
//!
//! Paper: "Boosting Offline Reinforcement Learning for Autonomous Driving with Hierarchical
//! Latent Skills" (arXiv 2309.13614; `../shared/paper/hsovp.tex`); algorithms.md §9.
//!
//! Built so far: the skill model of stage 1 ([`model`]: the two-branch VAE with discrete
//! options and continuous skills) on agent-core's skill machinery, and the skill-data filter
//! of stage 0 in `agent_core::filter`. The downstream stages (relabelling, IQL over the
//! skills with the priors' mixture as its initial policy, the decoder's fine-tune) and the
//! four leaderboard rows are not built yet, so the crate is not registered.

pub mod model;

pub use model::{Branches, SkillConfig, SkillLearner, TwoBranchNets};
