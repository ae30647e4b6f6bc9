//! CARLA leaderboard 1.0 scoring of one route, and averaging over routes.
//!
//! Per route: route completion RC (0–100), infraction penalty P = 0.50^walker · 0.60^vehicle ·
//! 0.65^layout · 0.70^red · 0.80^stop · (1 − outside-lanes share), driving score DS = RC · P.
//! Over routes every metric is the plain mean of the per-route values, so the mean DS is *not*
//! mean RC × mean P. Success is Roach's: the route completed with no collision of any kind
//! (red lights and stop signs do not fail it). Infractions per km follow the leaderboard's
//! quirk: the sum over routes of count / km driven on that route, routes with RC = 0 skipped.

use serde::{Deserialize, Serialize};

use crate::infractions::{Infraction, InfractionKind, Progress, Termination};

/// Penalty factor per collision with a walker.
pub const PENALTY_WALKER: f64 = 0.50;
/// Penalty factor per collision with a vehicle.
pub const PENALTY_VEHICLE: f64 = 0.60;
/// Penalty factor per collision with the layout.
pub const PENALTY_LAYOUT: f64 = 0.65;
/// Penalty factor per red-light run.
pub const PENALTY_RED_LIGHT: f64 = 0.70;
/// Penalty factor per stop-sign run.
pub const PENALTY_STOP_SIGN: f64 = 0.80;

/// Infraction counts of one route.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InfractionCounts {
    /// Collisions with walkers.
    pub collision_walker: u32,
    /// Collisions with vehicles.
    pub collision_vehicle: u32,
    /// Collisions with the layout.
    pub collision_layout: u32,
    /// Red lights run.
    pub red_light: u32,
    /// Stop signs run.
    pub stop_sign: u32,
    /// Route deviations (at most one; it ends the route).
    pub route_deviation: u32,
    /// Blocked ends (at most one).
    pub agent_blocked: u32,
    /// Timeouts (at most one).
    pub timeout: u32,
}

impl InfractionCounts {
    /// Counts `events` by kind.
    pub fn from_events(events: &[Infraction]) -> Self {
        let mut c = Self::default();
        for e in events {
            match e.kind {
                InfractionKind::CollisionWalker => c.collision_walker += 1,
                InfractionKind::CollisionVehicle => c.collision_vehicle += 1,
                InfractionKind::CollisionLayout => c.collision_layout += 1,
                InfractionKind::RedLight => c.red_light += 1,
                InfractionKind::StopSign => c.stop_sign += 1,
                InfractionKind::RouteDeviation => c.route_deviation += 1,
                InfractionKind::AgentBlocked => c.agent_blocked += 1,
                InfractionKind::Timeout => c.timeout += 1,
            }
        }
        c
    }

    /// Collisions of any kind.
    pub fn collisions(&self) -> u32 {
        self.collision_walker + self.collision_vehicle + self.collision_layout
    }
}

/// The leaderboard metrics of one route.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RouteScore {
    /// Route completion [%].
    pub route_completion: f64,
    /// Infraction penalty (the product of the factors) [0–1].
    pub infraction_penalty: f64,
    /// Driving score = completion × penalty [%].
    pub driving_score: f64,
    /// Route completed with no collision.
    pub success: bool,
    /// Share of the driven route outside the lanes [0–1].
    pub outside_lanes_share: f64,
    /// Distance driven along the route [m].
    pub driven_m: f64,
    /// Infraction counts.
    pub infractions: InfractionCounts,
}

impl RouteScore {
    /// Scores a route from its final progress, its infraction events and how it ended.
    pub fn new(
        progress: &Progress,
        events: &[Infraction],
        termination: Option<Termination>,
    ) -> Self {
        let rc = if progress.completed || termination == Some(Termination::Completed) {
            100.0
        } else {
            (progress.completion as f64).clamp(0.0, 100.0)
        };
        let counts = InfractionCounts::from_events(events);
        let driven = rc / 100.0 * progress.route_length as f64;
        let outside_share = if driven > 0.0 {
            (progress.outside_lanes_m as f64 / driven).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let penalty = infraction_penalty(&counts, outside_share);
        Self {
            route_completion: rc,
            infraction_penalty: penalty,
            driving_score: (rc * penalty).max(0.0),
            success: rc >= 100.0 && counts.collisions() == 0,
            outside_lanes_share: outside_share,
            driven_m: driven,
            infractions: counts,
        }
    }
}

/// The leaderboard's penalty: the product of the per-event factors and (1 − outside share).
pub fn infraction_penalty(c: &InfractionCounts, outside_share: f64) -> f64 {
    PENALTY_WALKER.powi(c.collision_walker as i32)
        * PENALTY_VEHICLE.powi(c.collision_vehicle as i32)
        * PENALTY_LAYOUT.powi(c.collision_layout as i32)
        * PENALTY_RED_LIGHT.powi(c.red_light as i32)
        * PENALTY_STOP_SIGN.powi(c.stop_sign as i32)
        * (1.0 - outside_share)
}

/// Means over routes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScoreSummary {
    /// Routes averaged.
    pub routes: usize,
    /// Mean driving score [%].
    pub driving_score: f64,
    /// Share of successful routes [%].
    pub success_rate: f64,
    /// Mean route completion [%].
    pub route_completion: f64,
    /// Mean infraction penalty, in percent as the paper reports it ("infraction score") [%].
    pub infraction_score: f64,
    /// Collisions with walkers per km (leaderboard 1.0: sum of per-route rates).
    pub collisions_walker_per_km: f64,
    /// Collisions with vehicles per km.
    pub collisions_vehicle_per_km: f64,
    /// Collisions with the layout per km.
    pub collisions_layout_per_km: f64,
    /// Red lights per km.
    pub red_light_per_km: f64,
    /// Stop signs per km.
    pub stop_sign_per_km: f64,
}

/// Averages per-route scores the leaderboard's way.
pub fn summarise(routes: &[RouteScore]) -> ScoreSummary {
    let n = routes.len();
    if n == 0 {
        return ScoreSummary::default();
    }
    let mean = |f: &dyn Fn(&RouteScore) -> f64| routes.iter().map(f).sum::<f64>() / n as f64;
    let per_km = |f: &dyn Fn(&InfractionCounts) -> u32| {
        routes
            .iter()
            .filter(|r| r.driven_m > 0.0)
            .map(|r| f(&r.infractions) as f64 / (r.driven_m / 1000.0))
            .sum::<f64>()
    };
    ScoreSummary {
        routes: n,
        driving_score: mean(&|r| r.driving_score),
        success_rate: 100.0 * mean(&|r| if r.success { 1.0 } else { 0.0 }),
        route_completion: mean(&|r| r.route_completion),
        infraction_score: 100.0 * mean(&|r| r.infraction_penalty),
        collisions_walker_per_km: per_km(&|c| c.collision_walker),
        collisions_vehicle_per_km: per_km(&|c| c.collision_vehicle),
        collisions_layout_per_km: per_km(&|c| c.collision_layout),
        red_light_per_km: per_km(&|c| c.red_light),
        stop_sign_per_km: per_km(&|c| c.stop_sign),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(kind: InfractionKind) -> Infraction {
        Infraction {
            kind,
            time: 0.0,
            position: [0.0, 0.0],
            other: None,
        }
    }

    fn progress(completion: f32, length: f32, outside: f32) -> Progress {
        Progress {
            completion,
            route_length: length,
            outside_lanes_m: outside,
            completed: completion >= 100.0,
        }
    }

    #[test]
    fn vehicle_collision_and_red_light_at_sixty_percent() {
        let s = RouteScore::new(
            &progress(60.0, 500.0, 0.0),
            &[
                ev(InfractionKind::CollisionVehicle),
                ev(InfractionKind::RedLight),
            ],
            Some(Termination::Blocked),
        );
        assert!((s.driving_score - 25.2).abs() < 1e-9, "{}", s.driving_score);
        assert!((s.infraction_penalty - 0.42).abs() < 1e-12);
        assert!(!s.success);
    }

    #[test]
    fn route_deviation_only_costs_completion() {
        let s = RouteScore::new(
            &progress(37.5, 800.0, 0.0),
            &[ev(InfractionKind::RouteDeviation)],
            Some(Termination::RouteDeviation),
        );
        assert_eq!(s.infraction_penalty, 1.0);
        assert!((s.driving_score - 37.5).abs() < 1e-9);
        assert_eq!(s.infractions.route_deviation, 1);
    }

    #[test]
    fn ten_percent_outside_lanes() {
        let s = RouteScore::new(
            &progress(100.0, 400.0, 40.0),
            &[],
            Some(Termination::Completed),
        );
        assert!((s.outside_lanes_share - 0.1).abs() < 1e-9);
        assert!((s.driving_score - 90.0).abs() < 1e-9);
        assert!(s.success, "leaving the lanes is not a collision");
    }

    #[test]
    fn repeated_events_multiply_and_stop_signs_do_not_fail_success() {
        let s = RouteScore::new(
            &progress(100.0, 300.0, 0.0),
            &[
                ev(InfractionKind::StopSign),
                ev(InfractionKind::StopSign),
                ev(InfractionKind::CollisionWalker),
            ],
            Some(Termination::Completed),
        );
        assert!((s.infraction_penalty - 0.8 * 0.8 * 0.5).abs() < 1e-12);
        assert!(!s.success);
        let s = RouteScore::new(
            &progress(100.0, 300.0, 0.0),
            &[ev(InfractionKind::StopSign)],
            Some(Termination::Completed),
        );
        assert!(s.success);
    }

    #[test]
    fn mean_driving_score_is_per_route_not_product_of_means() {
        let a = RouteScore::new(
            &progress(100.0, 1000.0, 0.0),
            &[ev(InfractionKind::CollisionVehicle)],
            Some(Termination::Completed),
        );
        let b = RouteScore::new(
            &progress(50.0, 1000.0, 0.0),
            &[],
            Some(Termination::Blocked),
        );
        let m = summarise(&[a, b]);
        // Per route: 60 and 50 → 55. Product of means would be 75 × 0.8 = 60.
        assert!((m.driving_score - 55.0).abs() < 1e-9);
        assert!((m.route_completion * m.infraction_score / 100.0 - 60.0).abs() < 1e-9);
        assert_eq!(m.success_rate, 0.0);
        // Per-km: route a drove 1 km with one vehicle collision, route b 0.5 km with none.
        assert!((m.collisions_vehicle_per_km - 1.0).abs() < 1e-9);
    }

    #[test]
    fn infractions_per_km_sum_per_route_rates_and_skip_routes_not_started() {
        // Route a: 0.5 km driven (50 % of 1 km), one vehicle collision and two red lights.
        let a = RouteScore::new(
            &progress(50.0, 1000.0, 0.0),
            &[
                ev(InfractionKind::CollisionVehicle),
                ev(InfractionKind::RedLight),
                ev(InfractionKind::RedLight),
            ],
            Some(Termination::Blocked),
        );
        // Route b: 2 km driven, one vehicle collision and one stop sign.
        let b = RouteScore::new(
            &progress(100.0, 2000.0, 0.0),
            &[
                ev(InfractionKind::CollisionVehicle),
                ev(InfractionKind::StopSign),
            ],
            Some(Termination::Completed),
        );
        // Route c: never moved (RC = 0) yet hit a walker: skipped by the per-km rates.
        let c = RouteScore::new(
            &progress(0.0, 800.0, 0.0),
            &[ev(InfractionKind::CollisionWalker)],
            Some(Termination::Blocked),
        );
        assert_eq!(c.driven_m, 0.0);
        let m = summarise(&[a, b, c]);
        // 1/0.5 + 1/2 = 2.5 per km (the leaderboard 1.0 sum), not 2 / 2.5 km = 0.8.
        assert!((m.collisions_vehicle_per_km - 2.5).abs() < 1e-9);
        assert!((m.red_light_per_km - 4.0).abs() < 1e-9);
        assert!((m.stop_sign_per_km - 0.5).abs() < 1e-9);
        assert_eq!(m.collisions_walker_per_km, 0.0);
        assert_eq!(m.collisions_layout_per_km, 0.0);
        // c still counts in the means: DS = (50·0.6·0.49 + 100·0.6·0.8 + 0) / 3.
        let ds = (50.0 * 0.6 * 0.49 + 100.0 * 0.6 * 0.8) / 3.0;
        assert!((m.driving_score - ds).abs() < 1e-9);
        assert!((m.success_rate - 0.0).abs() < 1e-9);
        assert_eq!(m.routes, 3);
    }

    #[test]
    fn empty_summary_and_completed_flag() {
        assert_eq!(summarise(&[]), ScoreSummary::default());
        // A completed route scores 100 even if the last waypoint index stopped short of it.
        let mut p = progress(99.5, 500.0, 0.0);
        p.completed = true;
        let s = RouteScore::new(&p, &[], Some(Termination::Completed));
        assert_eq!(s.route_completion, 100.0);
        assert!(s.success);
        assert!((s.driven_m - 500.0).abs() < 1e-9);
    }
}
