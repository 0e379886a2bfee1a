"""Rewards of the planning tasks: a compatible path to :mod:`cartan.harness.environments`.

Each environment's task (the reward the planner maximises on batched torch tensors, the
environment's own step reward, the success flags) now lives in its environment's module:
:mod:`cartan.harness.environments.parking` (:class:`ParkingTask`, highway-env's
``compute_reward`` with the geometric crash test) and
:mod:`cartan.harness.environments.reacher` (:class:`ReacherTask`, gymnasium's
``reward_dist + reward_ctrl``). :func:`make_task` finds it through the registry.
"""

from __future__ import annotations

from cartan.harness.environments import PlanTask, make_task, planning_names
from cartan.harness.environments.parking import (DISC_OFFSET, DISC_RADIUS, PARKING_P,
                                                 WALL_INNER, ParkingTask, parking_collisions,
                                                 parking_config, parking_goal_reward)
from cartan.harness.environments.reacher import ReacherTask, reacher_reward

__all__ = ["PlanTask", "ParkingTask", "parking_collisions", "ReacherTask", "TASKS", "make_task",
           "parking_goal_reward", "parking_config", "reacher_reward", "PARKING_P", "WALL_INNER",
           "DISC_OFFSET", "DISC_RADIUS"]

TASKS = {name: type(make_task(name)) for name in planning_names()}
"""The named environments with a planning task, and its class."""
