//! The benchmark: the command line, the leaderboard pipeline, map pictures and performance
//! measurements.
//!
//! The binary (`cargo run --release -p benchmark -- --help`) is the front door of the project;
//! this library holds what its subcommands do, so that tests can call the same code. The
//! pipeline's modules, one job each: [`preset`] (the run's TOML), [`collect`] (expert data),
//! [`datasource`] (batches for training), [`split`] (the held-out validation episodes), [`export`] (arrays for Python), [`agents`] (the
//! registry), [`cache`] (keys, atomic writes), [`leaderboard`] (the stages, shards, merge),
//! [`tables`] (the paper's tables from rows), [`stats`] (IQM, bootstrap intervals and
//! probabilities of improvement from rows), [`charts`] (PNG charts), [`curves`] (learning
//! curves from the training histories), [`budgets`] (where the held-out losses stop improving), [`progress`] (bars on a terminal, lines in a log),
//! [`workers`] (independent runs and jobs side by side, one pool each).

pub mod agents;
pub mod budgets;
pub mod cache;
pub mod charts;
pub mod collect;
pub mod curves;
pub mod datasource;
pub mod eval;
pub mod export;
pub mod leaderboard;
pub mod mapdraw;
pub mod perf;
pub mod perf_train;
pub mod policies;
pub mod preset;
pub mod progress;
pub mod render;
pub mod roles;
pub mod skill_analysis;
pub mod source;
pub mod split;
pub mod stats;
pub mod tables;
pub mod timings;
pub mod workers;
