//! The benchmark's integration tests: the data source, the evaluation harness, the pipeline,
//! the statistics and the learning curves.
//!
//! One test binary for the whole crate (each file below is one module): one link instead of
//! one per file keeps CI's build short. Run one part with a filter, e.g.
//! `cargo test --release -p benchmark --test suite determinism`.

mod budgets;
mod curves;
mod datasource;
mod eval;
mod fuzz;
mod pipeline;
mod seeds;
mod stats;
