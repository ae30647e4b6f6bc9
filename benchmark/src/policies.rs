//! The policy registry: every policy the command line can evaluate, by name, in one place.
//!
//! A policy is made fresh for each episode (one per rayon task), so a factory is all the
//! registry keeps. Adding a policy is one line in [`POLICIES`], e.g.
//! `("expert", || Box::new(sim::expert::Expert::default()))`.

use anyhow::Result;
use sim::pilot::RouteFollowerPolicy;
use sim::policy::Policy;

/// Makes a new policy.
pub type PolicyFactory = fn() -> Box<dyn Policy>;

/// The registered policies: (name, factory). The name is the one `--policy` takes.
pub const POLICIES: &[(&str, PolicyFactory)] = &[
    // The scripted expert (privileged state, noise off, its own horizons): the default
    // demonstrator, and the leaderboard's Expert when a preset does not limit its perception.
    ("expert", || Box::new(sim::expert::Expert::default())),
    // Pure pursuit at 8 m/s, blind to traffic, lights and signs: a harness stand-in.
    ("follower", || Box::new(RouteFollowerPolicy::default())),
];

/// The registered policy names, in registry order.
pub fn policy_names() -> Vec<&'static str> {
    POLICIES.iter().map(|(n, _)| *n).collect()
}

/// The factory of policy `name`, or an error that lists the valid names.
pub fn policy_factory(name: &str) -> Result<PolicyFactory> {
    POLICIES
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, f)| *f)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "unknown policy '{name}'; the policies are: {}",
                policy_names().join(", ")
            )
        })
}
