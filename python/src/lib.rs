//! `urbandrive._core`: the native half of the `urbandrive` Python package.
//!
//! The package puts the simulator behind the interface the offline-RL community drives its
//! simulators through (Gymnasium, as MetaDrive, highway-env and CARLA wrappers do): the Python
//! half (`urbandrive/`) defines `DrivingEnv` (a `gymnasium.Env`) and `DrivingVectorEnv` (a
//! `gymnasium.vector.VectorEnv`); this crate is what they stand on. Nothing of the simulation
//! is re-implemented here: episodes are `sim::Env` values stepped as the Rust API steps them,
//! observations are `sim::bev`'s, scores `sim::score`'s and pictures `sim::bev::to_rgb`'s (the
//! palette of `benchmark render`).
//!
//! - [`world`]: the keyword arguments, checked, and the town they name (embedded or SUMO).
//! - [`core`]: N environments stepped on a rayon pool without the GIL, writing into one
//!   preallocated buffer per output, so a vector step makes no Python object per environment.
//! - [`api`]: the module's functions over a core held in a capsule (no PyO3 macros: see there).
//! - [`reference_rollout`]: a bare `sim::Env` driven with given actions, for the check that the
//!   package reproduces the Rust episodes bit for bit.
//!
//! # Building
//!
//! `maturin build --release -m python/Cargo.toml` (or `pip install ./python`) builds an abi3
//! wheel for CPython ≥ 3.9. The crate is deliberately **not** a member of the main workspace:
//! it has its own (empty) `[workspace]` table, so `cargo test`, `cargo clippy` and `cargo fmt`
//! at the root never see PyO3 and pass on machines without Python or its development files.
//! (A member would be built and linked by `cargo test --workspace`, and a PyO3 library linked
//! outside maturin needs libpython.) maturin tells PyO3 it builds an extension module
//! (`PYO3_BUILD_EXTENSION_MODULE`), so the module never links libpython either.
//!
//! Reusing the main build: CI builds the wheel into the root's `target/` after
//! `cargo test --release --workspace`, and the crates of `sim`'s dependency tree (rapier2d,
//! parry2d, nalgebra, serde and the rest, about 110 build units) are reused only if this
//! crate's resolution gives every one of them the same version and the same features as the
//! main workspace's. (`sim` itself compiles again, some 20 s: cargo hashes a path crate by its
//! path relative to the workspace root, `sim` here and `../sim` from this workspace.) Hence `Cargo.lock` here starts as a copy of the root's,
//! the release profile is the root's verbatim, the crate writes numpy views of `bytearray`s
//! instead of linking the `numpy` crate (whose `ndarray` would add features to crates `sim`
//! shares), it uses PyO3 without its procedural macros (whose `syn` features would reach every
//! derive macro of the tree; see [`api`]), and the last block of `[dependencies]` names, with
//! the features the main workspace unifies onto them, the crates of `sim`'s tree whose features
//! this crate alone would not enable. `python/tests/features.py` compares the two resolutions
//! and names any crate that drifts; CI runs it before the build.

#![warn(missing_docs)]

pub mod api;
pub mod core;
pub mod world;

use std::sync::Arc;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyCFunction, PyModule};
use sim::map::town::{load_embedded, EMBEDDED_TOWNS};
use sim::weather::Weather;
use sim::{Action, BevConfig, Env, Scenario};

/// Drives a bare `sim::Env` (embedded `town`, fixed route `route`, `weather` by name, BEV of
/// `bev_size` px, every other setting the Rust defaults) from seed `seed` with `actions`
/// (`[steer, accel]` pairs), stopping early if the episode ends. Returns the observations of
/// the reset and of every step (BEVs as one `bytearray` of `steps+1` × 15 × H × W bytes,
/// measurements as a list of 6-float lists), the rewards, and `Env::state_digest` after the
/// reset and after every step. `urbandrive`'s check compares `DrivingEnv` against it.
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
pub fn reference_rollout<'py>(
    py: Python<'py>,
    town: &str,
    route: usize,
    seed: u64,
    vehicles: usize,
    walkers: usize,
    weather: &str,
    bev_size: usize,
    actions: Vec<(f32, f32)>,
) -> PyResult<(Bound<'py, PyByteArray>, Vec<[f32; 6]>, Vec<f64>, Vec<u64>)> {
    let bad = |m: String| PyValueError::new_err(m);
    let t = load_embedded(town).map_err(|e| bad(e.to_string()))?;
    ensure(route < t.routes.len(), || {
        format!("route {route}: the town has {}", t.routes.len())
    })?;
    let w = Weather::parse(weather).ok_or_else(|| bad(format!("unknown weather {weather:?}")))?;
    ensure(bev_size >= 16, || format!("bev_size {bev_size} < 16"))?;
    let r = t.plan(route).map_err(|e| bad(e.to_string()))?;
    let mut sc = Scenario::new(r, w, vehicles, walkers, seed);
    sc.bev = Some(BevConfig::new(bev_size));
    let (bev, meas, rewards, digests) = py.detach(|| {
        let mut env = Env::new(Arc::new(t.graph.clone()), sc);
        let first = env.reset().observation.expect("observations are on");
        let mut bev = first.bev.data().to_vec();
        let mut meas = vec![first.measurements.to_array()];
        let mut rewards = Vec::new();
        let mut digests = vec![env.state_digest()];
        for (steer, accel) in actions {
            let s = env.step(Action::new(steer, accel));
            let o = s.observation.expect("observations are on");
            bev.extend_from_slice(o.bev.data());
            meas.push(o.measurements.to_array());
            rewards.push(s.reward.total as f64);
            digests.push(env.state_digest());
            if s.termination.is_some() {
                break;
            }
        }
        (bev, meas, rewards, digests)
    });
    Ok((PyByteArray::new(py, &bev), meas, rewards, digests))
}

/// `Err(ValueError(msg()))` unless `ok`.
fn ensure(ok: bool, msg: impl FnOnce() -> String) -> PyResult<()> {
    if ok {
        Ok(())
    } else {
        Err(PyValueError::new_err(msg()))
    }
}

/// The module's contents: the core functions, `reference_rollout` and the constants the
/// Python half reads.
fn fill(m: &Bound<'_, PyModule>) -> PyResult<()> {
    api::register(m)?;
    let f = PyCFunction::new_closure(
        m.py(),
        Some(c"reference_rollout"),
        Some(c"reference_rollout(town, route, seed, vehicles, walkers, weather, bev_size, actions) -> (bev bytearray, measurements, rewards, state digests) of a bare sim::Env."),
        |args, _kw| -> PyResult<Py<PyAny>> {
            let py = args.py();
            let town: String = args.get_item(0)?.extract()?;
            let weather: String = args.get_item(5)?.extract()?;
            let out = reference_rollout(
                py,
                &town,
                args.get_item(1)?.extract()?,
                args.get_item(2)?.extract()?,
                args.get_item(3)?.extract()?,
                args.get_item(4)?.extract()?,
                &weather,
                args.get_item(6)?.extract()?,
                args.get_item(7)?.extract()?,
            )?;
            Ok(out.into_pyobject(py)?.into_any().unbind())
        },
    )?;
    m.add("reference_rollout", f)?;
    m.add("INFRACTION_KINDS", core::INFRACTION_KINDS.to_vec())?;
    m.add("EMBEDDED_TOWNS", EMBEDDED_TOWNS.to_vec())?;
    let weathers: Vec<String> = Weather::ALL.iter().map(|w| format!("{w:?}")).collect();
    m.add("WEATHERS", weathers)?;
    m.add("CHANNELS", sim::bev::CHANNELS)?;
    m.add("MEASUREMENTS", core::MEASUREMENTS)?;
    m.add(
        "DEFAULT_ROUTE_LENGTH",
        (
            world::DEFAULT_ROUTE_LENGTH.0 as f64,
            world::DEFAULT_ROUTE_LENGTH.1 as f64,
        ),
    )?;
    Ok(())
}

/// The module's definition (single-phase initialisation: the module keeps no per-interpreter
/// state, every core lives in its own capsule).
static mut MODULE_DEF: pyo3::ffi::PyModuleDef = pyo3::ffi::PyModuleDef {
    m_base: pyo3::ffi::PyModuleDef_HEAD_INIT,
    m_name: c"urbandrive._core".as_ptr(),
    m_doc: c"The native half of urbandrive: simulator cores stepped in Rust threads.".as_ptr(),
    m_size: -1,
    m_methods: std::ptr::null_mut(),
    m_slots: std::ptr::null_mut(),
    m_traverse: None,
    m_clear: None,
    m_free: None,
};

/// The entry point Python calls on `import urbandrive._core`.
///
/// # Safety
/// Called by the interpreter only, once, with the GIL held.
#[no_mangle]
pub unsafe extern "C" fn PyInit__core() -> *mut pyo3::ffi::PyObject {
    // SAFETY: the interpreter holds the GIL and calls this once; MODULE_DEF is only touched
    // here.
    let raw = unsafe { pyo3::ffi::PyModule_Create(std::ptr::addr_of_mut!(MODULE_DEF)) };
    if raw.is_null() {
        return raw;
    }
    Python::attach(|py| {
        // SAFETY: `raw` is a new reference to the module just created.
        let m = unsafe { Bound::from_owned_ptr(py, raw) };
        match m
            .cast::<PyModule>()
            .map_err(PyErr::from)
            .and_then(|m| fill(m))
        {
            Ok(()) => m.into_ptr(),
            Err(e) => {
                e.restore(py);
                std::ptr::null_mut()
            }
        }
    })
}
