//! Driving datasets: episodes recorded as world snapshots, re-rendered into observations.
//!
//! **Why snapshots, not pixels.** The paper's data is 540k steps of 15×192×192 `u8` BEVs:
//! 300 GB raw. The BEV is a deterministic function of a few hundred bytes per step (the ego's
//! pose, the boxes near it, the light states, the route), so the file stores exactly those —
//! the world-frame [`Snapshot`] the renderer itself consumes, in exact `f32` bits — and any
//! frame is rendered again on demand at any size. A re-rendered frame is bit-identical to
//! the observation the environment produced live (a test checks it), a step costs about
//! 0.3–0.6 kB, so the paper's data fits in a few hundred MB, and loading is reading one file.
//! Frames are rendered per batch (tens of thousands per second per core at 64 px) rather than
//! held in memory: 540k frames at 64 px would need 33 GB.
//!
//! **File layout** (little-endian, see [`codec`]): magic `DRVSIMDS`, format version, the
//! config that made the data (JSON text), the episodes, then the FNV-1a 64 checksum of all
//! preceding bytes and the end magic `DSEND\0\0\0`. A file is written to a temporary name and
//! renamed into place, so a killed run never leaves a file under the final name; a partial,
//! corrupt or foreign file is refused with an error that says which of these it is. Behind a
//! valid checksum the content is still checked (a writer bug or a crafted file): counts must
//! fit in what is left of the file, positions must be finite and within the maps' range,
//! every other value finite, sizes non-negative, an episode must have one state more than
//! steps and a route of two distinct points at least, route indices must lie on the route,
//! and nothing may follow the last episode; the error names the episode, state or step and
//! the field, with the byte offset.
//!
//! **Indexing.** Episode `e` has `states.len() = actions.len() + 1` states: state `k` is the
//! world before action `k`, the last state the world after the last action. Transition `k`
//! is (obs_k, action_k, reward_k, obs_{k+1}, terminal_k, timeout_k).

pub mod codec;
pub mod record;

use std::path::Path;

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::bev::history::{ActorBox, LightMark, Snapshot};
use crate::bev::{Bev, BevConfig, BevRenderer, Measurements, Observation};
use crate::env::Action;
use crate::geom::{Polyline, Pose};
use crate::physics::Control;
use crate::rng::Digest;
use codec::{Reader, Truncated, Writer};

/// Current file format version. 2: data episodes end at their first failure (collision,
/// red-light or stop-sign run) with Roach's terminal reward, and the expert drives at the
/// reward's desired speed; version-1 files hold data of other semantics and are refused.
pub const FORMAT_VERSION: u32 = 2;
const MAGIC: &[u8; 8] = b"DRVSIMDS";
const END_MAGIC: &[u8; 8] = b"DSEND\0\0\0";

/// Why a dataset file was refused.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The file could not be read or written.
    #[error("{file}: {what}")]
    Io {
        /// The file.
        file: String,
        /// What failed.
        what: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// Not a dataset file at all.
    #[error("{file}: not a dataset file (it does not start with the dataset magic bytes)")]
    NotADataset {
        /// The file.
        file: String,
    },
    /// Written by another format version.
    #[error("{file}: dataset format version {found}, but this build reads version {expected}; collect the data again")]
    Version {
        /// The file.
        file: String,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// The file ends early (a killed or interrupted write, or a cut copy).
    #[error("{file}: truncated: {size} bytes, it ends before {what}")]
    Truncated {
        /// The file.
        file: String,
        /// File size.
        size: usize,
        /// What is missing.
        what: String,
    },
    /// Well-framed content that is wrong: an episode whose parts disagree, a value that is not
    /// finite or out of range, a flag of an unknown value, bytes after the last episode.
    #[error("{file}: invalid data at byte {offset}: {what}: {problem}")]
    Invalid {
        /// The file.
        file: String,
        /// Where in the file.
        offset: usize,
        /// The element, e.g. `episode 2, state 17, vehicle 3`.
        what: String,
        /// What is wrong with it.
        problem: String,
    },
    /// The content does not match its checksum.
    #[error("{file}: corrupt: checksum {found:016x} does not match the recorded {expected:016x}")]
    Corrupt {
        /// The file.
        file: String,
        /// Recorded checksum.
        expected: u64,
        /// Checksum of the content.
        found: u64,
    },
    /// A well-formed file made by another configuration than the one asked for.
    #[error("{file}: made by another configuration (config digest {found:016x}, expected {expected:016x})")]
    ConfigMismatch {
        /// The file.
        file: String,
        /// Digest of the expected config.
        expected: u64,
        /// Digest of the file's config.
        found: u64,
    },
}

/// The world before one action: what the observation is rendered from.
#[derive(Clone, Debug, PartialEq)]
pub struct State {
    /// Ego pose.
    pub ego: Pose,
    /// Ego world velocity [m/s].
    pub velocity: Vec2,
    /// The control applied in the previous step (the measurement vector reads it back).
    pub control: Control,
    /// Furthest passed route waypoint.
    pub route_index: u32,
    /// The world-frame boxes, lights and stop sign the BEV draws.
    pub snapshot: Snapshot,
}

/// One action and its outcome.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The expert's clean action: the training label.
    pub label: Action,
    /// The action executed (differs from the label where noise was injected).
    pub executed: Action,
    /// Reward of the step.
    pub reward: f32,
    /// The episode ended by a terminal condition after this step.
    pub terminal: bool,
    /// The episode was cut by a time limit after this step (not a terminal state).
    pub timeout: bool,
    /// Bit `k` set when an infraction of kind `k` (the order of
    /// [`crate::infractions::InfractionKind`]) happened in this step.
    pub infractions: u8,
}

/// Where an episode was driven.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Town name.
    pub town: String,
    /// Route label (the town route's name or index, or "random").
    pub route: String,
    /// Weather name.
    pub weather: String,
    /// Episode seed.
    pub seed: u64,
    /// Why it ended ("completed", "blocked", …).
    pub termination: String,
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Where and how it was driven.
    pub meta: EpisodeMeta,
    /// The route's 1 m polyline (the route channel is drawn from it).
    pub route: Vec<Vec2>,
    /// `steps.len() + 1` states.
    pub states: Vec<State>,
    /// The actions and their outcomes.
    pub steps: Vec<Step>,
}

/// A dataset: the config that made it and its episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// The collection config, as JSON text (kept verbatim, digested for cache checks).
    pub config: String,
    /// Episodes in collection order.
    pub episodes: Vec<Episode>,
}

/// Digest of a config text (for matching datasets to the config that should have made them).
pub fn config_digest(config: &str) -> u64 {
    let mut d = Digest::default();
    d.bytes(config.as_bytes());
    d.0
}

impl Dataset {
    /// Number of transitions.
    pub fn transitions(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// Encodes the dataset into the file format.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::default();
        w.bytes(MAGIC);
        w.u32(FORMAT_VERSION);
        w.str(&self.config);
        w.u32(self.episodes.len() as u32);
        for e in &self.episodes {
            write_episode(&mut w, e);
        }
        let mut d = Digest::default();
        d.bytes(&w.buf);
        w.u64(d.0);
        w.bytes(END_MAGIC);
        w.buf
    }

    /// Decodes a dataset, checking magic, version, completeness and checksum in that order.
    pub fn from_bytes(data: &[u8], file: &str) -> Result<Self, DatasetError> {
        let truncated = |what: &str| DatasetError::Truncated {
            file: file.into(),
            size: data.len(),
            what: what.into(),
        };
        if data.len() < MAGIC.len() {
            return Err(if MAGIC.starts_with(data) {
                truncated("the header")
            } else {
                DatasetError::NotADataset { file: file.into() }
            });
        }
        if &data[..8] != MAGIC {
            return Err(DatasetError::NotADataset { file: file.into() });
        }
        if data.len() < 12 {
            return Err(truncated("the version"));
        }
        let version = u32::from_le_bytes([data[8], data[9], data[10], data[11]]);
        if version != FORMAT_VERSION {
            return Err(DatasetError::Version {
                file: file.into(),
                found: version,
                expected: FORMAT_VERSION,
            });
        }
        if data.len() < 12 + 16 || &data[data.len() - 8..] != END_MAGIC {
            return Err(truncated("its end marker (the write did not finish)"));
        }
        let body = &data[..data.len() - 16];
        let expected = u64::from_le_bytes(
            data[data.len() - 16..data.len() - 8]
                .try_into()
                .expect("8 bytes"),
        );
        let mut d = Digest::default();
        d.bytes(body);
        if d.0 != expected {
            return Err(DatasetError::Corrupt {
                file: file.into(),
                expected,
                found: d.0,
            });
        }
        let mut r = Reader::new(&body[12..]);
        let parse = |r: &mut Reader| -> Result<Dataset, Fault> {
            let config = r.str().within(|| "the config".into())?;
            let n = r.count(16).within(|| "the episode count".into())?;
            let mut episodes = Vec::with_capacity(n);
            for e in 0..n {
                episodes.push(read_episode(r).within(|| format!("episode {e}"))?);
            }
            let left = body.len() - 12 - r.offset();
            if left > 0 {
                return Err(Fault::bad(
                    r.offset(),
                    format!("{left} unread bytes after the last episode"),
                )
                .within_("the end of the episodes".into()));
            }
            Ok(Dataset { config, episodes })
        };
        parse(&mut r).map_err(|f| {
            let what = f.what.join(", ");
            match f.needed {
                Some(needed) => truncated(&format!(
                    "{what} (at byte {}, {needed} more bytes needed)",
                    f.at + 12
                )),
                None => DatasetError::Invalid {
                    file: file.into(),
                    offset: f.at + 12,
                    what,
                    problem: f.problem,
                },
            }
        })
    }

    /// Writes the dataset atomically: to a temporary file beside `path`, then renamed.
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let file = path.display().to_string();
        let io = |what: &str| {
            let what = what.to_string();
            let file = file.clone();
            move |source| DatasetError::Io { file, what, source }
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io("cannot create its folder"))?;
        }
        let tmp = path.with_extension(format!("partial-{}", std::process::id()));
        std::fs::write(&tmp, self.to_bytes()).map_err(io("cannot write the temporary file"))?;
        std::fs::rename(&tmp, path).map_err(io("cannot move the finished file into place"))?;
        Ok(())
    }

    /// Reads a dataset file.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let file = path.display().to_string();
        let data = std::fs::read(path).map_err(|source| DatasetError::Io {
            file: file.clone(),
            what: "cannot read the file".into(),
            source,
        })?;
        Self::from_bytes(&data, &file)
    }

    /// Reads a dataset file and checks it was made by `config`.
    pub fn load_matching(path: &Path, config: &str) -> Result<Self, DatasetError> {
        let d = Self::load(path)?;
        let (expected, found) = (config_digest(config), config_digest(&d.config));
        if expected != found {
            return Err(DatasetError::ConfigMismatch {
                file: path.display().to_string(),
                expected,
                found,
            });
        }
        Ok(d)
    }
}

impl Episode {
    /// The observation of state `k`, rendered with `renderer` (whose town must be this
    /// episode's): the state's snapshot and the ones at t−5, t−10, t−15 steps (the oldest
    /// repeated near the episode start), as the environment rendered it live.
    pub fn observation(&self, k: usize, renderer: &mut BevRenderer, out: &mut Bev) -> Measurements {
        self.observation_on(&self.route_polyline(), k, renderer, out)
    }

    /// The recorded route as a polyline (build it once per episode for
    /// [`Episode::observation_on`]).
    pub fn route_polyline(&self) -> Polyline {
        Polyline::new(self.route.clone()).expect("a recorded route is a valid polyline")
    }

    /// [`Episode::observation`] with the episode's route polyline built by the caller
    /// ([`Episode::route_polyline`]), so that rendering many states of one episode does not
    /// rebuild it each time.
    ///
    /// The history ring gets the 16 snapshots up to state `k` as the live environment pushed
    /// them, but only the four that the BEV draws ([`crate::bev::HISTORY_INDICES`], clamped
    /// to the first state) are copied in; the others are left empty, which the renderer never
    /// reads. The frame is bit-identical to the live one (`sim/tests/suite/dataset.rs`).
    pub fn observation_on(
        &self,
        route: &Polyline,
        k: usize,
        renderer: &mut BevRenderer,
        out: &mut Bev,
    ) -> Measurements {
        let s = &self.states[k];
        renderer.reset();
        let first = k.saturating_sub(HISTORY_SPAN - 1);
        let drawn = crate::bev::HISTORY_INDICES.map(|pos| {
            let back = ((-pos) as usize).min(k - first + 1) - 1;
            k - back
        });
        for j in first..=k {
            let slot = renderer.push();
            if drawn.contains(&j) {
                slot.copy_from(&self.states[j].snapshot);
            }
        }
        renderer.render(s.ego, route, s.route_index as usize, out);
        Measurements::new(s.control, s.ego, s.velocity)
    }

    /// The observation of state `k` as a new [`Observation`] of size `config`.
    pub fn render(&self, k: usize, renderer: &mut BevRenderer) -> Observation {
        let mut bev = Bev::new(renderer.config());
        let measurements = self.observation(k, renderer, &mut bev);
        Observation { bev, measurements }
    }
}

/// How many snapshots up to a state its observation reads: the oldest history index.
const HISTORY_SPAN: usize = -crate::bev::HISTORY_INDICES[0] as usize;

/// A renderer for datasets of `map` at `config`.
pub fn renderer_for(map: &std::sync::Arc<crate::map::LaneGraph>, config: BevConfig) -> BevRenderer {
    BevRenderer::new(map, config)
}

/// Why parsing stopped: the data ended early (`needed` bytes more at `at`) or a value is
/// wrong (`problem`), inside the elements `what` (outermost first).
#[derive(Debug)]
struct Fault {
    at: usize,
    needed: Option<usize>,
    problem: String,
    what: Vec<String>,
}

impl Fault {
    fn bad(at: usize, problem: impl Into<String>) -> Self {
        Self {
            at,
            needed: None,
            problem: problem.into(),
            what: Vec::new(),
        }
    }

    fn within_(mut self, what: String) -> Self {
        self.what.insert(0, what);
        self
    }
}

impl From<Truncated> for Fault {
    fn from(t: Truncated) -> Self {
        Self {
            at: t.offset,
            needed: Some(t.needed),
            problem: String::new(),
            what: Vec::new(),
        }
    }
}

/// Names the element a fault happened in.
trait Within<T> {
    fn within(self, what: impl FnOnce() -> String) -> Result<T, Fault>;
}

impl<T, E: Into<Fault>> Within<T> for Result<T, E> {
    fn within(self, what: impl FnOnce() -> String) -> Result<T, Fault> {
        self.map_err(|e| e.into().within_(what()))
    }
}

/// A finite `f32`.
fn finite(r: &mut Reader) -> Result<f32, Fault> {
    let at = r.offset();
    let x = r.f32()?;
    if x.is_finite() {
        Ok(x)
    } else {
        Err(Fault::bad(at, format!("{x} is not a finite number")))
    }
}

/// A point within the maps' coordinate range ([`crate::map::MAX_COORDINATE`]).
fn point(r: &mut Reader) -> Result<Vec2, Fault> {
    let at = r.offset();
    let p = r.vec2()?;
    if crate::map::spec::in_range(p) {
        Ok(p)
    } else {
        Err(Fault::bad(
            at,
            format!(
                "({}, {}) is not a point within ±{} m",
                p.x,
                p.y,
                crate::map::MAX_COORDINATE
            ),
        ))
    }
}

/// A non-negative finite size [m].
fn size(r: &mut Reader) -> Result<f32, Fault> {
    let at = r.offset();
    let x = finite(r)?;
    if x >= 0.0 {
        Ok(x)
    } else {
        Err(Fault::bad(at, format!("{x} is negative")))
    }
}

fn write_pose(w: &mut Writer, p: &Pose) {
    w.vec2(p.pos);
    w.f32(p.yaw);
}

fn read_pose(r: &mut Reader) -> Result<Pose, Fault> {
    let pos = point(r).within(|| "position".into())?;
    let yaw = finite(r).within(|| "heading".into())?;
    Ok(Pose::new(pos, yaw))
}

fn write_boxes(w: &mut Writer, boxes: &[ActorBox]) {
    w.u32(boxes.len() as u32);
    for b in boxes {
        write_pose(w, &b.pose);
        w.f32(b.half_length);
        w.f32(b.half_width);
    }
}

fn read_boxes(r: &mut Reader, kind: &str) -> Result<Vec<ActorBox>, Fault> {
    let n = r.count(20).within(|| format!("{kind} count"))?;
    (0..n)
        .map(|i| {
            let b = (|| {
                Ok::<_, Fault>(ActorBox {
                    pose: read_pose(r)?,
                    half_length: size(r).within(|| "half length".into())?,
                    half_width: size(r).within(|| "half width".into())?,
                })
            })();
            b.within(|| format!("{kind} {i}"))
        })
        .collect()
}

fn write_episode(w: &mut Writer, e: &Episode) {
    let meta = serde_json::to_string(&e.meta).expect("episode metadata serialises");
    w.str(&meta);
    w.u32(e.route.len() as u32);
    for p in &e.route {
        w.vec2(*p);
    }
    w.u32(e.states.len() as u32);
    for s in &e.states {
        write_pose(w, &s.ego);
        w.vec2(s.velocity);
        w.f32(s.control.throttle);
        w.f32(s.control.brake);
        w.f32(s.control.steer);
        w.u32(s.route_index);
        write_boxes(w, &s.snapshot.vehicles);
        write_boxes(w, &s.snapshot.walkers);
        w.u32(s.snapshot.lights.len() as u32);
        for l in &s.snapshot.lights {
            w.vec2(l.a);
            w.vec2(l.b);
            w.u8(l.value);
        }
        match &s.snapshot.stop_sign {
            Some(z) => {
                w.u8(1);
                for p in z {
                    w.vec2(*p);
                }
            }
            None => w.u8(0),
        }
    }
    w.u32(e.steps.len() as u32);
    for s in &e.steps {
        for x in [
            s.label.steer,
            s.label.accel,
            s.executed.steer,
            s.executed.accel,
            s.reward,
        ] {
            w.f32(x);
        }
        w.u8(u8::from(s.terminal) | (u8::from(s.timeout) << 1));
        w.u8(s.infractions);
    }
}

fn read_episode(r: &mut Reader) -> Result<Episode, Fault> {
    let at = r.offset();
    let meta_text = r.str().within(|| "metadata".into())?;
    // The checksum already passed, so unparsable metadata means a writer bug.
    let meta: EpisodeMeta = serde_json::from_str(&meta_text)
        .map_err(|e| Fault::bad(at, format!("not the metadata JSON: {e}")))
        .within(|| "metadata".into())?;
    let at_route = r.offset();
    let n = r.count(8).within(|| "route length".into())?;
    let route = (0..n)
        .map(|i| point(r).within(|| format!("route point {i}")))
        .collect::<Result<Vec<_>, _>>()?;
    if Polyline::new(route.clone()).is_none() {
        return Err(Fault::bad(
            at_route,
            format!("{n} point(s), fewer than two distinct ones"),
        )
        .within_("route".into()));
    }
    let at_states = r.offset();
    let n = r.count(45).within(|| "state count".into())?;
    let mut states = Vec::with_capacity(n);
    for k in 0..n {
        states.push(read_state(r, route.len()).within(|| format!("state {k}"))?);
    }
    let at_steps = r.offset();
    let n = r.count(22).within(|| "step count".into())?;
    let mut steps = Vec::with_capacity(n);
    for k in 0..n {
        let step = (|| {
            let mut v = [0f32; 5];
            for (x, what) in v.iter_mut().zip([
                "label steer",
                "label accel",
                "executed steer",
                "executed accel",
                "reward",
            ]) {
                *x = finite(r).within(|| what.into())?;
            }
            let flags = r.u8()?;
            let infractions = r.u8()?;
            Ok::<_, Fault>(Step {
                label: Action::new(v[0], v[1]),
                executed: Action::new(v[2], v[3]),
                reward: v[4],
                terminal: flags & 1 != 0,
                timeout: flags & 2 != 0,
                infractions,
            })
        })();
        steps.push(step.within(|| format!("step {k}"))?);
    }
    if states.len() != steps.len() + 1 {
        return Err(Fault::bad(
            at_states.min(at_steps),
            format!(
                "{} states for {} steps (an episode has one state more than steps)",
                states.len(),
                steps.len()
            ),
        )
        .within_("state count".into()));
    }
    Ok(Episode {
        meta,
        route,
        states,
        steps,
    })
}

fn read_state(r: &mut Reader, route_len: usize) -> Result<State, Fault> {
    let ego = read_pose(r).within(|| "ego".into())?;
    let velocity = {
        let at = r.offset();
        let v = r.vec2()?;
        if !v.is_finite() {
            return Err(Fault::bad(at, format!("{v} is not finite")).within_("velocity".into()));
        }
        v
    };
    let control = Control {
        throttle: finite(r).within(|| "throttle".into())?,
        brake: finite(r).within(|| "brake".into())?,
        steer: finite(r).within(|| "steer".into())?,
    };
    let at = r.offset();
    let route_index = r.u32()?;
    if route_index as usize >= route_len {
        return Err(Fault::bad(
            at,
            format!("{route_index} is past the route's {route_len} points"),
        )
        .within_("route index".into()));
    }
    let vehicles = read_boxes(r, "vehicle")?;
    let walkers = read_boxes(r, "walker")?;
    let nl = r.count(17).within(|| "light count".into())?;
    let lights = (0..nl)
        .map(|i| {
            let l = (|| {
                Ok::<_, Fault>(LightMark {
                    a: point(r)?,
                    b: point(r)?,
                    value: r.u8()?,
                })
            })();
            l.within(|| format!("light {i}"))
        })
        .collect::<Result<Vec<_>, Fault>>()?;
    let at = r.offset();
    let stop_sign = match r.u8().within(|| "stop-sign flag".into())? {
        0 => None,
        1 => {
            let z = (|| Ok::<_, Fault>([point(r)?, point(r)?, point(r)?, point(r)?]))();
            Some(z.within(|| "stop-sign zone".into())?)
        }
        f => {
            return Err(
                Fault::bad(at, format!("{f} is neither 0 (none) nor 1 (a zone)"))
                    .within_("stop-sign flag".into()),
            )
        }
    };
    Ok(State {
        ego,
        velocity,
        control,
        route_index,
        snapshot: Snapshot {
            vehicles,
            walkers,
            lights,
            stop_sign,
        },
    })
}
