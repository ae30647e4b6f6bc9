//! `Core`: N simulator environments stepped in Rust threads, writing into shared buffers.
//!
//! Python sees every output of a step as a numpy view of one `bytearray` per quantity (the BEVs
//! of all environments in one `(N, 15, H, W)` array, the rewards in one `(N,)` array, and so on),
//! allocated once when the core is made. A step reads the actions from the actions buffer,
//! releases the GIL, steps the N environments on a rayon pool (each writes only its own slice
//! of each buffer), and returns: no Python object is made per environment, and the step
//! costs the same whether N is 1 or 64. The single-environment class in Python is the same core
//! with N = 1 (and copies its one observation out, as a Gymnasium environment must).
//!
//! Episodes follow the Rust `sim::Env` exactly: an episode is `Env::new` on the world's lane
//! graph and the scenario of its seed, stepped with the actions as given, so the same seed
//! gives the same observations bit for bit (the Python check compares against
//! [`crate::reference_rollout`], which drives a bare `Env`). After an episode with seed `s`,
//! the next one (an automatic reset, or `reset()` without a seed) has seed `sim::rng::mix(s)`.

use std::time::Instant;

use pyo3::exceptions::{PyIndexError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};

use crate::world::{World, WorldArgs};
use rayon::prelude::*;
use sim::infractions::{Infraction, Party, Termination};
use sim::score::RouteScore;
use sim::{Action, Env, StepResult};

/// The infraction kinds in the order of `sim::infractions::InfractionKind` (the columns of the
/// `infractions` buffer).
pub const INFRACTION_KINDS: [&str; 8] = [
    "collision_walker",
    "collision_vehicle",
    "collision_layout",
    "red_light",
    "stop_sign",
    "route_deviation",
    "agent_blocked",
    "timeout",
];

/// The measurement vector's length.
pub const MEASUREMENTS: usize = 6;

/// Whether an episode that ended this way was truncated (ended from outside the task: the
/// route's time budget or the step cap) rather than terminated (the task ended: completed, or
/// failed by driving off the route, standing still or, if asked, colliding or running a light).
pub fn is_truncation(t: Termination) -> bool {
    matches!(t, Termination::Timeout | Termination::StepLimit)
}

/// A termination's name, as the rows of the leaderboard spell it.
pub fn termination_name(t: Termination) -> &'static str {
    match t {
        Termination::Completed => "completed",
        Termination::RouteDeviation => "route_deviation",
        Termination::Blocked => "blocked",
        Termination::Timeout => "timeout",
        Termination::Collision => "collision",
        Termination::RedLight => "red_light",
        Termination::StopSign => "stop_sign",
        Termination::StepLimit => "step_limit",
    }
}

/// The buffers, in the order of [`BUFFERS`].
#[derive(Clone, Copy)]
enum Buf {
    Bev,
    Measurements,
    Actions,
    Reward,
    Terminated,
    Truncated,
    Events,
    Infractions,
    RouteCompletion,
    DrivingScore,
    EpRouteCompletion,
    InfractionScore,
    Success,
    EpReturn,
    EpLength,
}

/// Name, numpy dtype and per-environment shape (without the leading N) of each buffer; the
/// BEV's shape (channels × size × size) depends on the world and is filled in where it is used.
const BUFFERS: [(&str, &str, &[usize]); 15] = [
    ("bev", "uint8", &[]),
    ("measurements", "float32", &[MEASUREMENTS]),
    ("actions", "float32", &[2]),
    ("reward", "float64", &[]),
    ("terminated", "bool", &[]),
    ("truncated", "bool", &[]),
    ("events", "int32", &[]),
    ("infractions", "int32", &[8]),
    ("route_completion", "float32", &[]),
    ("driving_score", "float64", &[]),
    ("episode_route_completion", "float64", &[]),
    ("infraction_score", "float64", &[]),
    ("success", "bool", &[]),
    ("episode_return", "float64", &[]),
    ("episode_length", "int32", &[]),
];

fn dtype_size(dtype: &str) -> usize {
    match dtype {
        "uint8" | "bool" => 1,
        "float32" | "int32" => 4,
        _ => 8,
    }
}

/// A base pointer into a buffer that the step's threads write through, each thread only the
/// slice of its own environment.
#[derive(Clone, Copy)]
struct Base(*mut u8);
// SAFETY: the pointer is only dereferenced through `Out`, whose slices of different
// environments never overlap, while the core holds the `bytearray` (and its numpy views, which
// forbid resizing) alive.
unsafe impl Send for Base {}
unsafe impl Sync for Base {}

/// The buffers' base pointers and per-environment strides for one step.
struct Views {
    base: Vec<Base>,
    stride: Vec<usize>,
}

impl Views {
    /// Environment `i`'s bytes of buffer `b`.
    ///
    /// # Safety
    /// No two live slices may be for the same `(b, i)`: each environment's thread takes only
    /// its own `i`.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, b: Buf, i: usize) -> &mut [u8] {
        let s = self.stride[b as usize];
        std::slice::from_raw_parts_mut(self.base[b as usize].0.add(i * s), s)
    }
}

/// What environment `i` writes, through the views.
struct Out<'a> {
    views: &'a Views,
    i: usize,
}

impl Out<'_> {
    fn bytes(&mut self, b: Buf) -> &mut [u8] {
        // SAFETY: `Out` values are made one per environment index (see `Core::step`).
        unsafe { self.views.slice(b, self.i) }
    }
    fn f32s(&mut self, b: Buf, v: &[f32]) {
        for (d, x) in self.bytes(b).chunks_exact_mut(4).zip(v) {
            d.copy_from_slice(&x.to_ne_bytes());
        }
    }
    fn f64(&mut self, b: Buf, v: f64) {
        self.bytes(b).copy_from_slice(&v.to_ne_bytes());
    }
    fn i32s(&mut self, b: Buf, v: &[i32]) {
        for (d, x) in self.bytes(b).chunks_exact_mut(4).zip(v) {
            d.copy_from_slice(&x.to_ne_bytes());
        }
    }
    fn flag(&mut self, b: Buf, v: bool) {
        self.bytes(b)[0] = v as u8;
    }
    fn action(&mut self) -> Action {
        let a = self.bytes(Buf::Actions);
        let f = |k: usize| f32::from_ne_bytes(a[4 * k..4 * k + 4].try_into().expect("4 bytes"));
        Action::new(f(0), f(1))
    }
}

/// One environment: the running episode and its totals.
pub struct Slot {
    /// The simulator.
    pub env: Env,
    /// The episode's seed.
    pub seed: u64,
    /// Every infraction of the episode so far.
    pub events: Vec<Infraction>,
    /// Those of the last step.
    pub last_events: Vec<Infraction>,
    /// Sum of the rewards.
    pub ret: f64,
    /// The leaderboard score and how the episode ended, once it has.
    pub end: Option<(Termination, RouteScore)>,
}

impl Slot {
    /// A new episode with seed `seed` in `world`.
    pub fn start(world: &World, seed: u64) -> Result<Slot, String> {
        let sc = world.scenario(seed)?;
        Ok(Slot {
            env: Env::new(world.graph.clone(), sc),
            seed,
            events: Vec::new(),
            last_events: Vec::new(),
            ret: 0.0,
            end: None,
        })
    }

    /// Writes the current observation and clears the step outputs (after a reset).
    fn write_reset(&self, out: &mut Out) {
        self.write_obs(out);
        out.f64(Buf::Reward, 0.0);
        out.flag(Buf::Terminated, false);
        out.flag(Buf::Truncated, false);
        out.i32s(Buf::Events, &[0]);
        out.i32s(Buf::Infractions, &[0; 8]);
        out.f32s(Buf::RouteCompletion, &[0.0]);
    }

    fn write_obs(&self, out: &mut Out) {
        let obs = self
            .env
            .observation()
            .expect("scenarios always ask for observations");
        out.bytes(Buf::Bev).copy_from_slice(obs.bev.data());
        out.f32s(Buf::Measurements, &obs.measurements.to_array());
    }

    /// Steps with the action in the buffer and writes the outputs.
    fn step(&mut self, out: &mut Out) {
        let r = self.advance(out.action());
        self.write_obs(out);
        out.f64(Buf::Reward, r.reward.total as f64);
        let mut counts = [0i32; 8];
        for e in &r.events {
            counts[e.kind as usize] += 1;
        }
        out.i32s(Buf::Events, &[r.events.len() as i32]);
        out.i32s(Buf::Infractions, &counts);
        out.f32s(Buf::RouteCompletion, &[r.progress.completion]);
        let t = r.termination;
        out.flag(Buf::Terminated, t.is_some_and(|t| !is_truncation(t)));
        out.flag(Buf::Truncated, t.is_some_and(is_truncation));
        if let Some((_, score)) = &self.end {
            out.f64(Buf::DrivingScore, score.driving_score);
            out.f64(Buf::EpRouteCompletion, score.route_completion);
            out.f64(Buf::InfractionScore, 100.0 * score.infraction_penalty);
            out.flag(Buf::Success, score.success);
            out.f64(Buf::EpReturn, self.ret);
            out.i32s(Buf::EpLength, &[self.env.steps() as i32]);
        }
    }

    /// Steps the simulator with `a` and keeps the episode's totals (return, infractions, and
    /// the score and how it ended once it has); writes no output.
    fn advance(&mut self, a: Action) -> StepResult {
        let r = self.env.step(a);
        self.ret += r.reward.total as f64;
        self.events.extend_from_slice(&r.events);
        self.last_events.clear();
        self.last_events.extend_from_slice(&r.events);
        if let Some(t) = r.termination {
            self.end = Some((t, RouteScore::new(&r.progress, &self.events, Some(t))));
        }
        r
    }
}

/// N environments of one world, their rayon pool and their shared output buffers. Python
/// holds one in a capsule (see [`crate::api`]); these methods are what its functions call.
pub struct Core {
    world: World,
    slots: Vec<Slot>,
    buffers: Vec<Py<PyByteArray>>,
    strides: Vec<usize>,
    pool: Option<rayon::ThreadPool>,
}

impl Core {
    /// Runs `f` for every slot with its outputs, on the pool (or inline for one thread),
    /// without the GIL. `f` gets the world, the slot, its outputs and its index.
    fn for_each<F>(&mut self, py: Python<'_>, f: F) -> PyResult<()>
    where
        F: Fn(&World, &mut Slot, &mut Out, usize) -> Result<(), String> + Sync,
    {
        let n = self.slots.len();
        let mut base = Vec::with_capacity(self.buffers.len());
        for ((b, &stride), (name, ..)) in self.buffers.iter().zip(&self.strides).zip(BUFFERS) {
            let b = b.bind(py);
            // The numpy views keep the buffers from being resized; this guards against a caller
            // who resized one through `buffers()` after dropping every view.
            if b.len() != stride * n {
                return Err(PyRuntimeError::new_err(format!(
                    "the {name} buffer was resized; make a new environment"
                )));
            }
            base.push(Base(b.data()));
        }
        let views = Views {
            base,
            stride: self.strides.clone(),
        };
        let world = &self.world;
        let slots = &mut self.slots;
        let pool = &self.pool;
        let run = |(i, slot): (usize, &mut Slot)| {
            let mut out = Out { views: &views, i };
            f(world, slot, &mut out, i)
        };
        let result: Result<(), String> = py.detach(|| match pool {
            Some(p) => p.install(|| slots.par_iter_mut().enumerate().try_for_each(run)),
            None => slots.iter_mut().enumerate().try_for_each(run),
        });
        result.map_err(PyRuntimeError::new_err)
    }

    fn slot(&self, i: usize) -> PyResult<&Slot> {
        self.slots.get(i).ok_or_else(|| {
            PyIndexError::new_err(format!(
                "environment {i}: there are {} environments",
                self.slots.len()
            ))
        })
    }
}

/// An infraction as a Python dict: kind, time [s], position [m] and the other party.
fn infraction_dict<'py>(py: Python<'py>, e: &Infraction) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("kind", INFRACTION_KINDS[e.kind as usize])?;
    d.set_item("time", e.time)?;
    d.set_item("position", (e.position[0], e.position[1]))?;
    match e.other {
        None => d.set_item("other", py.None())?,
        Some(Party::Walker(id)) => d.set_item("other", ("walker", id))?,
        Some(Party::Vehicle(id)) => d.set_item("other", ("vehicle", id))?,
        Some(Party::Layout) => d.set_item("other", ("layout", py.None()))?,
    }
    Ok(d)
}

impl Core {
    /// Builds `num_envs` environments of the world of `args` (see `urbandrive.DrivingEnv` for
    /// the arguments); none is reset yet. `num_threads` (default: the machine's cores, at
    /// most `num_envs`) sizes the pool that steps them.
    pub fn new(
        py: Python<'_>,
        args: &WorldArgs,
        num_envs: i64,
        num_threads: Option<i64>,
    ) -> PyResult<Self> {
        if !(1..=4096).contains(&num_envs) {
            return Err(PyValueError::new_err(format!(
                "num_envs={num_envs}: must be between 1 and 4096"
            )));
        }
        let n = num_envs as usize;
        let threads = match num_threads {
            None => std::thread::available_parallelism()
                .map_or(1, |t| t.get())
                .min(n),
            Some(t) if (1..=1024).contains(&t) => t as usize,
            Some(t) => {
                return Err(PyValueError::new_err(format!(
                    "num_threads={t}: must be between 1 and 1024"
                )))
            }
        };
        let world = py.detach(|| World::new(args))?;
        // Placeholder episodes (seed 0) until the first reset, so every slot always holds a
        // valid environment; `reset` replaces them.
        let slots = py
            .detach(|| {
                (0..n)
                    .map(|_| Slot::start(&world, 0))
                    .collect::<Result<Vec<_>, _>>()
            })
            .map_err(PyValueError::new_err)?;
        let chw = sim::bev::CHANNELS * world.settings.bev.pixels();
        let mut buffers = Vec::new();
        let mut strides = Vec::new();
        for (name, dtype, shape) in BUFFERS {
            let elems: usize = if name == "bev" {
                chw
            } else {
                shape.iter().product()
            };
            let stride = elems * dtype_size(dtype);
            buffers.push(PyByteArray::new_with(py, stride * n, |b| {
                b.fill(0);
                Ok(())
            })?);
            strides.push(stride);
        }
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .map_err(|e| PyRuntimeError::new_err(format!("thread pool: {e}")))?,
            )
        } else {
            None
        };
        Ok(Core {
            world,
            slots,
            buffers: buffers.into_iter().map(|b| b.unbind()).collect(),
            strides,
            pool,
        })
    }

    /// The output buffers: a list of `(name, bytearray, dtype, shape)`, shape with the leading
    /// number of environments. The core writes into these at every reset and step.
    pub fn buffers<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let n = self.slots.len();
        let size = self.world.settings.bev.size;
        let out = PyList::empty(py);
        for ((name, dtype, shape), b) in BUFFERS.iter().zip(&self.buffers) {
            let mut full = vec![n];
            if *name == "bev" {
                full.extend([sim::bev::CHANNELS, size, size]);
            } else {
                full.extend(shape.iter());
            }
            out.append((name, b.bind(py), dtype, full))?;
        }
        Ok(out)
    }

    /// Resets the environments `indices` with `seeds` (one each; `None`: the seed after the
    /// environment's last one) and writes their first observations.
    pub fn reset(
        &mut self,
        py: Python<'_>,
        indices: Vec<usize>,
        seeds: Vec<Option<u64>>,
    ) -> PyResult<()> {
        if indices.len() != seeds.len() {
            return Err(PyValueError::new_err(format!(
                "{} indices but {} seeds",
                indices.len(),
                seeds.len()
            )));
        }
        let mut want: Vec<Option<Option<u64>>> = vec![None; self.slots.len()];
        for (&i, &s) in indices.iter().zip(&seeds) {
            self.slot(i)?;
            want[i] = Some(s);
        }
        self.for_each(py, |world, slot, out, i| {
            if let Some(seed) = want[i] {
                let seed = seed.unwrap_or_else(|| sim::rng::mix(slot.seed));
                *slot = Slot::start(world, seed)?;
                slot.write_reset(out);
            }
            Ok(())
        })
    }

    /// Steps every environment with the actions in the `actions` buffer and writes the
    /// outputs. With `autoreset`, an environment whose episode ended at the previous step is
    /// reset instead (its action ignored, reward 0: Gymnasium's next-step autoreset); without,
    /// stepping an ended episode is an error.
    pub fn step(&mut self, py: Python<'_>, autoreset: bool) -> PyResult<()> {
        if !autoreset {
            if let Some(i) = self.slots.iter().position(|s| s.end.is_some()) {
                return Err(PyRuntimeError::new_err(format!(
                    "environment {i}: the episode has ended; call reset() before step()"
                )));
            }
        }
        self.for_each(py, |world, slot, out, _| {
            if slot.end.is_some() {
                *slot = Slot::start(world, sim::rng::mix(slot.seed))?;
                slot.write_reset(out);
            } else {
                slot.step(out);
            }
            Ok(())
        })
    }

    /// The infractions of environment `i`'s last step, as dicts.
    pub fn last_infractions<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyList>> {
        let s = self.slot(i)?;
        let out = PyList::empty(py);
        for e in &s.last_events {
            out.append(infraction_dict(py, e)?)?;
        }
        Ok(out)
    }

    /// The leaderboard score of environment `i`'s episode once it has ended (else `None`): a
    /// dict with the driving score, route completion, infraction penalty and score, success,
    /// the share outside the lanes, the distance driven, the infraction counts, how it ended,
    /// the return, the length and the seed, and every infraction of the episode.
    pub fn score<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Option<Bound<'py, PyDict>>> {
        let s = self.slot(i)?;
        let Some((t, score)) = &s.end else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        d.set_item("driving_score", score.driving_score)?;
        d.set_item("route_completion", score.route_completion)?;
        d.set_item("infraction_penalty", score.infraction_penalty)?;
        d.set_item("infraction_score", 100.0 * score.infraction_penalty)?;
        d.set_item("success", score.success)?;
        d.set_item("outside_lanes_share", score.outside_lanes_share)?;
        d.set_item("driven_m", score.driven_m)?;
        let c = &score.infractions;
        let counts = PyDict::new(py);
        for (k, v) in INFRACTION_KINDS.iter().zip([
            c.collision_walker,
            c.collision_vehicle,
            c.collision_layout,
            c.red_light,
            c.stop_sign,
            c.route_deviation,
            c.agent_blocked,
            c.timeout,
        ]) {
            counts.set_item(k, v)?;
        }
        d.set_item("infraction_counts", counts)?;
        d.set_item("termination", termination_name(*t))?;
        d.set_item("return", s.ret)?;
        d.set_item("length", s.env.steps())?;
        d.set_item("seed", s.seed)?;
        d.set_item("route_length_m", s.env.scenario().route.length())?;
        let all = PyList::empty(py);
        for e in &s.events {
            all.append(infraction_dict(py, e)?)?;
        }
        d.set_item("infractions", all)?;
        Ok(Some(d))
    }

    /// Environment `i`'s BEV as an RGB picture (size × size × 3 bytes, row-major), in the
    /// palette of `benchmark render`, the ego drawn in white.
    pub fn render<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyByteArray>> {
        let s = self.slot(i)?;
        let obs = s
            .env
            .observation()
            .expect("scenarios always ask for observations");
        let v = s.env.scenario().vehicle;
        let half = glam::Vec2::new(v.length / 2.0, v.width / 2.0);
        Ok(PyByteArray::new(
            py,
            &sim::bev::to_rgb(&obs.bev, Some(half)),
        ))
    }

    /// `sim::Env::state_digest` of environment `i`: a digest of the whole world state.
    pub fn state_digest(&self, i: usize) -> PyResult<u64> {
        Ok(self.slot(i)?.env.state_digest())
    }

    /// The seed of environment `i`'s current episode.
    pub fn episode_seed(&self, i: usize) -> PyResult<u64> {
        Ok(self.slot(i)?.seed)
    }

    /// Drives environment `i` with the route follower for up to `steps` steps in Rust,
    /// stopping where its episode ends, and returns the steps taken and the seconds they took:
    /// the loop that `benchmark perf bev` times (the follower's action, `Env::step`), run
    /// inside the Python process so that `bench.py` can time the Python layer against it block
    /// by block on the same states. The episode's totals are kept (its score at the end is the
    /// one stepping from Python gives), but no output buffer is written: they keep what they
    /// held before the call.
    pub fn follow(&mut self, py: Python<'_>, i: usize, steps: usize) -> PyResult<(usize, f64)> {
        let n = self.slots.len();
        let slot = self.slots.get_mut(i).ok_or_else(|| {
            PyIndexError::new_err(format!("environment {i}: there are {n} environments"))
        })?;
        if slot.end.is_some() {
            return Err(PyRuntimeError::new_err(format!(
                "environment {i}: the episode has ended; call reset() first"
            )));
        }
        let follower = sim::pilot::RouteFollower::default();
        Ok(py.detach(|| {
            let t0 = Instant::now();
            let mut done = 0;
            while done < steps && slot.end.is_none() {
                let r = slot.advance(follower.drive(&slot.env));
                std::hint::black_box(r.observation.as_ref().map(|o| o.bev.data()[0]));
                done += 1;
            }
            (done, t0.elapsed().as_secs_f64())
        }))
    }

    /// The route follower's action for environment `i` now, `[steer, accel]`:
    /// [`sim::pilot::RouteFollower`] (pure pursuit along the route at 8 m/s, blind to traffic,
    /// lights and signs), the driver of `benchmark perf bev`.
    pub fn follower_action(&self, i: usize) -> PyResult<[f32; 2]> {
        let a = sim::pilot::RouteFollower::default().drive(&self.slot(i)?.env);
        Ok([a.steer, a.accel])
    }

    /// Simulated time of environment `i`'s episode [s].
    pub fn time(&self, i: usize) -> PyResult<f32> {
        Ok(self.slot(i)?.env.time())
    }

    /// The length of environment `i`'s route [m].
    pub fn route_length(&self, i: usize) -> PyResult<f32> {
        Ok(self.slot(i)?.env.scenario().route.length())
    }

    /// The town's name.
    pub fn town(&self) -> String {
        self.world.town.clone()
    }

    /// The number of environments.
    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// The threads that step them.
    pub fn num_threads(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.current_num_threads())
    }

    /// The BEV's side [px].
    pub fn bev_size(&self) -> usize {
        self.world.settings.bev.size
    }

    /// Background vehicles per episode.
    pub fn vehicles(&self) -> usize {
        self.world.settings.vehicles
    }

    /// Walkers per episode.
    pub fn walkers(&self) -> usize {
        self.world.settings.walkers
    }
}
