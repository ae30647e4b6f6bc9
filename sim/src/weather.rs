//! Weathers: how they change physics and behaviour.
//!
//! The bird's-eye view is privileged (it shows the world as it is, not as a camera sees it),
//! so weather here is not visual: it acts through tyre friction and through how background
//! drivers and walkers behave (slower, longer gaps in rain). The names follow CARLA's presets
//! so that scenario descriptions read the same as the paper's.

use serde::{Deserialize, Serialize};

/// A weather preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Weather {
    /// Dry, midday (training).
    ClearNoon,
    /// Wet road, midday (training).
    WetNoon,
    /// Heavy rain, midday (training).
    HardRainNoon,
    /// Dry, low sun (training).
    ClearSunset,
    /// Light rain at sunset (unseen, test).
    SoftRainSunset,
    /// Wet road at sunset (unseen, test).
    WetSunset,
    /// Cloudy, dry, midday (unseen, test).
    CloudyNoon,
    /// Heavy rain at sunset (unseen, test).
    HardRainSunset,
}

/// What a weather does to the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WeatherEffects {
    /// Tyre–road friction coefficient μ [-].
    pub friction: f32,
    /// Background drivers' desired speed as a fraction of the limit [-].
    pub speed_factor: f32,
    /// Multiplier on background drivers' time gap [-].
    pub gap_factor: f32,
    /// Multiplier on walkers' speed [-].
    pub walker_speed_factor: f32,
}

impl Weather {
    /// The four training weathers of the paper.
    pub const TRAINING: [Weather; 4] = [
        Weather::ClearNoon,
        Weather::WetNoon,
        Weather::HardRainNoon,
        Weather::ClearSunset,
    ];
    /// The unseen weathers used in the test town.
    pub const TEST: [Weather; 2] = [Weather::SoftRainSunset, Weather::WetSunset];
    /// Every preset.
    pub const ALL: [Weather; 8] = [
        Weather::ClearNoon,
        Weather::WetNoon,
        Weather::HardRainNoon,
        Weather::ClearSunset,
        Weather::SoftRainSunset,
        Weather::WetSunset,
        Weather::CloudyNoon,
        Weather::HardRainSunset,
    ];

    /// The effects of this weather.
    pub fn effects(self) -> WeatherEffects {
        let (friction, speed_factor, gap_factor, walker_speed_factor) = match self {
            Weather::ClearNoon | Weather::ClearSunset | Weather::CloudyNoon => (1.0, 1.0, 1.0, 1.0),
            Weather::WetNoon | Weather::WetSunset => (0.75, 0.92, 1.2, 1.0),
            Weather::SoftRainSunset => (0.7, 0.9, 1.25, 1.1),
            Weather::HardRainNoon | Weather::HardRainSunset => (0.55, 0.8, 1.5, 1.2),
        };
        WeatherEffects {
            friction,
            speed_factor,
            gap_factor,
            walker_speed_factor,
        }
    }

    /// Parses a CARLA-style name (`ClearNoon`, case-insensitive).
    pub fn parse(name: &str) -> Option<Weather> {
        Self::ALL
            .into_iter()
            .find(|w| format!("{w:?}").eq_ignore_ascii_case(name))
    }
}
