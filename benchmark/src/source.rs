//! Where a map comes from: an embedded town by name, or a SUMO network file.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use sim::map::{town, LaneGraph, Town};

/// Loads an embedded town by name.
pub fn embedded_town(name: &str) -> Result<Town> {
    town::load_embedded(name).with_context(|| format!("cannot load town '{name}'"))
}

/// Loads a SUMO `.net.xml` network as a town without fixed routes.
pub fn sumo_town(path: &Path) -> Result<Town> {
    let graph = sim::map::sumo::load_net(path)?;
    Ok(Town {
        graph,
        routes: Vec::new(),
    })
}

/// Loads a town from exactly one of a name or a network file.
pub fn town_from(name: Option<&str>, net: Option<&Path>) -> Result<Town> {
    match (name, net) {
        (Some(n), None) => embedded_town(n),
        (None, Some(p)) => sumo_town(p),
        _ => anyhow::bail!("give exactly one of --town NAME or --net FILE.net.xml"),
    }
}

/// The lane graph of a town, shared.
pub fn shared_graph(t: &Town) -> Arc<LaneGraph> {
    Arc::new(t.graph.clone())
}
