//! The module's functions, registered without PyO3's procedural macros.
//!
//! Why no `#[pyclass]` / `#[pyfunction]`: PyO3's macros pull in `syn` with a feature
//! (`visit-mut`) that nothing in the main workspace enables, and `syn` is below `serde_derive`,
//! `thiserror` and `nalgebra`'s macros, so one extra feature on it gives every crate of `sim`'s
//! tree another build hash and the wheel build would recompile the lot instead of reusing the
//! release build of the tests (minutes on CI's two cores; see the crate docs). Instead, a
//! [`Core`] lives in a `PyCapsule` that the Python half (`urbandrive._common.Core`) holds, and
//! each function below is a `PyCFunction` closure taking the capsule first. A core is used
//! by one thread at a time: a second thread calling in while a step runs gets a
//! `RuntimeError` rather than waiting (it would wait holding the GIL the step needs back).

use std::ffi::CStr;
use std::ptr::NonNull;
use std::sync::Mutex;

use pyo3::exceptions::{PyRuntimeError, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyCFunction, PyCapsule, PyDict, PyModule, PyTuple};

use crate::core::Core;
use crate::world::WorldArgs;

/// The capsule name of a core.
const CORE: &CStr = c"urbandrive._core.Core";

/// Argument `i` of `args`, converted to `T`, with the argument's name in the error.
fn arg<'py, T>(args: &Bound<'py, PyTuple>, i: usize, name: &str) -> PyResult<T>
where
    T: for<'a> FromPyObject<'a, 'py>,
    for<'a> <T as FromPyObject<'a, 'py>>::Error: Into<PyErr>,
{
    let item = args
        .get_item(i)
        .map_err(|_| PyTypeError::new_err(format!("missing argument {i} ({name})")))?;
    item.extract::<T>().map_err(|e| {
        let e: PyErr = e.into();
        PyTypeError::new_err(format!("argument {name}: {e}"))
    })
}

/// Runs `f` on the core in the capsule `args[0]`, refusing a core busy in another thread.
fn with_core<'py, R>(
    args: &Bound<'py, PyTuple>,
    f: impl FnOnce(&mut Core, Python<'py>) -> PyResult<R>,
) -> PyResult<R> {
    let py = args.py();
    let first = args.get_item(0)?;
    let capsule = first
        .cast::<PyCapsule>()
        .map_err(|_| PyTypeError::new_err("the first argument must be a core capsule"))?;
    let ptr: NonNull<Mutex<Core>> = capsule.pointer_checked(Some(CORE))?.cast();
    // SAFETY: capsules named CORE are only made by `new` below, from a boxed `Mutex<Core>`
    // that lives until the capsule is destroyed, and the capsule is alive while borrowed here.
    let cell = unsafe { ptr.as_ref() };
    let mut core = cell
        .try_lock()
        .map_err(|_| PyRuntimeError::new_err("the environment is in use by another thread"))?;
    f(&mut core, py)
}

/// Adds the function `name` to `m`.
fn add<F, R>(m: &Bound<'_, PyModule>, name: &'static CStr, doc: &'static CStr, f: F) -> PyResult<()>
where
    F: Fn(&Bound<'_, PyTuple>, Option<&Bound<'_, PyDict>>) -> R + Send + Sync + 'static,
    for<'p> R: pyo3::impl_::callback::IntoPyCallbackOutput<'p, *mut pyo3::ffi::PyObject>,
{
    let func = PyCFunction::new_closure(m.py(), Some(name), Some(doc), f)?;
    m.add(name.to_str().expect("ASCII names"), func)
}

/// Refuses keyword arguments (the Python half passes everything by position).
fn no_kwargs(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<()> {
    match kwargs {
        Some(k) if !k.is_empty() => Err(PyTypeError::new_err(
            "the native functions take positional arguments only",
        )),
        _ => Ok(()),
    }
}

/// Registers every core function on `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    add(
        m,
        c"core_new",
        c"core_new(town, route, route_length, vehicles, walkers, weather, bev_size, max_steps, terminal_reward, num_envs, num_threads) -> capsule: a core of num_envs environments (ValueError / FileNotFoundError on a bad argument).",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            let py = args.py();
            let town: String = arg(args, 0, "town")?;
            let weather: String = arg(args, 5, "weather")?;
            let terminal_reward: String = arg(args, 8, "terminal_reward")?;
            let wa = WorldArgs {
                town: &town,
                route: arg(args, 1, "route")?,
                route_length: arg(args, 2, "route_length")?,
                vehicles: arg(args, 3, "vehicles")?,
                walkers: arg(args, 4, "walkers")?,
                weather: &weather,
                bev_size: arg(args, 6, "bev_size")?,
                max_steps: arg(args, 7, "max_steps")?,
                terminal_reward: &terminal_reward,
            };
            let core = Core::new(py, &wa, arg(args, 9, "num_envs")?, arg(args, 10, "num_threads")?)?;
            Ok(PyCapsule::new_with_value(py, Mutex::new(core), CORE)?.into_any().unbind())
        },
    )?;
    add(
        m,
        c"core_info",
        c"core_info(core) -> dict: town, num_envs, num_threads, bev_size, vehicles, walkers.",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            with_core(args, |c, py| {
                let d = PyDict::new(py);
                d.set_item("town", c.town())?;
                d.set_item("num_envs", c.num_envs())?;
                d.set_item("num_threads", c.num_threads())?;
                d.set_item("bev_size", c.bev_size())?;
                d.set_item("vehicles", c.vehicles())?;
                d.set_item("walkers", c.walkers())?;
                Ok(d.into_any().unbind())
            })
        },
    )?;
    add(
        m,
        c"core_buffers",
        c"core_buffers(core) -> list of (name, bytearray, dtype, shape): the buffers the core writes.",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            with_core(args, |c, py| Ok(c.buffers(py)?.into_any().unbind()))
        },
    )?;
    add(
        m,
        c"core_reset",
        c"core_reset(core, indices, seeds): resets those environments (seed None: the next seed).",
        |args, kw| -> PyResult<()> {
            no_kwargs(kw)?;
            let indices: Vec<usize> = arg(args, 1, "indices")?;
            let seeds: Vec<Option<u64>> = arg(args, 2, "seeds")?;
            with_core(args, |c, py| c.reset(py, indices, seeds))
        },
    )?;
    add(
        m,
        c"core_step",
        c"core_step(core, autoreset): steps every environment with the actions buffer.",
        |args, kw| -> PyResult<()> {
            no_kwargs(kw)?;
            let autoreset: bool = arg(args, 1, "autoreset")?;
            with_core(args, |c, py| c.step(py, autoreset))
        },
    )?;
    add(
        m,
        c"core_last_infractions",
        c"core_last_infractions(core, i) -> list of dicts: environment i's infractions of the last step.",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, py| Ok(c.last_infractions(py, i)?.into_any().unbind()))
        },
    )?;
    add(
        m,
        c"core_score",
        c"core_score(core, i) -> dict or None: the leaderboard score of environment i's ended episode.",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, py| {
                Ok(match c.score(py, i)? {
                    Some(d) => d.into_any().unbind(),
                    None => py.None(),
                })
            })
        },
    )?;
    add(
        m,
        c"core_render",
        c"core_render(core, i) -> bytearray: environment i's BEV as size x size x 3 RGB bytes.",
        |args, kw| -> PyResult<Py<PyAny>> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, py| Ok(c.render(py, i)?.into_any().unbind()))
        },
    )?;
    add(
        m,
        c"core_state_digest",
        c"core_state_digest(core, i) -> int: sim::Env::state_digest of environment i.",
        |args, kw| -> PyResult<u64> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, _| c.state_digest(i))
        },
    )?;
    add(
        m,
        c"core_episode_seed",
        c"core_episode_seed(core, i) -> int: the seed of environment i's episode.",
        |args, kw| -> PyResult<u64> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, _| c.episode_seed(i))
        },
    )?;
    add(
        m,
        c"core_follower_action",
        c"core_follower_action(core, i) -> (steer, accel): the route follower's action for environment i now.",
        |args, kw| -> PyResult<(f32, f32)> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, _| c.follower_action(i).map(|[s, a]| (s, a)))
        },
    )?;
    add(
        m,
        c"core_follow",
        c"core_follow(core, i, steps) -> (steps, seconds): drives environment i with the route follower in Rust (perf bev's loop) until steps or the episode's end, without writing the outputs; bench.py's reference.",
        |args, kw| -> PyResult<(usize, f64)> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            let steps: usize = arg(args, 2, "steps")?;
            with_core(args, |c, py| c.follow(py, i, steps))
        },
    )?;
    add(
        m,
        c"core_time",
        c"core_time(core, i) -> float: simulated time of environment i's episode [s].",
        |args, kw| -> PyResult<f32> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, _| c.time(i))
        },
    )?;
    add(
        m,
        c"core_route_length",
        c"core_route_length(core, i) -> float: the length of environment i's route [m].",
        |args, kw| -> PyResult<f32> {
            no_kwargs(kw)?;
            let i: usize = arg(args, 1, "i")?;
            with_core(args, |c, _| c.route_length(i))
        },
    )?;
    Ok(())
}
