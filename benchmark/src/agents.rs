//! The agent registry: every learned planner the leaderboard trains and evaluates.
//!
//! An entry is (name, constructor). The constructor gets the agent's config table — the
//! preset's `[training.common]` overlaid with its `[agents.<name>]` table (see
//! [`crate::preset::Preset::agent_table`]) — and returns the configured [`Algorithm`]; it
//! should parse the table with [`agent_core::config_from_toml`] so unknown keys are rejected.
//! Adding an agent is one dependency line in `benchmark/Cargo.toml` and one line here, e.g.
//!
//! ```text
//! ("bc", agent_bc::algorithm),
//! ```
//!
//! The name is the agent's id in result rows and its key in the paper's tables
//! (see [`crate::tables::paper_row`]: bc, marwil, cql, iql, iris, opal, opal_tran, hsovp_raw,
//! hsovp_wo_bc, hsovp, hsovp_tran). The registry order is the order of training, evaluation
//! and rows.

use agent_core::Algorithm;
use anyhow::Result;

/// Builds an agent from its config table.
pub type AgentFactory = fn(&toml::Table) -> Result<Box<dyn Algorithm>>;

/// The registered agents, in leaderboard order.
pub const AGENTS: &[(&str, AgentFactory)] = &[
    ("bc", agent_bc::algorithm),
    ("marwil", agent_marwil::algorithm),
    ("cql", agent_cql::algorithm),
    ("iql", agent_iql::algorithm),
    ("iris", agent_iris::algorithm),
    ("opal", agent_opal::algorithm),
    ("opal_tran", agent_opal::transfer_algorithm),
    ("hsovp_raw", agent_hsovp::raw_algorithm),
    ("hsovp_wo_bc", agent_hsovp::without_bc_algorithm),
    ("hsovp", agent_hsovp::algorithm),
    ("hsovp_tran", agent_hsovp::transfer_algorithm),
];

/// The registered agent names.
pub fn agent_names() -> Vec<&'static str> {
    AGENTS.iter().map(|(n, _)| *n).collect()
}
