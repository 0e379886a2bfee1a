"""Environment adapters for the dynamics-learning harness.

Each adapter wraps one gymnasium environment behind the small interface the data layer needs:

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

Registered adapters: ``parking`` (highway-env ``parking-v0`` with two controlled cars, state laid
out as in the paper: car1, car2, goal1, goal2, six numbers each) and ``reacher`` / ``reacher_v5``
(gymnasium MuJoCo ``Reacher-v4`` with 11 dims, the paper's layout, and ``Reacher-v5`` with 10)
and ``ant`` (gymnasium MuJoCo ``Ant-v5`` observing its 29-number qpos and qvel; a 3D body with a
quaternion attitude, symmetric under yaw and planar translation, specs/ant.yaml).
Any other gymnasium environment is ``gym:<ID>`` with a cartan spec whose state is the
environment's observation (:class:`GymAdapter`; see docs/own_env.md).

The parking adapter has a numpy fast path: highway-env computes its ``KinematicsGoal``
observation through pandas four times per step, which dominates the run time. With
``fast=True`` (the default) the adapter advances the simulator itself (the same two calls
``AbstractEnv.step`` makes: advance the clock, ``_simulate``) and computes the observation, the
termination and the truncation with numpy from the controlled vehicles and their goals. The
numbers are the same as the official ones (see ``tests/test_harness_data.py``); ``fast=False``
uses the official ``env.step``.
"""

from __future__ import annotations

import copy
import warnings
from typing import Callable

import gymnasium as gym
import numpy as np

from cartan.errors import CartanError
from cartan.harness.config import GYM_PREFIX, check_env_name

__all__ = [
    "EnvAdapter",
    "ParkingAdapter",
    "ReacherAdapter",
    "ReacherV5Adapter",
    "AntAdapter",
    "GymAdapter",
    "set_mujoco_state",
    "ENVS",
    "env_names",
    "make_env",
    "PARKING_SCALES",
    "parking_observation",
]

# --------------------------------------------------------------------------------------------
# Common interface
# --------------------------------------------------------------------------------------------


class EnvAdapter:
    """Base class: a gymnasium environment seen as ``x_next = F(x, u)`` with episode flags."""

    name: str = ""
    env_id: str = ""
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.env: gym.Env | None = None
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

    def make(self, seed: int | None = None) -> gym.Env:
        """Build (or rebuild) the underlying environment; seed it when ``seed`` is given."""
        if self.env is not None:
            self.env.close()
        self.env = self._build()
        if seed is not None:
            self.env.reset(seed=int(seed))
        return self.env

    def _build(self) -> gym.Env:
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

    def _require_env(self) -> gym.Env:
        if self.env is None:
            self.make()
        return self.env


# --------------------------------------------------------------------------------------------
# highway-env parking with two controlled cars
# --------------------------------------------------------------------------------------------

PARKING_FEATURES = ("x", "y", "vx", "vy", "cos_h", "sin_h")
"""Features of highway-env's KinematicsGoal observation, in order."""

PARKING_SCALES = np.array([100.0, 100.0, 5.0, 5.0, 1.0, 1.0])
"""highway-env divides each KinematicsGoal feature by these (its ``normalize`` flag is ignored)."""

PARKING_COMPONENTS = ("y", "z", "v_y", "v_z", "h_y", "h_z")
"""The paper's names for the six features of one car or goal: position, velocity, heading."""

PARKING_BLOCKS = ("car1", "car2", "goal1", "goal2")

PARKING_CONFIG = {
    "controlled_vehicles": 2,
    "observation": {
        "type": "MultiAgentObservation",
        "observation_config": {
            "type": "KinematicsGoal",
            "features": list(PARKING_FEATURES),
            "scales": PARKING_SCALES.tolist(),
        },
    },
    "action": {
        "type": "MultiAgentAction",
        "action_config": {"type": "ContinuousAction"},
    },
}


def parking_observation(core) -> np.ndarray:
    """The 24-dim parking state computed with numpy from a highway-env ``ParkingEnv``.

    ``core`` is the unwrapped environment. The layout is [car1, car2, goal1, goal2], each
    block ``(x, y, vx, vy, cos_h, sin_h) / PARKING_SCALES``, exactly what highway-env's
    ``MultiAgentObservation`` of ``KinematicsGoal`` gives as ``observation`` (cars) and
    ``desired_goal`` (goals), without going through pandas.
    """
    blocks = []
    for vehicle in core.controlled_vehicles:
        pos, vel, direction = vehicle.position, vehicle.velocity, vehicle.direction
        blocks.append([pos[0], pos[1], vel[0], vel[1], direction[0], direction[1]])
    for vehicle in core.controlled_vehicles:
        goal = vehicle.goal
        # highway-env's RoadObject.to_dict reports zero velocity for a landmark.
        blocks.append(
            [goal.position[0], goal.position[1], 0.0, 0.0, np.cos(goal.heading), np.sin(goal.heading)]
        )
    return (np.array(blocks, dtype=np.float64) / PARKING_SCALES).reshape(-1)


class ParkingAdapter(EnvAdapter):
    """highway-env ``parking-v0`` with two controlled cars and the paper's 24-dim state.

    State: [car1 (6), car2 (6), goal1 (6), goal2 (6)], each block
    ``(y, z, v_y, v_z, h_y, h_z)`` = position / 100, velocity / 5, (cos, sin) of heading.
    Control: [car1 acceleration, car1 steering, car2 acceleration, car2 steering] in [-1, 1].
    Episodes end (``terminated``) when any car crashes or when car 1 reaches its goal (the
    environment's built-in success test looks at car 1 only); they are truncated after the
    configured duration (100 s = 500 steps).
    """

    name = "parking"
    env_id = "parking-v0"
    state_names = tuple(f"{b}_{c}" for b in PARKING_BLOCKS for c in PARKING_COMPONENTS)
    control_names = (
        "car1_acceleration",
        "car1_steering",
        "car2_acceleration",
        "car2_steering",
    )

    def __init__(self, fast: bool = True) -> None:
        super().__init__()
        self.fast = bool(fast)

    @property
    def config(self) -> dict:
        return {
            "env_id": self.env_id,
            "config": copy.deepcopy(PARKING_CONFIG),
            "fast_observation": self.fast,
        }

    def _build(self) -> gym.Env:
        import highway_env  # noqa: F401  (registers parking-v0)

        return gym.make(self.env_id, config=copy.deepcopy(PARKING_CONFIG), render_mode=None)

    @property
    def core(self):
        """The unwrapped highway-env ``ParkingEnv``."""
        return self._require_env().unwrapped

    @staticmethod
    def official_state(obs: tuple) -> np.ndarray:
        """The 24-dim state from highway-env's own multi-agent observation tuple."""
        cars = [np.asarray(o["observation"], dtype=np.float64) for o in obs]
        goals = [np.asarray(o["desired_goal"], dtype=np.float64) for o in obs]
        return np.concatenate(cars + goals)

    def reset(self, seed: int | None = None) -> np.ndarray:
        env = self._require_env()
        obs, _ = env.reset(seed=None if seed is None else int(seed))
        self.info = {}
        if self.fast:
            return parking_observation(env.unwrapped)
        return self.official_state(obs)

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        u = self._check_control(u)
        action = (u[0:2].copy(), u[2:4].copy())
        env = self._require_env()
        if not self.fast:
            obs, _, terminated, truncated, info = env.step(action)
            self.info = {"is_success": tuple(bool(s) for s in info["is_success"]),
                         "crashed": tuple(bool(v.crashed) for v in env.unwrapped.controlled_vehicles)}
            return self.official_state(obs), bool(terminated), bool(truncated)

        core = env.unwrapped
        if core.road is None or not core.controlled_vehicles:
            raise RuntimeError("parking: call reset() before step()")
        # The same clock update and simulation AbstractEnv.step performs, without its
        # (pandas-based) observation, reward and info computations.
        core.time += 1 / core.config["policy_frequency"]
        core._simulate(action)
        x = parking_observation(core)
        cars = x[:12].reshape(2, 6)
        goals = x[12:].reshape(2, 6)
        success = tuple(bool(core._is_success(cars[k], goals[k])) for k in range(2))
        crashed = tuple(bool(v.crashed) for v in core.controlled_vehicles)
        # ParkingEnv._is_terminated: any controlled car crashed, or its parking observation
        # (which observes car 1 only) reports success.
        terminated = any(crashed) or success[0]
        truncated = bool(core._is_truncated())
        self.info = {"is_success": success, "crashed": crashed}
        return x, terminated, truncated

    # The lot's walls are at x = +-35 m and y = +-21 m; a car is 5 m long.
    FREE_HALF_EXTENT = np.array([29.0, 15.0])  # metres: a car's centre stays this far in
    FREE_DISTANCE = 8.0  # metres between the two cars' centres

    def set_state(self, x: np.ndarray) -> np.ndarray:
        """Each car's position, heading and speed, each goal's position and heading, from the
        24-dim state; the crash flags are cleared."""
        core = self.core
        if core.road is None or not core.controlled_vehicles:
            raise RuntimeError("parking: call reset() before set_state()")
        blocks = np.asarray(x, dtype=np.float64).reshape(4, 6) * PARKING_SCALES
        for car, b, g in zip(core.controlled_vehicles, blocks[:2], blocks[2:]):
            car.position = b[0:2].copy()
            car.heading = float(np.arctan2(b[5], b[4]))
            car.speed = float(b[2] * np.cos(car.heading) + b[3] * np.sin(car.heading))
            car.crashed, car.impact = False, None
            car.goal.position = g[0:2].copy()
            car.goal.heading = float(np.arctan2(g[5], g[4]))
        return parking_observation(core)

    def admissible(self, x: np.ndarray) -> bool:
        """Both cars well inside the walls and apart from each other (no collision in a step)."""
        cars = np.asarray(x, dtype=np.float64).reshape(4, 6)[:2, :2] * PARKING_SCALES[:2]
        inside = bool(np.all(np.abs(cars) < self.FREE_HALF_EXTENT))
        return inside and float(np.linalg.norm(cars[0] - cars[1])) > self.FREE_DISTANCE


# --------------------------------------------------------------------------------------------
# gymnasium MuJoCo Reacher
# --------------------------------------------------------------------------------------------


class ObservationAdapter(EnvAdapter):
    """A gymnasium environment whose observation vector is the state (float64)."""

    def reset(self, seed: int | None = None) -> np.ndarray:
        env = self._require_env()
        obs, _ = env.reset(seed=None if seed is None else int(seed))
        self.info = {}
        return np.asarray(obs, dtype=np.float64).copy()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        u = self._check_control(u)
        obs, _, terminated, truncated, self.info = self._require_env().step(u)
        return np.asarray(obs, dtype=np.float64).copy(), bool(terminated), bool(truncated)


class ReacherAdapter(ObservationAdapter):
    """gymnasium MuJoCo Reacher; the state is the environment's observation vector.

    ``Reacher-v4`` (11 dims, the paper's layout): cos q1, cos q2, sin q1, sin q2, target x, y,
    qvel1, qvel2, fingertip - target x, y, z (z is always 0). ``Reacher-v5`` drops the z entry.
    Control: the two joint torques in [-1, 1]. Episodes are truncated after 50 steps.
    """

    name = "reacher"
    env_id = "Reacher-v4"
    state_names = tuple(f"x{i}" for i in range(1, 12))
    control_names = ("u1", "u2")

    @property
    def config(self) -> dict:
        return {"env_id": self.env_id, "max_episode_steps": 50}

    def _build(self) -> gym.Env:
        with warnings.catch_warnings():
            # Only the "Reacher-v4 is out of date" notice: v4 is the paper's layout on purpose.
            warnings.filterwarnings("ignore", message=r".*Reacher-v4 is out of date.*")
            return gym.make(self.env_id)


    TARGET_RANGE = 0.27  # the target's slide joints are limited to +-0.27 (reacher.xml)

    def set_state(self, x: np.ndarray) -> np.ndarray:
        """qpos = (the two joint angles from their cos and sin, the target), qvel = (the joint
        velocities, 0, 0); the fingertip entries follow from these."""
        x = np.asarray(x, dtype=np.float64)
        qpos = np.array([np.arctan2(x[2], x[0]), np.arctan2(x[3], x[1]), x[4], x[5]])
        qvel = np.array([x[6], x[7], 0.0, 0.0])
        return set_mujoco_state(self._require_env(), qpos, qvel)

    def admissible(self, x: np.ndarray) -> bool:
        """The target inside its joints' range."""
        return bool(np.all(np.abs(np.asarray(x, dtype=np.float64)[4:6]) < self.TARGET_RANGE))


def set_mujoco_state(env: gym.Env, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``set_state(qpos, qvel)`` on a gymnasium MuJoCo environment, with the constraint solver's
    warm start cleared (so the step from a state does not depend on the step before); returns
    the environment's observation of that state."""
    core = env.unwrapped
    core.set_state(qpos, qvel)
    core.data.qacc_warmstart[:] = 0.0
    return np.asarray(core._get_obs(), dtype=np.float64).copy()


def set_observed_mujoco_state(env: gym.Env, x: np.ndarray) -> np.ndarray:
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


class ReacherV5Adapter(ReacherAdapter):
    """gymnasium MuJoCo ``Reacher-v5``: the v4 layout without the constant z entry (10 dims)."""

    name = "reacher_v5"
    env_id = "Reacher-v5"
    state_names = tuple(f"x{i}" for i in range(1, 11))


# --------------------------------------------------------------------------------------------
# gymnasium MuJoCo Ant
# --------------------------------------------------------------------------------------------

ANT_LEGS = ("hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4")


class AntAdapter(ObservationAdapter):
    """gymnasium MuJoCo ``Ant-v5`` observing its full state: 29 numbers, qpos (torso x, y, z,
    torso quaternion qw, qx, qy, qz, the 8 leg angles) then qvel (torso linear velocity in the
    world frame, angular velocity in the body frame, the 8 leg velocities); no contact forces.

    Control: the 8 torques in [-1, 1], in the model's actuator order (leg 4 first). Episodes end
    when the torso leaves the healthy height range (0.2 to 1 m) and are truncated after
    ``MAX_EPISODE_STEPS`` steps (shorter than gymnasium's 1000, for more varied data).
    """

    name = "ant"
    env_id = "Ant-v5"
    state_names = (("x", "y", "z", "qw", "qx", "qy", "qz") + ANT_LEGS
                   + ("vx", "vy", "vz", "wx", "wy", "wz") + tuple(f"v_{n}" for n in ANT_LEGS))
    control_names = tuple(f"tau_{n}" for n in ANT_LEGS[6:] + ANT_LEGS[:6])
    ENV_KWARGS = {"exclude_current_positions_from_observation": False,
                  "include_cfrc_ext_in_observation": False}
    MAX_EPISODE_STEPS = 200

    @property
    def config(self) -> dict:
        return {"env_id": self.env_id, "env_kwargs": dict(self.ENV_KWARGS),
                "max_episode_steps": self.MAX_EPISODE_STEPS}

    def _build(self) -> gym.Env:
        return gym.make(self.env_id, max_episode_steps=self.MAX_EPISODE_STEPS, **self.ENV_KWARGS)

    def set_state(self, x: np.ndarray) -> np.ndarray:
        return set_observed_mujoco_state(self._require_env(), x)


# --------------------------------------------------------------------------------------------
# Any gymnasium environment, described by a cartan spec
# --------------------------------------------------------------------------------------------

class GymAdapter(ObservationAdapter):
    """Any registered gymnasium environment ``gym:<ID>`` whose observation is a spec's state.

    The spec (a cartan YAML file) names the state components in observation order and the
    control components in action order. The environment is built right away, ``gym.make(ID,
    **env_kwargs)``, and its layout checked: a ``Box`` observation of shape
    ``(len(STATE_NAMES),)`` and a bounded ``Box`` action of shape ``(len(CONTROL_NAMES),)``,
    else a ``CartanError`` naming the environment, the spec and both sizes. The action box is
    the environment's own.
    """

    def __init__(self, env_id: str, spec: str | None = None, env_kwargs: dict | None = None) -> None:
        from cartan import spec as spec_mod

        if not spec:
            raise CartanError(f"cartan: environment {GYM_PREFIX}{env_id} needs --spec SPEC, a "
                              "cartan spec whose state is the observation")
        system = spec_mod.load(spec)
        self.name, self.env_id = GYM_PREFIX + env_id, env_id
        self.spec, self.spec_source, self.spec_digest = str(spec), system.source, system.digest
        self.state_names, self.control_names = system.state_names, system.control_names
        self.env_kwargs = dict(env_kwargs or {})
        super().__init__()
        self.make()

    @property
    def config(self) -> dict:
        return {"env_id": self.env_id, "env_kwargs": self.env_kwargs, "spec": self.spec_source,
                "spec_sha256": self.spec_digest}

    def _build(self) -> gym.Env:
        try:
            env = gym.make(self.env_id, **self.env_kwargs)
        except (gym.error.Error, TypeError, ValueError, ImportError) as exc:
            raise CartanError(f"cartan: cannot make gymnasium environment {self.env_id!r} "
                              f"with {self.env_kwargs}: {exc}") from None
        try:
            self._check_layout(env)
        except CartanError:
            env.close()
            raise
        self.action_low = np.asarray(env.action_space.low, dtype=np.float64).copy()
        self.action_high = np.asarray(env.action_space.high, dtype=np.float64).copy()
        return env

    def set_state(self, x: np.ndarray) -> np.ndarray:
        """For a MuJoCo environment whose observation is qpos followed by qvel (e.g.
        HalfCheetah-v5 or Ant-v5 with their current positions included)."""
        return set_observed_mujoco_state(self._require_env(), x)

    def _check_layout(self, env: gym.Env) -> None:
        for what, space, names, kind in (("observation", env.observation_space, self.state_names,
                                          "state"),
                                         ("action", env.action_space, self.control_names,
                                          "control")):
            shape = getattr(space, "shape", None)
            if not isinstance(space, gym.spaces.Box) or shape != (len(names),):
                raise CartanError(
                    f"cartan: {self.env_id} has {what} space {space} ({_size(shape)} numbers) but "
                    f"{self.spec} declares {len(names)} {kind} components "
                    f"({', '.join(names) or 'none'}); the {kind} must be the {what} vector, "
                    f"in order")
        if not (np.all(np.isfinite(env.action_space.low)) and np.all(np.isfinite(env.action_space.high))):
            raise CartanError(f"cartan: {self.env_id} has an unbounded action space "
                              f"{env.action_space}; the behaviour policies need a bounded box")


def _size(shape) -> str:
    return "?" if shape is None else str(int(np.prod(shape)))


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------

ENVS: dict[str, Callable[..., EnvAdapter]] = {
    "parking": ParkingAdapter,
    "reacher": ReacherAdapter,
    "reacher_v5": ReacherV5Adapter,
    "ant": AntAdapter,
}


def env_names() -> tuple[str, ...]:
    """Names of the registered environment adapters (and ``gym:<ID>`` for any other)."""
    return tuple(ENVS)


def make_env(name: str, **kwargs) -> EnvAdapter:
    """A fresh adapter for environment ``name``: a registered one (not yet built), or
    ``gym:<ID>`` with ``spec=`` and optional ``env_kwargs=`` (built and checked now)."""
    check_env_name(name)
    if name.startswith(GYM_PREFIX):
        return GymAdapter(name[len(GYM_PREFIX):], **kwargs)
    return ENVS[name](**kwargs)
