"""``DrivingVectorEnv``: N environments stepped together in Rust threads.

One call steps every sub-environment on a native thread pool with the GIL released, and the
observations of all of them land in one preallocated ``(N, 15, H, W)`` buffer: no Python
object is made per sub-environment, so the per-step cost in Python is the same for 1 or 64.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import _common
from ._common import ConfigError


class DrivingVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of :class:`urbandrive.DrivingEnv` (same keywords) as one
    ``gymnasium.vector.VectorEnv``, stepped by ``num_threads`` native threads (default: the
    machine's cores, at most ``num_envs``).

    Autoreset is Gymnasium's default, next-step mode: the step after a sub-environment's
    episode ends resets it (its action is ignored, its reward 0) and returns its first
    observation. ``reset(seed=s)`` gives sub-environment ``i`` the scenario seed ``s + i``; a
    list gives one seed each; automatic resets continue with ``mix(previous)``, as
    :class:`DrivingEnv` does.

    ``infos`` holds arrays, never per-environment objects: ``infractions`` (N × 8 counts of this
    step's infractions, columns :data:`urbandrive.INFRACTION_KINDS`), ``route_completion`` [%],
    and, when some episode ended, ``score`` (``driving_score``, ``route_completion``,
    ``infraction_score``, ``success``, ``return``, ``length``) with its mask ``_score``; the
    full score of sub-environment ``i``'s last ended episode (as ``DrivingEnv`` reports it) is
    ``episode_score(i)``.

    With ``copy=False`` the observations returned are the buffers themselves, overwritten by
    the next step (no allocation at all); with ``copy=True`` (the default, as Gymnasium's own
    vector environments) each step returns fresh arrays.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        num_threads: int | None = None,
        copy: bool = True,
        render_mode: str | None = None,
        render_scale: int = 1,
        **scenario: Any,
    ):
        self._args = _common.scenario_args(scenario)
        self._scale = _common.check_render(render_mode, render_scale)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
            raise ConfigError(f"num_envs={num_envs!r}: must be a positive integer")
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer))
        ):
            raise ConfigError(f"num_threads={num_threads!r}: must be a positive integer or None")
        self.render_mode = render_mode
        self._copy = bool(copy)
        self._core = _common.make_core(self._args, num_envs, num_threads)
        self.num_envs = self._core.num_envs
        self._buf = _common.buffer_views(self._core)
        self.single_observation_space = _common.observation_space(self._core.bev_size)
        self.single_action_space = _common.action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._started = False

    @property
    def num_threads(self) -> int:
        """The native threads stepping the sub-environments."""
        return self._core.num_threads

    def episode_seed(self, i: int) -> int:
        """The scenario seed of sub-environment ``i``'s current episode."""
        return self._core.episode_seed(i)

    def state_digest(self, i: int) -> int:
        """``sim::Env::state_digest`` of sub-environment ``i``."""
        return self._core.state_digest(i)

    def episode_score(self, i: int) -> dict | None:
        """The full score of sub-environment ``i``'s episode if it has just ended (the dict of
        ``DrivingEnv``'s ``info["score"]``), else None."""
        return self._core.score(i)

    def follower_actions(self) -> np.ndarray:
        """The route follower's action for every sub-environment now, float32 (N, 2) (see
        :meth:`urbandrive.DrivingEnv.follower_action`)."""
        if not self._started:
            raise RuntimeError("call reset() before follower_actions()")
        return np.array([self._core.follower_action(i) for i in range(self.num_envs)], np.float32)

    def _obs(self) -> dict:
        b = self._buf
        if self._copy:
            return {"bev": b["bev"].copy(), "measurements": b["measurements"].copy()}
        return {"bev": b["bev"], "measurements": b["measurements"]}

    def reset(self, *, seed=None, options: dict | None = None):
        """Resets every sub-environment (or those of ``options["reset_mask"]``)."""
        n = self.num_envs
        indices = list(range(n))
        if options:
            unknown = set(options) - {"reset_mask"}
            if unknown:
                raise ConfigError(f"options: unknown key(s) {sorted(unknown)}; only 'reset_mask'")
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (n,):
                raise ConfigError(f"options['reset_mask']: shape {mask.shape}, expected ({n},)")
            indices = [int(i) for i in np.flatnonzero(mask)]
        if isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [_common.check_seed(s, "seed[i]") for s in seed]
            if len(seeds) != len(indices):
                raise ConfigError(f"seed: {len(seeds)} seeds for {len(indices)} environments")
            super().reset(seed=None)
        else:
            base = _common.check_seed(seed)
            super().reset(seed=base)
            if base is None and not self._started:
                base = int(self.np_random.integers(0, 2**63))
            seeds = [None if base is None else (base + k) % 2**64 for k in range(len(indices))]
        self._core.reset(indices, seeds)
        self._started = True
        return self._obs(), {"route_completion": self._buf["route_completion"].copy()}

    def step(self, actions):
        """Steps every sub-environment with ``actions`` (N × 2)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        self._buf["actions"][...] = actions
        self._core.step(True)
        b = self._buf
        terminated = b["terminated"].copy()
        truncated = b["truncated"].copy()
        infos = {
            "infractions": b["infractions"].copy(),
            "route_completion": b["route_completion"].copy(),
        }
        ended = terminated | truncated
        if ended.any():
            infos["score"] = {
                "driving_score": np.where(ended, b["driving_score"], 0.0),
                "route_completion": np.where(ended, b["episode_route_completion"], 0.0),
                "infraction_score": np.where(ended, b["infraction_score"], 0.0),
                "success": b["success"] & ended,
                "return": np.where(ended, b["episode_return"], 0.0),
                "length": np.where(ended, b["episode_length"], 0),
            }
            infos["_score"] = ended
        return self._obs(), b["reward"].copy(), terminated, truncated, infos

    def render(self):
        """Every sub-environment's BEV as an RGB array (see ``DrivingEnv.render``), as a tuple;
        None without ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            return None
        n = self._core.bev_size
        return tuple(
            _common.upscale(np.frombuffer(self._core.render(i), np.uint8).reshape(n, n, 3), self._scale)
            for i in range(self.num_envs)
        )
