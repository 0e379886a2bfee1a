"""Any registered gymnasium environment, ``gym:<ID>``, described by a cartan spec (the registry's
one family entry; see docs/own_env.md).

* **Adapter** (:class:`GymAdapter`): the spec names the state components in observation order
  and the control components in action order; the layout is checked when the environment is
  built. State setting for MuJoCo environments that observe qpos followed by qvel.
* **Scripted policy**: none (``random`` only).
* **Defaults**: the spec is the symmetric arms' frame; width 128, random data of 100,000
  transitions, the default cap on updates.

gymnasium (and cartan.spec) are imported only where an environment is built.
"""

from __future__ import annotations

import numpy as np

from cartan.errors import CartanError
from cartan.harness.environments._base import ObservationAdapter, set_observed_mujoco_state
from cartan.harness.environments._registry import GYM_PREFIX, EnvDefaults, Environment, register

__all__ = ["GymAdapter", "GYM_DEFAULTS", "ENVIRONMENT"]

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

    def _build(self):
        import gymnasium as gym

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

    def _check_layout(self, env) -> None:
        import gymnasium as gym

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



# gym:<ID> with a spec: the symmetric arm's frame is the spec (filled in by
# ExperimentConfig.for_env).
GYM_DEFAULTS = EnvDefaults({}, width=128, sources=("random",), transitions=100_000)

ENVIRONMENT = register(Environment(
    name=GYM_PREFIX,
    adapter=GymAdapter,
    prefix=True,
    description="any registered gymnasium environment, gym:<ID>, with a spec whose state is "
                "its observation",
    defaults=GYM_DEFAULTS,
))
