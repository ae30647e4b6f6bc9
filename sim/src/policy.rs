//! The acting interface shared by the scripted expert and learned agents.
//!
//! Acting and learning are separate: a [`Policy`] only acts (training lives in the agent
//! crates). Each step a policy receives a [`PolicyInput`]: learned agents read the observation
//! only; a scripted planner may also read the privileged world state through
//! [`PolicyInput::privileged`], as CARLA's autopilot and Roach's expert do. The evaluation
//! harness drives every policy the same way, so the expert and the agents are scored alike.

use crate::env::{Action, Env};

/// What a policy sees at one step.
#[derive(Clone, Copy)]
pub struct PolicyInput<'a> {
    env: &'a Env,
}

impl<'a> PolicyInput<'a> {
    /// The input for the current state of `env`.
    pub fn new(env: &'a Env) -> Self {
        Self { env }
    }

    /// The privileged world state: the whole environment. Only scripted planners (the
    /// expert) may read it; learned agents must act on the observation alone.
    pub fn privileged(&self) -> &'a Env {
        self.env
    }
}

/// Something that drives the ego.
pub trait Policy: Send {
    /// A short name for tables and logs.
    fn name(&self) -> &str;
    /// Prepares for a new episode; all randomness inside the policy derives from `seed`.
    fn reset(&mut self, seed: u64);
    /// The action for this step.
    fn act(&mut self, input: &PolicyInput<'_>) -> Action;
    /// What the policy is doing after its last action, for captions (a hierarchical
    /// planner's current skill and its step in it); `None` (the default) for none.
    fn status(&self) -> Option<String> {
        None
    }
}
