"""What every environment module builds on: the adapter interface, the random policy and the
planning task's interface.

**Adapters** wrap one gymnasium environment behind the small interface the data layer needs:

* ``name``, ``env_id``, ``state_names``, ``control_names``, ``action_low``, ``action_high``;
* ``make(seed)`` builds the underlying environment (and seeds it when a seed is given);
* ``reset(seed) -> x`` starts an episode and returns the state as a float64 vector;
* ``step(u) -> (x_next, terminated, truncated)`` applies one control vector;
* ``config`` is a JSON-serialisable dict recorded next to the data;
* ``info`` holds extra facts about the last step (e.g. ``is_success``);
* ``set_state(x) -> x_observed`` puts the simulator in state ``x`` (after a ``reset``) and
  returns what it then observes; ``admissible(x)`` says whether ``x`` is a state the simulator
  can be put in without leaving its free region (walls, joint ranges). ``cartan
  check-symmetry`` uses both (:mod:`cartan.harness.symmetry`).

**Policies** (``policy(x, rng) -> u``) are made for one adapter; every random draw comes from
the ``numpy.random.Generator`` passed in, no policy touches global random state, and
``policy.reset(rng)`` is called at the start of each episode. :class:`RandomPolicy` (uniform in
the action box) works for every environment.

**Planning tasks** (:class:`PlanTask`) hold the reward the planner maximises on batched torch
tensors, the environment's own step reward on the real transition and the success flags.

gymnasium is imported only where an environment is built (``import`` stays cheap).
"""

from __future__ import annotations

import sys

import numpy as np

from cartan.errors import CartanError

__all__ = ["EnvAdapter", "ObservationAdapter", "set_mujoco_state", "set_observed_mujoco_state",
           "Policy", "RandomPolicy", "PlanTask", "is_tensor"]


def is_tensor(value) -> bool:
    """Whether ``value`` is a torch tensor, without importing torch (a value cannot be one
    before torch is imported): the rewards take torch or numpy and dispatch on it."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


# --------------------------------------------------------------------------------------------
# Adapters
# --------------------------------------------------------------------------------------------


class EnvAdapter:
    """Base class: a gymnasium environment seen as ``x_next = F(x, u)`` with episode flags."""

    name: str = ""
    env_id: str = ""
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.env = None  # the gymnasium environment, once built
        self.info: dict = {}
        m = len(self.control_names)
        self.action_low = -np.ones(m)
        self.action_high = np.ones(m)

    @property
    def state_dim(self) -> int:
        """Length of the state vector ``x``."""
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        """Length of the control vector ``u``."""
        return len(self.control_names)

    @property
    def config(self) -> dict:
        """JSON-serialisable description of how the environment is built."""
        return {"env_id": self.env_id}

    def make(self, seed: int | None = None):
        """Build (or rebuild) the underlying environment; seed it when ``seed`` is given."""
        if self.env is not None:
            self.env.close()
        self.env = self._build()
        if seed is not None:
            self.env.reset(seed=int(seed))
        return self.env

    def _build(self):
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode (seeded when ``seed`` is given) and return the initial state."""
        raise NotImplementedError

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """Apply control ``u`` and return ``(x_next, terminated, truncated)``."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the underlying environment."""
        if self.env is not None:
            self.env.close()
            self.env = None

    def set_state(self, x: np.ndarray) -> np.ndarray:
        """Put the simulator in state ``x`` (after a ``reset``); return the state it observes."""
        raise CartanError(f"cartan: {self.name} cannot set its simulator state from an observation")

    def admissible(self, x: np.ndarray) -> bool:
        """Whether the simulator can be put in state ``x`` (default: always)."""
        return True

    def _check_control(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.control_dim,):
            raise ValueError(
                f"{self.name}: control must have shape ({self.control_dim},), got {u.shape}"
            )
        return u

    def _require_env(self):
        if self.env is None:
            self.make()
        return self.env


class ObservationAdapter(EnvAdapter):
    """A gymnasium environment whose observation vector is the state (float64).

    ``reward`` holds the environment's own reward of the last step (``None`` before the
    first)."""

    reward: float | None = None

    def reset(self, seed: int | None = None) -> np.ndarray:
        env = self._require_env()
        obs, _ = env.reset(seed=None if seed is None else int(seed))
        self.info = {}
        self.reward = None
        return np.asarray(obs, dtype=np.float64).copy()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        u = self._check_control(u)
        obs, reward, terminated, truncated, self.info = self._require_env().step(u)
        self.reward = float(reward)
        return np.asarray(obs, dtype=np.float64).copy(), bool(terminated), bool(truncated)


def set_mujoco_state(env, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``set_state(qpos, qvel)`` on a gymnasium MuJoCo environment, with the constraint solver's
    warm start cleared (so the step from a state does not depend on the step before); returns
    the environment's observation of that state."""
    core = env.unwrapped
    core.set_state(qpos, qvel)
    core.data.qacc_warmstart[:] = 0.0
    return np.asarray(core._get_obs(), dtype=np.float64).copy()


def set_observed_mujoco_state(env, x: np.ndarray) -> np.ndarray:
    """:func:`set_mujoco_state` from an observation that is qpos followed by qvel;
    ``CartanError`` for an environment that does not observe its state that way."""
    core = env.unwrapped
    model = getattr(core, "model", None)
    x = np.asarray(x, dtype=np.float64)
    if model is None or not hasattr(core, "set_state") or model.nq + model.nv != x.shape[-1]:
        raise CartanError(f"cartan: cannot set the state of {env.spec.id} from its observation: "
                          f"only MuJoCo environments that observe qpos followed by qvel can "
                          f"(e.g. with exclude_current_positions_from_observation=False)")
    return set_mujoco_state(env, x[:model.nq], x[model.nq:])


# --------------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------------


class Policy:
    """Base class: ``policy(x, rng) -> u`` with ``u`` inside the adapter's action box."""

    name = ""

    def __init__(self, env: EnvAdapter) -> None:
        self.env = env
        self.low = np.asarray(env.action_low, dtype=np.float64)
        self.high = np.asarray(env.action_high, dtype=np.float64)

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode (no-op unless the policy keeps per-episode state)."""

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    @property
    def config(self) -> dict:
        """JSON-serialisable parameters, recorded with the data."""
        return {"name": self.name}

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.low, self.high)


class RandomPolicy(Policy):
    """Uniformly random controls in the action box."""

    name = "random"

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.low, self.high)


# --------------------------------------------------------------------------------------------
# Planning tasks
# --------------------------------------------------------------------------------------------


class PlanTask:
    """What the planner maximises and what the closed loop reports for one environment.

    ``reward(x, u, x_next)``: the planner's reward on torch batches (..., n), (..., m) -> (...,).
    ``step_reward(x, u, x_next, info)``: the environment's own reward of one real step (float).
    ``flags(x_next, info)``: this step's success flags, ``{name: bool}`` for ``success_names``.
    ``finished(flags, info)``: whether the closed loop stops here (before the environment's own
    end). ``success_at_end``: a flag counts as success if it is true at the last step (else:
    at any step)."""

    name = ""
    success_names: tuple[str, ...] = ()
    success_at_end = False
    max_steps = 50

    def reward(self, x, u, x_next):
        raise NotImplementedError

    def step_reward(self, x, u, x_next, info) -> float:
        raise NotImplementedError

    def flags(self, x_next, info) -> dict:
        return {}

    def finished(self, flags: dict, info: dict) -> bool:
        return False
