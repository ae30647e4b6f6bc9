//! A town: a lane graph plus its fixed evaluation routes.

use glam::Vec2;

use super::{LaneGraph, Route, RouteError};

/// A fixed evaluation route: where it starts (and facing which way) and where it ends.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteSpec {
    /// Route name, unique in its town.
    pub name: String,
    /// Start point [m].
    pub start: Vec2,
    /// Heading at the start [rad]; picks the lane direction.
    pub start_yaw: f32,
    /// End point [m].
    pub end: Vec2,
}

/// A drivable town.
#[derive(Clone, Debug)]
pub struct Town {
    /// The lane graph.
    pub graph: LaneGraph,
    /// The evaluation routes (empty for imported networks).
    pub routes: Vec<RouteSpec>,
}

impl Town {
    /// Plans route `index` of this town.
    pub fn plan(&self, index: usize) -> Result<Route, RouteError> {
        let r = &self.routes[index];
        self.graph.plan_route(r.start, r.start_yaw, r.end)
    }
}
