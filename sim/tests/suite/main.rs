//! The simulator's integration tests.
//!
//! One test binary for the whole crate (each file below is one module): one link instead of
//! one per file keeps CI's build short. Run one part with a filter, e.g.
//! `cargo test --release -p sim --test suite determinism`.

mod bev;
mod criteria;
mod dataset;
mod determinism;
mod env;
mod expert;
mod fuzz;
mod lane_graph;
mod reward;
mod sumo;
mod towns;
mod traffic;
