"""Data sources for collecting transitions: behaviour policies and learning agents.

A policy is made for one environment adapter and maps a state vector to a control vector:
``policy(x, rng) -> u``. Every random draw comes from the ``numpy.random.Generator`` passed in;
no policy touches global random state. ``policy.reset(rng)`` is called at the start of each
episode. The policies are the environments' own: ``random`` (uniform in the action box, every
environment) and the scripted ``goal`` controllers registered with ``parking`` and ``reacher``
in :mod:`cartan.harness.environments` (this module re-exports them under their old names).

Learning data sources (``LEARNERS``; not a ``policy(x, rng)``: they learn while they collect):

* ``sac``: a Soft Actor-Critic agent (stable-baselines3, the optional extra ``cartan[sac]``)
  trained from scratch on the environment's reward for as many steps as the data set has
  transitions; the data set is its replay buffer, every transition it saw, in order (the
  paper trained its Reacher models on such a buffer). For environments whose observation is
  the state (``reacher``, ``reacher_v5``, ``ant``, ``gym:<ID>``), not ``parking``.

:func:`policy_names` lists both kinds.
"""

from __future__ import annotations

import contextlib
import random
from importlib import metadata
from typing import Callable

import numpy as np

from cartan.errors import CartanError
from cartan.harness import environments
from cartan.harness.environments import EnvAdapter, ObservationAdapter, Policy, RandomPolicy
from cartan.harness.environments.parking import ParkingGoalPolicy
from cartan.harness.environments.reacher import ReacherGoalPolicy

__all__ = [
    "Policy",
    "RandomPolicy",
    "ParkingGoalPolicy",
    "ReacherGoalPolicy",
    "SACLearner",
    "POLICIES",
    "LEARNERS",
    "policy_names",
    "make_policy",
    "make_learner",
]


# --------------------------------------------------------------------------------------------
# Soft Actor-Critic (stable-baselines3): a data source that learns while it collects
# --------------------------------------------------------------------------------------------

SAC_MISSING = 'cartan: the sac data source needs stable-baselines3: pip install "cartan[sac]"'


def _import_sac():
    try:
        from stable_baselines3 import SAC
    except ImportError:
        raise CartanError(SAC_MISSING) from None
    return SAC


@contextlib.contextmanager
def _isolated_global_rngs(threads: int):
    """stable-baselines3 seeds (and draws from) Python's, numpy's and torch's global
    generators: keep the caller's states, and run torch with ``threads`` threads."""
    import torch

    states = random.getstate(), np.random.get_state(), torch.get_rng_state()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])


def _recorder(env, on_step: Callable | None):
    """A gymnasium wrapper that records every step taken through it (see :meth:`SACLearner.collect`)."""
    import gymnasium as gym

    class Recorder(gym.Wrapper):
        def __init__(self, inner) -> None:
            super().__init__(inner)
            self.rows: dict[str, list] = {k: [] for k in ("x", "u", "x_next", "episode",
                                                          "terminated", "truncated", "reward")}
            self.episodes = 0
            self._obs: np.ndarray | None = None
            self._fresh = False

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self._obs = np.asarray(obs, dtype=np.float64).copy()
            self._fresh = True
            return obs, info

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if self._fresh:  # an episode starts with its first step, not with its reset
                self.episodes += 1
                self._fresh = False
            x_next = np.asarray(obs, dtype=np.float64).copy()
            for key, value in (("x", self._obs), ("u", np.asarray(action, dtype=np.float64)),
                               ("x_next", x_next), ("episode", self.episodes - 1),
                               ("terminated", bool(terminated)), ("truncated", bool(truncated)),
                               ("reward", float(reward))):
                self.rows[key].append(value)
            self._obs = x_next
            if on_step is not None:
                on_step(float(reward), bool(terminated or truncated))
            return obs, reward, terminated, truncated, info

    return Recorder(env)


class SACLearner:
    """A stable-baselines3 Soft Actor-Critic agent trained from scratch while it collects.

    ``collect(transitions, seed)`` trains ``SAC("MlpPolicy", ...)`` for ``transitions``
    environment steps (one gradient step per environment step after ``learning_starts``
    uniformly random ones, stable-baselines3's defaults unless ``hyper`` overrides them:
    ``learning_rate``, ``learning_starts``, ``batch_size``, ``tau``, ``gamma``, ``train_freq``,
    ``gradient_steps``, ``net_arch``) with a replay buffer that holds all of them, on the CPU
    with one torch thread, and returns every transition the agent took, in order: the
    replay buffer (``x``, ``u``, ``x_next``, ``terminated``, ``truncated``, ``reward``, and
    ``episode`` ids counted from 0). ``u`` is the action the environment received.

    ``seed`` is stable-baselines3's: it seeds the first reset, the warm-up actions and the
    networks; later resets continue the environment's own generator. The same seed gives the
    same data on the same machine and package versions (CPU, one thread). The caller's
    global random states (Python, numpy, torch) and torch thread count are left as they were.
    """

    name = "sac"
    HYPER = ("learning_rate", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
             "gradient_steps", "net_arch")

    def __init__(self, env: EnvAdapter, **hyper) -> None:
        if not isinstance(env, ObservationAdapter):
            raise ValueError(f"the sac data source needs an environment whose observation is its "
                             f"state (reacher, reacher_v5, ant, gym:<ID>), not {env.name!r}")
        unknown = sorted(set(hyper) - set(self.HYPER))
        if unknown:
            raise ValueError(f"unknown sac settings {', '.join(unknown)}; valid: "
                             f"{', '.join(self.HYPER)}")
        self.env = env
        self.hyper = dict(hyper)
        self.model = None  # the trained stable-baselines3 model, after collect()

    @property
    def config(self) -> dict:
        """JSON-serialisable description of the agent (recorded with the data)."""
        SAC = _import_sac()
        import inspect

        defaults = {k: v.default for k, v in inspect.signature(SAC.__init__).parameters.items()
                    if k in self.HYPER}
        defaults["net_arch"] = [256, 256]  # SAC's MlpPolicy default
        settings = {**defaults, **self.hyper}
        settings["net_arch"] = list(settings["net_arch"])
        return {"name": self.name, "algorithm": "stable-baselines3 SAC, MlpPolicy",
                "hyperparameters": settings, "torch_threads": 1, "device": "cpu",
                "stable_baselines3": metadata.version("stable-baselines3")}

    def collect(self, transitions: int, seed: int, on_step: Callable | None = None) -> dict:
        """Train for ``transitions`` steps and return the replay buffer's arrays (see the class
        docstring); ``on_step(reward, done)`` is called after every environment step."""
        SAC = _import_sac()
        transitions = int(transitions)
        hyper = dict(self.hyper)
        policy_kwargs = {"net_arch": list(hyper.pop("net_arch"))} if "net_arch" in hyper else None
        recorder = _recorder(self.env.make(), on_step)
        with _isolated_global_rngs(1):
            self.model = SAC("MlpPolicy", recorder, seed=int(seed), buffer_size=max(transitions, 1),
                             device="cpu", verbose=0, policy_kwargs=policy_kwargs, **hyper)
            # A logger with no outputs: SB3's default one makes a folder tmp/SB3-<time> per run.
            from stable_baselines3.common.logger import Logger
            self.model.set_logger(Logger(folder=None, output_formats=[]))
            self.model.learn(total_timesteps=transitions, progress_bar=False)
        rows = recorder.rows
        n, m = self.env.state_dim, self.env.control_dim
        return {
            "x": np.asarray(rows["x"], dtype=np.float64).reshape(-1, n),
            "u": np.asarray(rows["u"], dtype=np.float64).reshape(-1, m),
            "x_next": np.asarray(rows["x_next"], dtype=np.float64).reshape(-1, n),
            "episode": np.asarray(rows["episode"], dtype=np.int64),
            "terminated": np.asarray(rows["terminated"], dtype=bool),
            "truncated": np.asarray(rows["truncated"], dtype=bool),
            "reward": np.asarray(rows["reward"], dtype=np.float64),
        }


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


def _policy_factory(name: str) -> Callable[..., Policy]:
    def factory(env: EnvAdapter, **kwargs) -> Policy:
        return environments.make_policy(name, env, **kwargs)
    factory.__name__ = f"{name}_policy"
    return factory


POLICIES: dict[str, Callable[..., Policy]] = {name: _policy_factory(name)
                                              for name in environments.policy_names()}
"""Behaviour policies by name (each dispatches on the adapter's environment)."""

LEARNERS: dict[str, Callable[..., SACLearner]] = {
    "sac": SACLearner,
}


def policy_names() -> tuple[str, ...]:
    """Names of the registered data sources: the policies, then the learners."""
    return tuple(POLICIES) + tuple(LEARNERS)


def make_learner(name: str, env: EnvAdapter, **kwargs) -> SACLearner:
    """The registered learning data source ``name`` for environment adapter ``env``."""
    try:
        factory = LEARNERS[name]
    except KeyError:
        raise ValueError(f"unknown learning source {name!r}; valid: {', '.join(LEARNERS)}") from None
    return factory(env, **kwargs)


def make_policy(name: str, env: EnvAdapter, **kwargs) -> Policy:
    """The registered policy ``name`` for environment adapter ``env``."""
    if name in LEARNERS:
        raise ValueError(f"{name!r} is a learning data source, not a policy(x, rng): "
                         f"use make_learner (data.collect does)")
    return environments.make_policy(name, env, **kwargs)
