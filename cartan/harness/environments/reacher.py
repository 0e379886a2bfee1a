"""gymnasium MuJoCo Reacher (``reacher``: Reacher-v4, the paper's 11-dim layout; ``reacher_v5``:
Reacher-v5, 10 dims): everything cartan knows about them.

* **Adapters** (:class:`ReacherAdapter`, :class:`ReacherV5Adapter`): the state is the
  environment's observation vector; state setting from the joint angles, velocities and target.
* **Scripted policy** ``goal`` (:class:`ReacherGoalPolicy`): a noisy Jacobian-transpose PD
  controller on the fingertip-to-target error.
* **Reward and success** (:class:`ReacherTask`): ``reward_dist + reward_ctrl`` with
  ``reward_dist = -|fingertip - target|`` and ``reward_ctrl = -|u|^2``, the distance read off the
  observation's last entries (fingertip - target: x, y and for v4 the z that is always 0). v4
  (``reacher_v4.py``) measures the distance *before* simulating the step, so it comes from
  ``x``; v5 (``reacher_v5.py``, default weights 1 and 1) measures it after, from ``x_next``.
  Reacher has no success test of its own; *reached* is this project's: the fingertip within
  2 cm of the target at the episode's last step.
* **Defaults**: specs/reacher.yaml (specs/reacher_v5.yaml), width 64 (the paper's), 50,000
  transitions per dataset, a 20,000-update cap; reacher also collects a SAC replay buffer.

gymnasium and torch are imported only where they are used.
"""

from __future__ import annotations

import warnings

import numpy as np

from cartan.harness.environments._base import (ObservationAdapter, PlanTask, Policy, is_tensor,
                                               set_mujoco_state)
from cartan.harness.environments._registry import EnvDefaults, Environment, register

__all__ = ["ReacherAdapter", "ReacherV5Adapter", "ReacherGoalPolicy", "reacher_reward",
           "ReacherTask", "ENVIRONMENT", "ENVIRONMENT_V5"]

# --------------------------------------------------------------------------------------------
# Adapters
# --------------------------------------------------------------------------------------------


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

    def _build(self):
        import gymnasium as gym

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



class ReacherV5Adapter(ReacherAdapter):
    """gymnasium MuJoCo ``Reacher-v5``: the v4 layout without the constant z entry (10 dims)."""

    name = "reacher_v5"
    env_id = "Reacher-v5"
    state_names = tuple(f"x{i}" for i in range(1, 11))



# --------------------------------------------------------------------------------------------
# Scripted policy: Jacobian-transpose PD control of the fingertip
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
# Reward and success
# --------------------------------------------------------------------------------------------


def reacher_reward(x, u):
    """gymnasium Reacher's step reward from the state before the step: x (..., 10 or 11),
    u (..., 2) -> (...,) = -|x[..., 8:]| - |u|^2 (torch or numpy)."""
    if is_tensor(x):
        import torch

        return -torch.linalg.vector_norm(x[..., 8:], dim=-1) - (u * u).sum(dim=-1)
    x, u = np.asarray(x), np.asarray(u)
    return -np.linalg.norm(x[..., 8:], axis=-1) - np.sum(u * u, axis=-1)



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



def _v5_task() -> ReacherTask:
    task = ReacherTask(distance_after=True)
    task.name = "reacher_v5"
    return task


# sac: a Soft Actor-Critic agent's replay buffer, trained from scratch for as many steps
# as the data set has transitions (about 20 ms of CPU per step: 10k steps, not 50k)
ENVIRONMENT = register(Environment(
    name="reacher",
    adapter=ReacherAdapter,
    policies={"goal": ReacherGoalPolicy},
    task=ReacherTask,
    spec="specs/reacher.yaml",
    description="gymnasium MuJoCo Reacher-v4, the paper's 11-dim layout (11 -> 6 under SO(2))",
    defaults=EnvDefaults({"symmetric": "generated/reacher_torch.py"}, width=64,
                         sources=("goal", "random", "sac"), transitions=50_000,
                         updates=20_000, source_transitions={"sac": 10_000}),
))

ENVIRONMENT_V5 = register(Environment(
    name="reacher_v5",
    adapter=ReacherV5Adapter,
    policies={"goal": ReacherGoalPolicy},
    task=_v5_task,
    spec="specs/reacher_v5.yaml",
    description="gymnasium MuJoCo Reacher-v5 (10 dims)",
    defaults=EnvDefaults({"symmetric": "generated/reacher_v5_torch.py"}, width=64,
                         transitions=50_000, updates=20_000),
))
