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
mod sparse;
mod validation;

/// The bit patterns of a tensor's values (for tests that compare results bit for bit).
pub(crate) fn bits(t: &agent_core::candle_core::Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}
