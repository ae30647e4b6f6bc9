//! `sim`: a deterministic 2D urban driving simulator.
//!
//! The crate turns maps (our own town specs or SUMO networks) into a lane graph, runs a 10 Hz
//! closed-loop simulation of an ego vehicle among background traffic and walkers on rapier2d,
//! and reports CARLA-leaderboard infraction events. It has no learning code: agents live in
//! their own crates and talk to the simulator through [`env::Env`].

pub mod bev;
pub mod dataset;
pub mod env;
pub mod expert;
#[doc(hidden)]
pub mod fuzzing;
pub mod geom;
pub mod infractions;
pub mod layout;
pub mod map;
pub mod physics;
pub mod reward;
pub mod rng;
pub mod score;
pub mod skip;
pub mod traffic;
pub mod walkers;
pub mod weather;

pub use bev::{Bev, BevConfig, Observation};
pub use env::{Action, Env, ResetResult, Scenario, StepResult};
pub mod pilot;
pub mod policy;
pub mod raster;
