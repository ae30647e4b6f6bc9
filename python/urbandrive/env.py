"""``DrivingEnv``: one simulator episode at a time behind the ``gymnasium.Env`` interface."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from . import _common
from ._common import ConfigError


class DrivingEnv(gym.Env):
    """The simulator as a Gymnasium environment: one ego on one route among traffic, at 10 Hz.

    Observation: ``{"bev": uint8 (15, H, W), "measurements": float32 (6,)}``, Roach's
    bird's-eye view and measurement vector. Action: ``[steer, accel]`` in [-1, 1] (steer +1
    full right; accel >= 0 throttle, < 0 brake; anything else is clamped and counted by the
    simulator). Reward: Roach's, with its RL terminal term unless ``terminal_reward="none"``.

    An episode is *terminated* when the task ends (route completed, driven off the route,
    blocked for 180 s, or a collision or light run ended it) and *truncated* when the route's
    time budget (0.8 s/m + 5 s) or ``max_steps`` runs out. ``info`` has the step's
    ``infractions`` (dicts: kind, time, position, other party), ``route_completion`` [%],
    ``time`` [s] and ``termination`` (None until the end); at the end, ``score`` holds the
    leaderboard metrics of the episode (driving score, route completion, infraction score,
    success, counts, every infraction).

    Keywords: ``town`` (an embedded town's name or the path of a SUMO ``.net.xml``), ``route``
    (a fixed route's index; None: a random route of ``route_length`` = (min, max) metres drawn
    from each episode's seed), ``vehicles`` and ``walkers`` (None: the town's defaults),
    ``weather`` (e.g. ``"WetNoon"``), ``bev_size`` [px], ``max_steps``, ``terminal_reward``
    (``"roach"`` or ``"none"``), ``render_mode`` (``"rgb_array"``) and ``render_scale``.

    ``reset(seed=s)`` gives the episode of ``sim::Env`` with scenario seed ``s`` bit for bit;
    a later ``reset()`` continues with seed ``mix(previous)`` (``sim::rng::mix``), so a
    vector environment's sub-environment ``i`` reset with ``s + i`` repeats this one's
    episodes exactly.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, render_scale: int = 1, **scenario: Any):
        self._args = _common.scenario_args(scenario)
        self._scale = _common.check_render(render_mode, render_scale)
        self.render_mode = render_mode
        self._core = _common.make_core(self._args, 1, 1)
        self._buf = _common.buffer_views(self._core)
        self._bev = self._buf["bev"][0]
        self._meas = self._buf["measurements"][0]
        self._act = self._buf["actions"][0]
        self._reward = self._buf["reward"]
        self._term = self._buf["terminated"]
        self._trunc = self._buf["truncated"]
        self._events = self._buf["events"]
        self._completion = self._buf["route_completion"]
        self.observation_space = _common.observation_space(self._core.bev_size)
        self.action_space = _common.action_space()
        self._started = False
        self._ended = False

    @property
    def town(self) -> str:
        """The town's name."""
        return self._core.town

    @property
    def episode_seed(self) -> int:
        """The scenario seed of the current episode."""
        return self._core.episode_seed(0)

    def state_digest(self) -> int:
        """``sim::Env::state_digest`` of the world now (ego, vehicles, walkers, time)."""
        return self._core.state_digest(0)

    def follower_action(self) -> np.ndarray:
        """The route follower's action for the current state, float32 ``[steer, accel]``: pure
        pursuit along the route at 8 m/s, blind to traffic, lights and signs
        (``sim::pilot::RouteFollower``, the driver of ``benchmark perf bev``). A baseline, and
        the way to time this environment on the workload of the Rust figure."""
        if not self._started:
            raise RuntimeError("call reset() before follower_action()")
        return np.array(self._core.follower_action(0), np.float32)

    def _obs(self) -> dict:
        return {"bev": self._bev.copy(), "measurements": self._meas.copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts an episode; ``seed`` is the scenario seed (see the class)."""
        seed = _common.check_seed(seed)
        super().reset(seed=seed)
        if options:
            raise ConfigError(f"options={options!r}: this environment takes no reset options")
        if seed is None and not self._started:
            seed = int(self.np_random.integers(0, 2**63))
        self._core.reset([0], [seed])
        self._started = True
        self._ended = False
        info = {
            "infractions": [],
            "route_completion": 0.0,
            "time": 0.0,
            "termination": None,
            "episode_seed": self._core.episode_seed(0),
            "route_length_m": self._core.route_length(0),
        }
        return self._obs(), info

    def step(self, action):
        """Advances 0.1 s with ``action`` = ``[steer, accel]``."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError("the episode has ended; call reset() before step()")
        self._act[:] = action
        self._core.step(False)
        terminated = bool(self._term[0])
        truncated = bool(self._trunc[0])
        info = {
            "infractions": self._core.last_infractions(0) if self._events[0] else [],
            "route_completion": float(self._completion[0]),
            "time": self._core.time(0),
            "termination": None,
        }
        if terminated or truncated:
            self._ended = True
            score = self._core.score(0)
            info["termination"] = score["termination"]
            info["score"] = score
        return self._obs(), float(self._reward[0]), terminated, truncated, info

    def render(self):
        """The BEV as an RGB array (H·scale × W·scale × 3, uint8) in the palette of
        ``benchmark render``, the ego in white; None without ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            return None
        n = self._core.bev_size
        rgb = np.frombuffer(self._core.render(0), np.uint8).reshape(n, n, 3)
        return _common.upscale(rgb, self._scale)
