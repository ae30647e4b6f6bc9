//! The benchmark: the command line, map pictures and performance measurements.
//!
//! The binary (`cargo run --release -p benchmark -- --help`) is the front door of the project;
//! this library holds what its subcommands do, so that tests can call the same code.

pub mod eval;
pub mod mapdraw;
pub mod perf;
pub mod perf_train;
pub mod policies;
pub mod render;
pub mod source;
