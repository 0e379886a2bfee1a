"""Rewards of the planning tasks, computed from (predicted) states, vectorized in torch.

Each task holds the reward the planner maximises, ``reward(x, u, x_next) -> (...,)`` on batched
torch tensors (the environment's own reward, read off the observation), and what the closed
loop reports: the environment's own step reward on the real transition (numpy) and success
flags.

**parking** (highway-env ``parking-v0``, the harness's two-car state: car1, car2, goal1, goal2,
six numbers each, already divided by the observation's scales as highway-env does). Its goal
reward is ``ParkingEnv.compute_reward``: ``-(sum_i w_i |achieved_i - desired_i|)^p`` with
``w = reward_weights = (1, 0.3, 0, 0, 0.02, 0.02)`` and ``p = 0.5``, applied to the scaled
observation; a car is parked when that reward exceeds ``-success_goal_reward`` (0.12),
``ParkingEnv._is_success``. The weights and the threshold are read from
``ParkingEnv.default_config()``. The environment's own step reward is car 1's goal reward
(its parking observation sees the first controlled car only) plus ``collision_reward`` (-5) per
crashed car. The planner maximises the sum of both cars' goal rewards plus ``collision_reward``
per *predicted* crash: the models predict states, not crash flags, so a crash is read off the
predicted state geometrically (a car's footprint touching a wall or the other car,
:func:`parking_collisions`).

**reacher** (gymnasium MuJoCo ``Reacher-v4``/``-v5``): ``reward_dist + reward_ctrl`` with
``reward_dist = -|fingertip - target|`` and ``reward_ctrl = -|u|^2``, the distance read off the
observation's last entries (fingertip - target: x, y and for v4 the z that is always 0). v4
(``reacher_v4.py``) measures the distance *before* simulating the step, so it comes from ``x``;
v5 (``reacher_v5.py``, default weights 1 and 1) measures it after, from ``x_next``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = ["PlanTask", "ParkingTask", "parking_collisions", "ReacherTask", "TASKS", "make_task", "parking_goal_reward",
           "parking_config", "reacher_reward"]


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
    if isinstance(achieved, torch.Tensor):
        wt = torch.as_tensor(w, dtype=achieved.dtype, device=achieved.device)
        return -((achieved - desired).abs() @ wt) ** p
    return -np.power(np.abs(np.asarray(achieved) - np.asarray(desired)) @ np.asarray(w), p)


def reacher_reward(x, u):
    """gymnasium Reacher's step reward from the state before the step: x (..., 10 or 11),
    u (..., 2) -> (...,) = -|x[..., 8:]| - |u|^2 (torch or numpy)."""
    if isinstance(x, torch.Tensor):
        return -torch.linalg.vector_norm(x[..., 8:], dim=-1) - (u * u).sum(dim=-1)
    x, u = np.asarray(x), np.asarray(u)
    return -np.linalg.norm(x[..., 8:], axis=-1) - np.sum(u * u, axis=-1)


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


# The lot (ParkingEnv._create_vehicles): walls of thickness 1 centred at x = +-35 m, y = +-21 m;
# a car (Vehicle.LENGTH x WIDTH = 5 m x 2 m) is covered by two discs of radius 1.45 m centred
# 1.5 m ahead of and behind its centre (they cover its corners, 1.41 m from a centre).
WALL_INNER = (34.5, 20.5)
DISC_OFFSET, DISC_RADIUS = 1.5, 1.45


def parking_collisions(x) -> torch.Tensor:
    """Predicted crash of each car, (..., 2) in {0, 1}, from a batch of parking states (..., 24):
    a car's disc reaches a wall, or a disc of car 1 overlaps one of car 2. A geometric stand-in
    for highway-env's crash flags (which the models do not predict), for the planner only."""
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


class ReacherTask(PlanTask):
    """Reacher: plan for gymnasium's reward over the horizon; success (this project's criterion,
    not the environment's: Reacher has none): the fingertip within ``REACHED`` (2 cm) of the
    target at the episode's last state. ``distance_after``: v5's reward (distance after the
    step) instead of v4's (before)."""

    name = "reacher"
    success_names = ("reached",)
    success_at_end = True
    max_steps = 50
    REACHED = 0.02

    def __init__(self, distance_after: bool = False):
        self.distance_after = bool(distance_after)

    def reward(self, x, u, x_next):
        return reacher_reward(x_next if self.distance_after else x, u)

    def step_reward(self, x, u, x_next, info) -> float:
        x = x_next if self.distance_after else x
        return float(reacher_reward(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)))

    def flags(self, x_next, info) -> dict:
        return {"reached": bool(np.linalg.norm(np.asarray(x_next)[8:]) < self.REACHED)}


TASKS = {"parking": ParkingTask, "reacher": ReacherTask, "reacher_v5": ReacherTask}


def make_task(env: str) -> PlanTask:
    """The planning task of environment ``env``; ``ValueError`` for one without a task."""
    if env not in TASKS:
        raise ValueError(f"no planning task for environment {env!r}; planning supports "
                         f"{', '.join(TASKS)}")
    if env == "reacher_v5":
        task = ReacherTask(distance_after=True)
        task.name = env
        return task
    return TASKS[env]()
