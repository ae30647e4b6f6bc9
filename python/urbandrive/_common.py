"""What the single and the vector environment share: keyword checking, spaces, buffers.

Both classes take the same scenario keywords, checked here once so that a misspelt keyword is
refused with the list of the valid ones, and both read their outputs from the buffers of one
native ``Core`` (``urbandrive._core``), viewed as numpy arrays.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from . import _core

#: The scenario keywords of :class:`urbandrive.DrivingEnv` and
#: :class:`urbandrive.DrivingVectorEnv`, with their defaults.
SCENARIO_DEFAULTS = {
    "town": "downtown",
    "route": None,
    "route_length": _core.DEFAULT_ROUTE_LENGTH,
    "vehicles": None,
    "walkers": None,
    "weather": "ClearNoon",
    "bev_size": 64,
    "max_steps": None,
    "terminal_reward": "roach",
}


#: The bound of the velocity measurements in the observation space [m/s]: far above anything the
#: ego's power and drag allow (its top speed on the flat is about 73 m/s); finite, so that the
#: space can be sampled.
MAX_SPEED = 150.0


class ConfigError(ValueError, TypeError):
    """A bad keyword argument or value. A ``ValueError`` (and, for unknown keywords, what
    Python itself would raise, a ``TypeError``)."""


def scenario_args(kwargs: dict) -> dict:
    """The scenario keywords of ``kwargs`` with the defaults filled in; refuses unknown ones."""
    unknown = sorted(set(kwargs) - set(SCENARIO_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"unknown keyword argument(s) {', '.join(map(repr, unknown))}; "
            f"the scenario keywords are {', '.join(SCENARIO_DEFAULTS)}"
        )
    args = dict(SCENARIO_DEFAULTS)
    args.update(kwargs)
    for key in ("town", "weather", "terminal_reward"):
        if not isinstance(args[key], str):
            if key == "town" and hasattr(args[key], "__fspath__"):
                args[key] = str(args[key].__fspath__())
                continue
            raise ConfigError(f"{key}={args[key]!r}: must be a string")
    for key in ("route", "vehicles", "walkers", "max_steps"):
        v = args[key]
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
            raise ConfigError(f"{key}={v!r}: must be an integer or None")
    if isinstance(args["bev_size"], bool) or not isinstance(args["bev_size"], (int, np.integer)):
        raise ConfigError(f"bev_size={args['bev_size']!r}: must be an integer")
    rl = args["route_length"]
    try:
        lo, hi = (float(x) for x in rl)
    except (TypeError, ValueError):
        raise ConfigError(f"route_length={rl!r}: must be a pair (min, max) of metres") from None
    args["route_length"] = (lo, hi)
    return args


class Core:
    """A native core: ``num_envs`` simulator environments of one world, stepped in Rust threads,
    and the buffers they write. A thin handle on the capsule that ``urbandrive._core`` makes;
    each method is one native call."""

    def __init__(self, capsule):
        self._h = capsule
        info = _core.core_info(capsule)
        #: The town's name.
        self.town = info["town"]
        #: The number of environments.
        self.num_envs = info["num_envs"]
        #: The native threads stepping them.
        self.num_threads = info["num_threads"]
        #: The BEV's side [px].
        self.bev_size = info["bev_size"]
        #: Background vehicles per episode.
        self.vehicles = info["vehicles"]
        #: Walkers per episode.
        self.walkers = info["walkers"]

    def buffers(self):
        """``(name, bytearray, dtype, shape)`` of every output buffer."""
        return _core.core_buffers(self._h)

    def reset(self, indices, seeds):
        """Resets environments ``indices`` with ``seeds`` (None: the next seed of each)."""
        _core.core_reset(self._h, indices, seeds)

    def step(self, autoreset: bool):
        """Steps every environment with the actions buffer (see ``DrivingVectorEnv``)."""
        _core.core_step(self._h, autoreset)

    def last_infractions(self, i: int) -> list:
        """Environment ``i``'s infractions of the last step."""
        return _core.core_last_infractions(self._h, i)

    def score(self, i: int):
        """The score of environment ``i``'s ended episode, or None."""
        return _core.core_score(self._h, i)

    def render(self, i: int) -> bytearray:
        """Environment ``i``'s BEV as RGB bytes."""
        return _core.core_render(self._h, i)

    def state_digest(self, i: int) -> int:
        """``sim::Env::state_digest`` of environment ``i``."""
        return _core.core_state_digest(self._h, i)

    def episode_seed(self, i: int) -> int:
        """The seed of environment ``i``'s episode."""
        return _core.core_episode_seed(self._h, i)

    def follower_action(self, i: int) -> tuple:
        """The route follower's ``(steer, accel)`` for environment ``i`` now."""
        return _core.core_follower_action(self._h, i)

    def follow(self, i: int, steps: int) -> tuple:
        """Drives environment ``i`` with the route follower in Rust for up to ``steps`` steps
        (until its episode ends), writing no output: ``(steps taken, seconds)``, the Rust
        reference that ``bench.py`` times the Python layer against."""
        return _core.core_follow(self._h, i, steps)

    def time(self, i: int) -> float:
        """Simulated time of environment ``i``'s episode [s]."""
        return _core.core_time(self._h, i)

    def route_length(self, i: int) -> float:
        """The length of environment ``i``'s route [m]."""
        return _core.core_route_length(self._h, i)


def make_core(args: dict, num_envs: int, num_threads) -> Core:
    """A native core of ``num_envs`` environments; a problem with an argument becomes a
    :class:`ConfigError` naming it (``FileNotFoundError`` stays as it is)."""
    try:
        return Core(_core.core_new(
            args["town"],
            None if args["route"] is None else int(args["route"]),
            args["route_length"],
            None if args["vehicles"] is None else int(args["vehicles"]),
            None if args["walkers"] is None else int(args["walkers"]),
            args["weather"],
            int(args["bev_size"]),
            None if args["max_steps"] is None else int(args["max_steps"]),
            args["terminal_reward"],
            int(num_envs),
            None if num_threads is None else int(num_threads),
        ))
    except FileNotFoundError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None


def buffer_views(core: Core) -> dict:
    """numpy views of the core's output buffers, by name (written in place by the core)."""
    views = {}
    for name, buf, dtype, shape in core.buffers():
        views[name] = np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape)
    return views


def observation_space(bev_size: int) -> spaces.Dict:
    """The observation space: the 15 × H × W uint8 BEV and the 6 measurements
    ``[throttle, steer, brake, gear / 5, v_forward, v_right]`` (velocities in m/s, bounded by
    :data:`MAX_SPEED`)."""
    inf = MAX_SPEED
    return spaces.Dict(
        {
            "bev": spaces.Box(0, 255, (_core.CHANNELS, bev_size, bev_size), np.uint8),
            "measurements": spaces.Box(
                np.array([0.0, -1.0, 0.0, 0.0, -inf, -inf], np.float32),
                np.array([1.0, 1.0, 1.0, 1.0, inf, inf], np.float32),
                (_core.MEASUREMENTS,),
                np.float32,
            ),
        }
    )


def action_space() -> spaces.Box:
    """The action space: ``[steer, accel]`` in [-1, 1]; steer +1 is full right, accel >= 0
    throttle and < 0 brake."""
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


def upscale(rgb: np.ndarray, scale: int) -> np.ndarray:
    """``rgb`` (H × W × 3) enlarged ``scale`` times by pixel repetition."""
    if scale == 1:
        return rgb
    return rgb.repeat(scale, axis=0).repeat(scale, axis=1)


def check_render(render_mode, render_scale) -> int:
    """Checks the render keywords; returns the scale."""
    if render_mode not in (None, "rgb_array"):
        raise ConfigError(f"render_mode={render_mode!r}: must be None or 'rgb_array'")
    if isinstance(render_scale, bool) or not isinstance(render_scale, (int, np.integer)):
        raise ConfigError(f"render_scale={render_scale!r}: must be a positive integer")
    if not 1 <= render_scale <= 16:
        raise ConfigError(f"render_scale={render_scale}: must be between 1 and 16")
    return int(render_scale)


def check_seed(seed, name: str = "seed"):
    """``seed`` as a Python int in [0, 2**64), or None."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ConfigError(f"{name}={seed!r}: must be a non-negative integer or None")
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ConfigError(f"{name}={seed}: must be in [0, 2**64)")
    return seed
