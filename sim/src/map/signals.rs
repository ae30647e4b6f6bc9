//! Fixed-time traffic-light programmes.
//!
//! A light group cycles through its phases; each phase gives one state per link. The state
//! at time `t` is a pure function of `t`, so lights need no mutable state and history frames
//! can be re-evaluated at any past time.

use super::LightGroup;

/// The state of one signal link.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum LightState {
    /// Go.
    Green,
    /// Stop if you can.
    Yellow,
    /// Stop.
    Red,
    /// Signal switched off: behave as an unsignalled junction.
    Off,
}

impl LightState {
    /// Parses one character of a SUMO phase state string (`G`, `g`, `y`, `r`, `u`, `o`, `O`, `s`).
    pub fn from_sumo(c: char) -> Option<Self> {
        match c {
            'G' | 'g' => Some(Self::Green),
            'y' | 'Y' | 'u' => Some(Self::Yellow),
            'r' | 'R' | 's' => Some(Self::Red),
            'o' | 'O' => Some(Self::Off),
            _ => None,
        }
    }

    /// Whether a vehicle must stop before the line (red or yellow).
    pub fn must_stop(self) -> bool {
        matches!(self, Self::Red | Self::Yellow)
    }
}

impl LightGroup {
    /// Cycle length [s].
    pub fn cycle(&self) -> f32 {
        self.phases.iter().map(|p| p.duration).sum()
    }

    /// The index of the active phase at time `t` [s].
    pub fn phase_at(&self, t: f32) -> usize {
        let cycle = self.cycle();
        let mut x = (t + self.offset).rem_euclid(cycle);
        for (i, p) in self.phases.iter().enumerate() {
            if x < p.duration {
                return i;
            }
            x -= p.duration;
        }
        self.phases.len() - 1
    }

    /// The state of link `link` at time `t` [s]; `Off` for a link the programme lacks.
    pub fn state(&self, link: usize, t: f32) -> LightState {
        self.phases[self.phase_at(t)]
            .states
            .get(link)
            .copied()
            .unwrap_or(LightState::Off)
    }
}

#[cfg(test)]
mod tests {
    use super::super::Phase;
    use super::*;

    #[test]
    fn programme_cycles_with_offset() {
        let g = LightGroup {
            name: "x".into(),
            phases: vec![
                Phase {
                    duration: 10.0,
                    states: vec![LightState::Green, LightState::Red],
                },
                Phase {
                    duration: 3.0,
                    states: vec![LightState::Yellow, LightState::Red],
                },
                Phase {
                    duration: 12.0,
                    states: vec![LightState::Red, LightState::Green],
                },
            ],
            offset: 5.0,
        };
        assert_eq!(g.cycle(), 25.0);
        assert_eq!(g.state(0, 0.0), LightState::Green);
        assert_eq!(g.state(0, 5.5), LightState::Yellow);
        assert_eq!(g.state(1, 9.0), LightState::Green);
        assert_eq!(g.state(0, 20.0), LightState::Green);
        assert_eq!(g.state(7, 0.0), LightState::Off);
    }
}
