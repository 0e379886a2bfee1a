"""highway-env ``parking-v0`` with two controlled cars: everything cartan knows about it.

* **Adapter** (:class:`ParkingAdapter`): the paper's 24-dim state (car1, car2, goal1, goal2, six
  numbers each), four controls, state setting for ``cartan check-symmetry``. It has a numpy
  fast path: highway-env computes its ``KinematicsGoal`` observation through pandas four times
  per step, which dominates the run time. With ``fast=True`` (the default) the adapter advances
  the simulator itself (the same two calls ``AbstractEnv.step`` makes: advance the clock,
  ``_simulate``) and computes the observation, the termination and the truncation with numpy
  from the controlled vehicles and their goals. The numbers are the same as the official ones
  (see ``tests/test_harness_data.py``); ``fast=False`` uses the official ``env.step``.
* **Scripted policy** ``goal`` (:class:`ParkingGoalPolicy`): each car follows a pure-pursuit
  path onto the approach line of its own parking spot and into it, with speed control that
  slows down near the spot and a simple yield rule between the cars; Gaussian noise is added
  and the result clipped to the action box.
* **Reward and success** (:class:`ParkingTask`). Its goal reward is
  ``ParkingEnv.compute_reward``: ``-(sum_i w_i |achieved_i - desired_i|)^p`` with
  ``w = reward_weights = (1, 0.3, 0, 0, 0.02, 0.02)`` and ``p = 0.5``, applied to the scaled
  observation; a car is parked when that reward exceeds ``-success_goal_reward`` (0.12),
  ``ParkingEnv._is_success``. The weights and the threshold are read from
  ``ParkingEnv.default_config()``. The environment's own step reward is car 1's goal reward
  (its parking observation sees the first controlled car only) plus ``collision_reward`` (-5)
  per crashed car. The planner maximises the sum of both cars' goal rewards plus
  ``collision_reward`` per *predicted* crash: the models predict states, not crash flags, so a
  crash is read off the predicted state geometrically (a car's footprint touching a wall or
  the other car, :func:`parking_collisions`).
* **Defaults**: the per-object SE(2) frame (specs/parking.yaml) and the one-frame arm's
  (specs/parking_joint.yaml), width 128, goal and random data of 40,000 transitions, a
  12,000-update cap.

highway-env and torch are imported only where they are used.
"""

from __future__ import annotations

import copy
import functools

import numpy as np

from cartan.harness.environments._base import EnvAdapter, PlanTask, Policy, is_tensor
from cartan.harness.environments._registry import EnvDefaults, Environment, register

__all__ = ["PARKING_FEATURES", "PARKING_SCALES", "PARKING_COMPONENTS", "PARKING_BLOCKS",
           "PARKING_CONFIG", "parking_observation", "ParkingAdapter", "ParkingGoalPolicy",
           "parking_config", "parking_goal_reward", "parking_collisions", "ParkingTask",
           "ENVIRONMENT"]

# --------------------------------------------------------------------------------------------
# Adapter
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

    def _build(self):
        import gymnasium as gym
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
# Scripted policy: pure pursuit toward each car's own spot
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
# Reward and success
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def parking_config() -> dict:
    """highway-env's own reward settings of ``parking-v0``: ``reward_weights``,
    ``success_goal_reward``, ``collision_reward`` (from ``ParkingEnv.default_config()``)."""
    from highway_env.envs.parking_env import ParkingEnv

    c = ParkingEnv.default_config()
    return {"reward_weights": tuple(float(w) for w in c["reward_weights"]),
            "success_goal_reward": float(c["success_goal_reward"]),
            "collision_reward": float(c["collision_reward"])}


PARKING_P = 0.5  # the exponent ParkingEnv.compute_reward uses by default


def parking_goal_reward(achieved, desired, weights=None, p: float = PARKING_P):
    """``ParkingEnv.compute_reward`` batched: achieved, desired (..., 6) -> (...,); torch in,
    torch out (numpy in, numpy out)."""
    w = parking_config()["reward_weights"] if weights is None else weights
    if is_tensor(achieved):
        import torch

        wt = torch.as_tensor(w, dtype=achieved.dtype, device=achieved.device)
        return -((achieved - desired).abs() @ wt) ** p
    return -np.power(np.abs(np.asarray(achieved) - np.asarray(desired)) @ np.asarray(w), p)



# The lot (ParkingEnv._create_vehicles): walls of thickness 1 centred at x = +-35 m, y = +-21 m;
# a car (Vehicle.LENGTH x WIDTH = 5 m x 2 m) is covered by two discs of radius 1.45 m centred
# 1.5 m ahead of and behind its centre (they cover its corners, 1.41 m from a centre).
WALL_INNER = (34.5, 20.5)
DISC_OFFSET, DISC_RADIUS = 1.5, 1.45


def parking_collisions(x) -> torch.Tensor:
    """Predicted crash of each car, (..., 2) in {0, 1}, from a batch of parking states (..., 24):
    a car's disc reaches a wall, or a disc of car 1 overlaps one of car 2. A geometric stand-in
    for highway-env's crash flags (which the models do not predict), for the planner only."""
    import torch

    cars = x[..., :12].unflatten(-1, (2, 6))  # (..., car, feature)
    pos, heading = cars[..., 0:2] * 100.0, cars[..., 4:6]
    discs = torch.stack([pos + DISC_OFFSET * heading, pos - DISC_OFFSET * heading], -2)
    wall = torch.as_tensor(WALL_INNER, dtype=x.dtype, device=x.device)
    hits_wall = ((discs.abs() + DISC_RADIUS) > wall).flatten(-2).any(-1)  # (..., car)
    gap = discs[..., 0, :, None, :] - discs[..., 1, None, :, :]  # (..., disc1, disc2, 2)
    touch = ((gap * gap).sum(-1) < (2 * DISC_RADIUS) ** 2).flatten(-2).any(-1, keepdim=True)
    return (hits_wall | touch).to(x.dtype)


class ParkingTask(PlanTask):
    """Two-car parking: plan for the sum of both cars' goal rewards plus highway-env's
    ``collision_reward`` (-5) per predicted crash (:func:`parking_collisions`; ``collisions=False``
    leaves it out); success: car 1 parked (the environment's own test, on its controlled car 0),
    and both parked at the same step. The closed loop goes on after car 1 parks (where the
    environment's episode ends) until both are parked, a car crashes or ``max_steps`` (100
    control steps, 20 s; the environment's own limit is 500)."""

    name = "parking"
    success_names = ("car1", "both")
    max_steps = 100

    def __init__(self, collisions: bool = True):
        self.collisions = bool(collisions)

    def reward(self, x, u, x_next):
        blocks = x_next.unflatten(-1, (4, 6))  # car1, car2, goal1, goal2; both cars at once
        r = parking_goal_reward(blocks[..., 0:2, :], blocks[..., 2:4, :]).sum(-1)
        if self.collisions:
            r = r + parking_config()["collision_reward"] * parking_collisions(x_next).sum(-1)
        return r

    def step_reward(self, x, u, x_next, info) -> float:
        x_next = np.asarray(x_next, dtype=np.float64)
        crashed = sum(bool(c) for c in info.get("crashed", ()))
        return float(parking_goal_reward(x_next[0:6], x_next[12:18])
                     + parking_config()["collision_reward"] * crashed)

    def parked(self, x) -> tuple[bool, bool]:
        """``ParkingEnv._is_success`` of each car in state ``x`` (24,)."""
        x = np.asarray(x, dtype=np.float64)
        threshold = -parking_config()["success_goal_reward"]
        return (bool(parking_goal_reward(x[0:6], x[12:18]) > threshold),
                bool(parking_goal_reward(x[6:12], x[18:24]) > threshold))

    def flags(self, x_next, info) -> dict:
        car1, car2 = self.parked(x_next)
        return {"car1": car1, "both": car1 and car2}

    def finished(self, flags: dict, info: dict) -> bool:
        return bool(flags["both"] or any(info.get("crashed", ())))



ENVIRONMENT = register(Environment(
    name="parking",
    adapter=ParkingAdapter,
    policies={"goal": ParkingGoalPolicy},
    task=ParkingTask,
    spec="specs/parking.yaml",
    description="highway-env parking-v0, two controlled cars (24 -> 4 under SE(2) per object)",
    defaults=EnvDefaults({"symmetric": "generated/parking_torch.py",
                          "joint": "generated/parking_joint_torch.py"},
                         width=128, transitions=40_000, collect_workers=2, updates=12_000,
                         sweep_arms=("baseline", "symmetric")),
))
