"""gymnasium MuJoCo ``Ant-v5`` observing its full state (``ant``): everything cartan knows about it.

* **Adapter** (:class:`AntAdapter`): 29 numbers, qpos then qvel (no contact forces); a 3D body
  with a quaternion attitude, symmetric under yaw and planar translation (specs/ant.yaml);
  state setting through MuJoCo's ``set_state``.
* **Scripted policy**: none (``random`` only).
* **Defaults**: specs/ant.yaml, width 128, random data of 50,000 transitions, a 12,000-update cap.

gymnasium is imported only where the environment is built.
"""

from __future__ import annotations

from cartan.harness.environments._base import ObservationAdapter, set_observed_mujoco_state
from cartan.harness.environments._registry import EnvDefaults, Environment, register

__all__ = ["ANT_LEGS", "AntAdapter", "ENVIRONMENT"]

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

    def _build(self):
        import gymnasium as gym

        return gym.make(self.env_id, max_episode_steps=self.MAX_EPISODE_STEPS, **self.ENV_KWARGS)

    def set_state(self, x: np.ndarray) -> np.ndarray:
        return set_observed_mujoco_state(self._require_env(), x)



ENVIRONMENT = register(Environment(
    name="ant",
    adapter=AntAdapter,
    spec="specs/ant.yaml",
    description="gymnasium MuJoCo Ant-v5 with qpos and qvel observed (29 -> 25 under yaw and "
                "planar translation)",
    defaults=EnvDefaults({"symmetric": "generated/ant_torch.py"}, width=128,
                         sources=("random",), transitions=50_000, updates=12_000),
))
