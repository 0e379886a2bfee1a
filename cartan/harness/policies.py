"""Behaviour policies used to collect transition data.

A policy is made for one environment adapter (:mod:`cartan.harness.envs`) and maps a state
vector to a control vector: ``policy(x, rng) -> u``. Every random draw comes from the
``numpy.random.Generator`` passed in; no policy touches global random state. ``policy.reset(rng)``
is called at the start of each episode.

Registered policies:

* ``random``: uniform in the action box.
* ``goal``: noisy goal-seeking control. For ``parking``, each car follows a pure-pursuit path
  onto the approach line of its own parking spot and into it, with speed control that slows
  down near the spot and a simple yield rule between the cars. For ``reacher``, a
  Jacobian-transpose PD controller on the fingertip-to-target error. Gaussian noise is added
  and the result is clipped to the action box.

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
from cartan.harness.envs import PARKING_SCALES, EnvAdapter, ObservationAdapter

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
# Parking: pure pursuit toward each car's own spot
# --------------------------------------------------------------------------------------------

# Constants of highway-env's car model and ContinuousAction (kinematic bicycle, length 5 m).
_CAR_LENGTH = 5.0
_MAX_STEERING = np.pi / 4  # steering action 1 = 45 degrees
_MAX_ACCELERATION = 5.0  # acceleration action 1 = 5 m/s^2


# Free area of the parking lot: walls stand at |x| = 35 and |y| = 21 (1 m thick).
_FREE_X, _FREE_Y = 32.0, 19.5
_WALL_LOOKAHEAD = 4.0


def _wrap(angle: float) -> float:
    return (angle + np.pi) % (2 * np.pi) - np.pi


class ParkingGoalPolicy(Policy):
    """Noisy goal-seeking driver for the two-car parking environment.

    For each car, with its goal spot at ``g`` and the spot's heading ``hg``:

    * The car aims at a "carrot" on the spot's approach line (the line through ``g`` along
      ``hg``): ``lookahead`` metres beyond the car's projection on that line, but held back
      by ``approach_slope`` metres per metre of lateral offset (and never behind the lot's
      centre line), so that the car lines up with the spot before it enters, and at most 3 m
      past the spot's centre, so that it stays aligned while it drives in.
    * Steering is pure pursuit: the curvature ``2 sin(alpha) / min(distance, lookahead)``
      toward the carrot (full lock when the carrot is behind), converted to a steering angle
      through the bicycle model (``beta = arctan(tan(delta)/2)``, curvature
      ``= sin(beta) / (L/2)``).
    * The target speed is proportional to what is left of the approach (capped at
      ``max_speed``), so the car slows down and stops in the spot; past the spot's centre it
      creeps back. The acceleration is proportional to the speed error.
    * Recovery: a car that is in its spot but more than 30 degrees off the spot's heading
      backs out while turning toward it; a car about to hit a wall backs up.
    * The cars yield: a car brakes when a constant-velocity prediction over the next two
      seconds brings the other car, ahead of it, within 5 m (car 1) or 7 m (car 2, which
      thus gives way first and breaks deadlocks).
    * Gaussian noise of standard deviation ``noise`` is added to every action component,
      and the result is clipped to [-1, 1].
    """

    name = "goal"

    def __init__(
        self,
        env: EnvAdapter,
        noise: float = 0.2,
        lookahead: float = 6.0,
        max_speed: float = 4.0,
        speed_gain: float = 0.5,
        accel_gain: float = 1.5,
        approach_slope: float = 2.0,
    ) -> None:
        super().__init__(env)
        if env.name != "parking":
            raise ValueError(f"ParkingGoalPolicy needs the parking environment, got {env.name!r}")
        self.noise = float(noise)
        self.lookahead = float(lookahead)
        self.max_speed = float(max_speed)
        self.speed_gain = float(speed_gain)
        self.accel_gain = float(accel_gain)
        self.approach_slope = float(approach_slope)

    @property
    def config(self) -> dict:
        return {
            "name": self.name,
            "noise": self.noise,
            "lookahead": self.lookahead,
            "max_speed": self.max_speed,
            "speed_gain": self.speed_gain,
            "accel_gain": self.accel_gain,
            "approach_slope": self.approach_slope,
        }

    @staticmethod
    def _unscale(block: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """Position (m), signed speed (m/s) and unit heading of one 6-number block."""
        b = block * PARKING_SCALES
        heading = b[4:6] / max(np.hypot(b[4], b[5]), 1e-12)
        return b[0:2], float(b[2:4] @ heading), heading

    def _drive(self, x: np.ndarray, k: int) -> np.ndarray:
        """Noise-free (acceleration, steering) action of car ``k`` (0 or 1)."""
        pos, speed, heading = self._unscale(x[6 * k : 6 * k + 6])
        goal, _, goal_heading = self._unscale(x[12 + 6 * k : 18 + 6 * k])

        # Coordinates in the spot's frame: along the approach line and across it.
        normal = np.array([-goal_heading[1], goal_heading[0]])
        rel = pos - goal
        along, lateral = float(rel @ goal_heading), float(rel @ normal)
        carrot_along = min(along + self.lookahead, max(3.0 - self.approach_slope * abs(lateral), -14.0))
        carrot = goal + carrot_along * goal_heading

        # Pure pursuit toward the carrot.
        to_carrot = carrot - pos
        dist = float(np.hypot(*to_carrot))
        alpha = _wrap(np.arctan2(to_carrot[1], to_carrot[0]) - np.arctan2(heading[1], heading[0]))
        if dist < 1.5:  # at the spot: hold the wheels straight
            curvature = 0.0
        elif abs(alpha) < np.pi / 2:
            # (a far carrot is treated as if it were at `lookahead`, to turn toward it early)
            curvature = 2.0 * np.sin(alpha) / min(dist, self.lookahead)
        else:  # carrot behind the car: turn as hard as possible toward it
            curvature = np.sign(alpha) * 1e3
        beta = np.arcsin(np.clip(curvature * _CAR_LENGTH / 2, -1.0, 1.0))
        steering = np.arctan(2.0 * np.tan(beta)) / _MAX_STEERING

        # Speed: proportional to what is left of the approach, so the car slows down and stops
        # in the spot; past the spot's centre it creeps back.
        if along < 0:
            remaining = -along + abs(lateral)
            target_speed = min(self.max_speed, self.speed_gain * remaining)
        else:
            remaining = abs(lateral)
            target_speed = -min(1.0, self.speed_gain * along)

        # Yield: brake when the other car would come close within the next two seconds
        # (constant-velocity prediction); car 2 keeps the larger margin, which breaks ties.
        other = x[6 * (1 - k) : 6 * (1 - k) + 6] * PARKING_SCALES
        t = np.linspace(0.0, 2.0, 9)[:, None]
        own_path = pos + t * speed * heading
        other_path = other[0:2] + t * other[2:4]
        closest = float(np.min(np.hypot(*(other_path - own_path).T)))
        ahead = float((other[0:2] - pos) @ heading) * np.sign(speed or 1.0) > 0
        if ahead and closest < (5.0 if k == 0 else 7.0):
            target_speed = 0.0

        # Retry: in the spot but badly aligned, back out while turning toward the spot's heading
        # (reversing flips the sign of the steering's effect on the heading).
        heading_error = _wrap(
            np.arctan2(heading[1], heading[0]) - np.arctan2(goal_heading[1], goal_heading[0])
        )
        if along > -2.5 and abs(lateral) < 2.5 and abs(heading_error) > np.radians(30):
            target_speed = -1.5
            steering = float(np.clip(2.0 * heading_error, -1.0, 1.0))

        # Walls: if the point a few metres ahead is outside the free area (and the car is not
        # finishing its own spot), back up while turning toward the carrot.
        front = pos + _WALL_LOOKAHEAD * heading
        if remaining > 3.0 and (abs(front[0]) > _FREE_X or abs(front[1]) > _FREE_Y):
            target_speed = -2.0
            steering = -np.sign(alpha)
        accel = self.accel_gain * (target_speed - speed) / _MAX_ACCELERATION
        return np.array([accel, steering])

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        u = np.concatenate([self._drive(x, 0), self._drive(x, 1)])
        if self.noise > 0:
            u = u + self.noise * rng.standard_normal(u.shape)
        return self._clip(u)


# --------------------------------------------------------------------------------------------
# Reacher: Jacobian-transpose PD control of the fingertip
# --------------------------------------------------------------------------------------------

# Reacher link lengths (body1 sits 0.1 from body0, the fingertip 0.11 from body1).
_LINK1, _LINK2 = 0.1, 0.11


class ReacherGoalPolicy(Policy):
    """Noisy PD controller that moves the Reacher fingertip to the target.

    With joint angles ``q`` (from the cos/sin entries), joint velocities ``qdot`` and the
    fingertip-minus-target error ``e`` (all in the observation), the torque is
    ``u = -kp * J(q)^T e - kd * qdot + noise``, clipped to [-1, 1], where ``J`` is the
    Jacobian of the fingertip position of the two-link arm.
    """

    name = "goal"

    def __init__(self, env: EnvAdapter, noise: float = 0.2, kp: float = 50.0, kd: float = 0.1) -> None:
        super().__init__(env)
        if env.name not in ("reacher", "reacher_v5"):
            raise ValueError(f"ReacherGoalPolicy needs a reacher environment, got {env.name!r}")
        self.noise = float(noise)
        self.kp = float(kp)
        self.kd = float(kd)

    @property
    def config(self) -> dict:
        return {"name": self.name, "noise": self.noise, "kp": self.kp, "kd": self.kd}

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        q1 = np.arctan2(x[2], x[0])
        q12 = q1 + np.arctan2(x[3], x[1])
        qdot = x[6:8]
        err = x[8:10]
        jac = np.array(
            [
                [-_LINK1 * np.sin(q1) - _LINK2 * np.sin(q12), -_LINK2 * np.sin(q12)],
                [_LINK1 * np.cos(q1) + _LINK2 * np.cos(q12), _LINK2 * np.cos(q12)],
            ]
        )
        u = -self.kp * (jac.T @ err) - self.kd * qdot
        if self.noise > 0:
            u = u + self.noise * rng.standard_normal(u.shape)
        return self._clip(u)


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


def _goal_policy(env: EnvAdapter, **kwargs) -> Policy:
    if env.name == "parking":
        return ParkingGoalPolicy(env, **kwargs)
    if env.name in ("reacher", "reacher_v5"):
        return ReacherGoalPolicy(env, **kwargs)
    raise ValueError(f"no goal policy for environment {env.name!r}; use --policy random")


POLICIES: dict[str, Callable[..., Policy]] = {
    "random": RandomPolicy,
    "goal": _goal_policy,
}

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
    try:
        factory = POLICIES[name]
    except KeyError:
        if name in LEARNERS:
            raise ValueError(f"{name!r} is a learning data source, not a policy(x, rng): "
                             f"use make_learner (data.collect does)") from None
        raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(POLICIES)}") from None
    return factory(env, **kwargs)
