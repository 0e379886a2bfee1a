"""Environment adapters: a compatible path to :mod:`cartan.harness.environments`.

Each environment now lives in one module of :mod:`cartan.harness.environments` (adapter,
state setting, scripted policy, reward, success test, defaults) under one registry; this
module re-exports the adapters and :func:`make_env` under their old names. See
:mod:`cartan.harness.environments._base` for the adapter interface.
"""

from __future__ import annotations

from cartan.harness.environments import (EnvAdapter, ObservationAdapter, all_environments,
                                         make_env, names, set_mujoco_state,
                                         set_observed_mujoco_state)
from cartan.harness.environments.ant import ANT_LEGS, AntAdapter
from cartan.harness.environments.own import GymAdapter
from cartan.harness.environments.parking import (PARKING_BLOCKS, PARKING_COMPONENTS,
                                                 PARKING_CONFIG, PARKING_FEATURES,
                                                 PARKING_SCALES, ParkingAdapter,
                                                 parking_observation)
from cartan.harness.environments.reacher import ReacherAdapter, ReacherV5Adapter

__all__ = [
    "EnvAdapter",
    "ObservationAdapter",
    "ParkingAdapter",
    "ReacherAdapter",
    "ReacherV5Adapter",
    "AntAdapter",
    "GymAdapter",
    "set_mujoco_state",
    "set_observed_mujoco_state",
    "ENVS",
    "env_names",
    "make_env",
    "PARKING_SCALES",
    "PARKING_FEATURES",
    "PARKING_COMPONENTS",
    "PARKING_BLOCKS",
    "PARKING_CONFIG",
    "ANT_LEGS",
    "parking_observation",
]

ENVS = {e.name: e.adapter for e in all_environments() if not e.prefix}
"""The named environments' adapter classes (the registry's, by name)."""


def env_names() -> tuple[str, ...]:
    """Names of the registered environment adapters (and ``gym:<ID>`` for any other)."""
    return names()
