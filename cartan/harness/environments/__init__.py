"""One room per environment: each environment is one module of this package, under one registry.

A module (``parking.py``, ``reacher.py``, ``ant.py``, ``own.py`` for ``gym:<ID>``) holds
everything cartan knows about its environment and registers it once
(:func:`register`, :class:`Environment`):

* the **adapter** (reset, step, flags, ``set_state`` and ``admissible`` for setting the
  simulator's state),
* its **scripted policies** (``goal``; ``random`` works everywhere),
* its **planning task**: the reward the planner maximises, the environment's own step reward
  and the success test (:class:`PlanTask`),
* its **default spec and settings** (:class:`EnvDefaults`: the frames of the symmetric arms,
  width, data sources and sizes, the cap on updates).

Every command (``collect``, ``experiment``, ``plan``, ``mbrl``, ``check-symmetry``) looks an
environment up here, by name: :func:`get`, :func:`make_env`, :func:`make_policy`,
:func:`make_task`, :func:`env_defaults`. Adding an environment is writing one module in this
folder that calls :func:`register` (the registry imports every module of the package whose
name does not start with ``_`` the first time it is asked).

The older entry points (``cartan.harness.envs``, ``cartan.harness.policies``,
``cartan.harness.rewards``) re-export from here.
"""

from __future__ import annotations

from cartan.harness.environments._base import (EnvAdapter, ObservationAdapter, PlanTask, Policy,
                                               RandomPolicy, is_tensor, set_mujoco_state,
                                               set_observed_mujoco_state)
from cartan.harness.environments._registry import (GYM_PREFIX, EnvDefaults, Environment,
                                                   all_environments, check_env_name, get, names,
                                                   planning_names, register)

__all__ = ["GYM_PREFIX", "EnvDefaults", "Environment", "register", "get", "names",
           "planning_names", "all_environments", "check_env_name", "env_defaults", "make_env",
           "make_policy", "make_task", "policy_names", "EnvAdapter", "ObservationAdapter",
           "Policy", "RandomPolicy", "PlanTask", "is_tensor", "set_mujoco_state",
           "set_observed_mujoco_state"]


def env_defaults(name: str) -> EnvDefaults:
    """The experiment defaults of environment ``name``; ``ValueError`` if unknown."""
    return get(name).defaults


def make_env(name: str, **kwargs) -> EnvAdapter:
    """A fresh adapter for environment ``name``: a registered one (not yet built), or
    ``gym:<ID>`` with ``spec=`` and optional ``env_kwargs=`` (built and checked now)."""
    return get(name).make(name, **kwargs)


def policy_names() -> tuple[str, ...]:
    """``random`` and every scripted policy some environment registers (``goal``)."""
    scripted = sorted({p for e in all_environments() for p in e.policies})
    return ("random",) + tuple(p for p in scripted if p != "random")


def make_policy(name: str, env: EnvAdapter, **kwargs) -> Policy:
    """The behaviour policy ``name`` for adapter ``env``: ``random`` for every environment, or
    one of the scripted policies its environment registers; ``ValueError`` otherwise."""
    if name == "random":
        return RandomPolicy(env, **kwargs)
    if name not in policy_names():
        raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(policy_names())}")
    try:
        factory = get(env.name).policies.get(name)
    except ValueError:
        factory = None
    if factory is None:
        raise ValueError(f"no {name} policy for environment {env.name!r}; use --policy random")
    return factory(env, **kwargs)


def make_task(name: str) -> PlanTask:
    """The planning task of environment ``name``; ``ValueError`` for one without a task."""
    try:
        factory = get(name).task
    except ValueError:
        factory = None
    if factory is None:
        raise ValueError(f"no planning task for environment {name!r}; planning supports "
                         f"{', '.join(planning_names())}")
    return factory()
