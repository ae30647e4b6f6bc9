//! What lies on the drawn route ahead of the ego, read back from a rendered BEV.
//!
//! [`route_hazards`] scans the newest frame of the vehicle, walker and light channels inside
//! the route mask (channel 1, 3.2 m wide) from the ego's front outwards and reports how close
//! the nearest marked pixel of each kind is: a vehicle, a walker, a red or yellow stop line or
//! the stop sign to obey ("stop"), and a green stop line ("go": no hazard, but what tells a
//! wait at a green light, where the expert goes, from a wait with no light at all). It is a function of the raster alone (no
//! simulator state), so a learner may use it as a self-supervised target on any BEV it is
//! given: the encoder's pre-training (`agent_core::features`) predicts it beside the action so
//! that the feature keeps the few pixels that decide a stop (a 2 px stop line whose value is the
//! whole difference between red and green, a walker stepping onto the route), which an action
//! loss averaged over mostly free-driving frames underweights.

use super::{channel, value, BevConfig, CHANNELS};

/// Number of hazard kinds [`route_hazards`] reports.
pub const HAZARD_KINDS: usize = 4;

/// Names of the kinds, in the order of [`route_hazards`]'s values.
pub const HAZARD_NAMES: [&str; HAZARD_KINDS] = ["vehicle", "walker", "stop", "go"];

/// Hazards are looked for from this far ahead of the ego centre [m]: its front bumper (the
/// default ego is 4.9 m long), so that nothing beside or under the ego counts.
pub const HAZARD_FROM_M: f32 = 2.4;

/// The newest frame's channel of each kind.
const KIND_CHANNELS: [usize; HAZARD_KINDS] = [
    channel::VEHICLES + 3,
    channel::WALKERS + 3,
    channel::LIGHTS + 3,
    channel::LIGHTS + 3,
];

/// Whether a pixel value of kind `k` counts: any actor pixel; for "stop" a yellow or red stop
/// line or the stop sign to obey; for "go" a green stop line.
fn is_hazard(kind: usize, v: u8) -> bool {
    match kind {
        2 => v >= value::YELLOW,
        3 => v == value::GREEN,
        _ => v > 0,
    }
}

/// For a BEV of `config` (`bev` = [`CHANNELS`] × size × size, CHW, as rendered): per kind
/// ([`HAZARD_NAMES`]), the proximity in [0, 1] of the nearest hazard pixel inside the route
/// mask ahead of the ego: 1 at [`HAZARD_FROM_M`], falling linearly to 0 at the top edge of the
/// view, and 0 when there is none. Panics if `bev` has the wrong length.
pub fn route_hazards(bev: &[u8], config: BevConfig) -> [f32; HAZARD_KINDS] {
    let n = config.size;
    let px = config.pixels();
    assert_eq!(bev.len(), CHANNELS * px, "a BEV of {n} px");
    let far = config.row_forward(0);
    let route = &bev[channel::ROUTE * px..(channel::ROUTE + 1) * px];
    let mut out = [0.0; HAZARD_KINDS];
    for (k, &c) in KIND_CHANNELS.iter().enumerate() {
        let layer = &bev[c * px..(c + 1) * px];
        // Rows from the ego's front outwards (row 0 is the far edge).
        let hit = (0..n)
            .rev()
            .filter(|&y| config.row_forward(y) >= HAZARD_FROM_M)
            .find(|&y| {
                let row = y * n..(y + 1) * n;
                route[row.clone()]
                    .iter()
                    .zip(&layer[row])
                    .any(|(&r, &v)| r > 0 && is_hazard(k, v))
            });
        if let Some(y) = hit {
            out[k] = (1.0 - (config.row_forward(y) - HAZARD_FROM_M) / (far - HAZARD_FROM_M))
                .clamp(0.0, 1.0);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A blank BEV with the route drawn straight ahead, 2 px wide, over the whole view.
    fn straight_route(config: BevConfig) -> Vec<u8> {
        let n = config.size;
        let mut bev = vec![0u8; CHANNELS * config.pixels()];
        for y in 0..n {
            for x in n / 2 - 1..=n / 2 {
                bev[channel::ROUTE * config.pixels() + y * n + x] = value::ON;
            }
        }
        bev
    }

    /// Sets channel `c` to `v` at the pixel `forward` / `right` metres from the ego.
    fn mark(bev: &mut [u8], config: BevConfig, c: usize, at: (f32, f32), v: u8) {
        let (col, row) = config.pixel_of(at.0, at.1).expect("inside the view");
        bev[c * config.pixels() + row * config.size + col] = v;
    }

    const NOW: usize = 3;

    #[test]
    fn nothing_on_the_route_reads_zero() {
        let config = BevConfig::CPU;
        let mut bev = straight_route(config);
        // A vehicle and a red stop line beside the route, a walker behind the ego.
        mark(
            &mut bev,
            config,
            channel::VEHICLES + NOW,
            (10.0, 5.0),
            value::ON,
        );
        mark(
            &mut bev,
            config,
            channel::LIGHTS + NOW,
            (10.0, 5.0),
            value::RED,
        );
        mark(
            &mut bev,
            config,
            channel::WALKERS + NOW,
            (-3.0, 0.0),
            value::ON,
        );
        assert_eq!(route_hazards(&bev, config), [0.0; HAZARD_KINDS]);
    }

    #[test]
    fn proximity_falls_with_distance_and_takes_the_nearest() {
        let config = BevConfig::CPU;
        let mut bev = straight_route(config);
        let lights = channel::LIGHTS + NOW;
        mark(&mut bev, config, lights, (20.0, 0.0), value::RED);
        mark(&mut bev, config, lights, (8.0, 0.0), value::YELLOW);
        mark(&mut bev, config, lights, (14.0, 0.0), value::GREEN);
        mark(
            &mut bev,
            config,
            channel::WALKERS + NOW,
            (20.0, 0.0),
            value::ON,
        );
        // Older frames do not count.
        mark(&mut bev, config, channel::VEHICLES, (5.0, 0.0), value::ON);
        let h = route_hazards(&bev, config);
        assert_eq!(h[0], 0.0);
        let far = config.row_forward(0);
        let expect = |f: f32| 1.0 - (f - HAZARD_FROM_M) / (far - HAZARD_FROM_M);
        // One pixel is 0.6 m deep at 64 px: within half a pixel of the marked distance.
        let tol = 0.5 / config.px_per_m() / (far - HAZARD_FROM_M);
        assert!((h[1] - expect(20.0)).abs() <= tol, "walker {}", h[1]);
        assert!((h[2] - expect(8.0)).abs() <= tol, "stop {}", h[2]);
        assert!((h[3] - expect(14.0)).abs() <= tol, "go {}", h[3]);
        assert!(h[2] > h[3] && h[3] > h[1]);
    }

    #[test]
    fn at_the_bumper_reads_one_and_under_the_ego_nothing() {
        let config = BevConfig::PAPER;
        let mut bev = straight_route(config);
        let vehicles = channel::VEHICLES + NOW;
        mark(&mut bev, config, vehicles, (1.0, 0.0), value::ON);
        assert_eq!(route_hazards(&bev, config)[0], 0.0);
        mark(
            &mut bev,
            config,
            vehicles,
            (HAZARD_FROM_M + 0.1, 0.0),
            value::ON,
        );
        assert!(route_hazards(&bev, config)[0] > 0.99);
    }
}
