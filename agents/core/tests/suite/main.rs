//! agent-core's integration tests.
//!
//! One test binary for the whole crate (each file below is one module): one link instead of
//! one per file keeps CI's build short. Run one part with a filter, e.g.
//! `cargo test --release -p agent-core --test suite determinism`.

mod data;
mod determinism;
mod features;
mod filter;
mod fuzz;
mod gru;
mod lean;
mod losses;
mod nn;
mod optim;
