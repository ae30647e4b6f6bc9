"""urbandrive: the deterministic 2D urban driving simulator as Gymnasium environments.

``DrivingEnv`` is a ``gymnasium.Env`` (one episode at a time); ``DrivingVectorEnv`` a
``gymnasium.vector.VectorEnv`` stepping N environments in native threads into one buffer. Both
are registered with Gymnasium as ``urbandrive/Driving-v0``, so
``gymnasium.make("urbandrive/Driving-v0", town="gridtown")`` and
``gymnasium.make_vec("urbandrive/Driving-v0", num_envs=16)`` work too. The simulation is the
Rust crate ``sim`` itself: the same seed gives the same episode, bit for bit, as ``sim::Env``.
"""

import gymnasium as _gym

from . import _core
from ._common import SCENARIO_DEFAULTS, ConfigError
from .env import DrivingEnv
from .vector import DrivingVectorEnv

#: The infraction kinds, in the column order of the vector environment's ``infractions`` info.
INFRACTION_KINDS = tuple(_core.INFRACTION_KINDS)
#: The towns compiled into the package (any SUMO ``.net.xml`` path works too).
EMBEDDED_TOWNS = tuple(_core.EMBEDDED_TOWNS)
#: The weather names ``weather=`` accepts.
WEATHERS = tuple(_core.WEATHERS)

__all__ = [
    "DrivingEnv",
    "DrivingVectorEnv",
    "ConfigError",
    "SCENARIO_DEFAULTS",
    "INFRACTION_KINDS",
    "EMBEDDED_TOWNS",
    "WEATHERS",
]

if "urbandrive/Driving-v0" not in _gym.registry:
    _gym.register(
        id="urbandrive/Driving-v0",
        entry_point="urbandrive.env:DrivingEnv",
        vector_entry_point="urbandrive.vector:DrivingVectorEnv",
    )
