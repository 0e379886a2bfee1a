"""One room per environment: the registry of cartan.harness.environments.

Checked: every shipped environment is one registry entry whose adapter, spec, frames, policies
and task agree with each other; the older entry points (envs, policies, rewards, config) see
the same registry; importing it loads no simulator and no torch; and an environment written as
one module file in the package's folder is found by every command's path (collect, experiment,
plan, check-symmetry) without touching any other file.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cartan.harness import environments
from cartan.harness.environments import _registry

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_environments_are_one_entry_each():
    assert environments.names() == ("parking", "reacher", "reacher_v5", "ant")
    assert environments.planning_names() == ("parking", "reacher", "reacher_v5")
    for name in environments.names():
        env = environments.get(name)
        assert env.name == name and not env.prefix
        adapter = environments.make_env(name)
        assert adapter.name == name and isinstance(adapter, environments.EnvAdapter)
        # the default spec and the default frame describe this adapter's state and control
        from cartan import load_frame, spec as spec_mod

        system = spec_mod.load(str(ROOT / env.spec))
        frame = load_frame(str(ROOT / env.defaults.frames["symmetric"]), "torch")
        assert len(system.state_names) == len(frame.STATE_NAMES) == adapter.state_dim
        assert len(system.control_names) == len(frame.CONTROL_NAMES) == adapter.control_dim
        assert frame.SPEC == env.spec  # the generated module names the spec it came from


def test_old_entry_points_see_the_registry():
    from cartan.harness import config, envs, policies, rewards

    assert set(config.ENV_DEFAULTS) == set(envs.ENVS) == set(environments.names())
    for name, defaults in config.ENV_DEFAULTS.items():
        assert defaults is environments.get(name).defaults
        assert envs.ENVS[name] is environments.get(name).adapter
    assert config.GYM_DEFAULTS is environments.get("gym:HalfCheetah-v5").defaults
    assert set(rewards.TASKS) == set(environments.planning_names())
    assert policies.policy_names() == ("random", "goal", "sac")
    # the registry's fallback cap is TrainConfig's
    assert _registry.DEFAULT_UPDATES == config.TrainConfig().updates


def test_lookup_errors_name_the_valid_choices():
    assert environments.get("gym:HalfCheetah-v5").prefix
    for bad in ("gym:", "nope"):
        with pytest.raises(ValueError, match="valid environments: parking, reacher, "
                                              "reacher_v5, ant, or gym:<ID>"):
            environments.get(bad)
    ant = environments.make_env("ant")
    with pytest.raises(ValueError, match="no goal policy for environment 'ant'"):
        environments.make_policy("goal", ant)
    with pytest.raises(ValueError, match="unknown policy 'zigzag'"):
        environments.make_policy("zigzag", ant)
    with pytest.raises(ValueError, match="no planning task for environment 'ant'"):
        environments.make_task("ant")
    with pytest.raises(ValueError, match="registered twice"):
        environments.register(environments.Environment(
            name="parking", adapter=object, defaults=environments.get("parking").defaults))


def test_importing_the_registry_loads_no_simulator_and_no_torch():
    code = ("import sys; import cartan.harness.config as c; from cartan.harness import "
            "environments as e; e.names(); e.planning_names(); c.ENV_DEFAULTS; "
            "print(sorted(m for m in ('torch', 'gymnasium', 'highway_env', 'mujoco') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------------------------
# an environment in one file
# --------------------------------------------------------------------------------------------

TOY_MODULE = '''
"""A point mass pushed by a force, written as one file (tests/test_environments.py)."""
import numpy as np

from cartan.harness.environments import (EnvAdapter, EnvDefaults, Environment, PlanTask, Policy,
                                         register)


class _Sim:
    def close(self):
        pass


class ToyAdapter(EnvAdapter):
    name = "toy_point"
    env_id = "ToyPoint-v0"
    state_names = ("x", "y", "vx", "vy")
    control_names = ("fx", "fy")

    def _build(self):
        return _Sim()

    def reset(self, seed=None):
        self._require_env()
        rng = np.random.default_rng(seed)
        self.x, self.t = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-0.5, 0.5, 2)]), 0
        self.info = {}
        return self.x.copy()

    def step(self, u):
        u = self._check_control(u)
        v = self.x[2:] + 0.1 * u
        self.x, self.t = np.concatenate([self.x[:2] + 0.1 * v, v]), self.t + 1
        return self.x.copy(), False, self.t >= 20

    def set_state(self, x):
        self.x = np.asarray(x, dtype=np.float64).copy()
        return self.x.copy()


class ToyGoal(Policy):
    name = "goal"

    def __call__(self, x, rng):
        return self._clip(-2.0 * x[:2] - 1.0 * x[2:] + 0.1 * rng.standard_normal(2))


class ToyTask(PlanTask):
    name = "toy_point"
    success_names = ("home",)
    success_at_end = True
    max_steps = 20

    def reward(self, x, u, x_next):
        return -(x_next[..., :2] ** 2).sum(-1)

    def step_reward(self, x, u, x_next, info):
        return float(-(np.asarray(x_next)[:2] ** 2).sum())

    def flags(self, x_next, info):
        return {"home": bool(np.linalg.norm(np.asarray(x_next)[:2]) < 0.3)}


register(Environment(
    name="toy_point", adapter=ToyAdapter, policies={"goal": ToyGoal}, task=ToyTask,
    spec=SPEC, defaults=EnvDefaults({"symmetric": SPEC}, width=16, transitions=400,
                                    updates=60),
))
'''


@pytest.fixture
def toy_env(tmp_path, monkeypatch):
    """A module file ``toy_point.py`` put on the environments package's path, found by the
    registry's own discovery; removed afterwards."""
    folder = tmp_path / "envs"
    folder.mkdir()
    spec = str(ROOT / "specs" / "point_mass.yaml")
    (folder / "toy_point.py").write_text(f"SPEC = {spec!r}\n" + textwrap.dedent(TOY_MODULE))
    monkeypatch.setattr(environments, "__path__", list(environments.__path__) + [str(folder)])
    _registry.rediscover()
    try:
        yield "toy_point"
    finally:
        _registry.unregister("toy_point")
        sys.modules.pop("cartan.harness.environments.toy_point", None)
        _registry.rediscover()


def test_an_environment_is_one_file(toy_env, tmp_path):
    from cartan import load_frame
    from cartan.harness import data
    from cartan.harness.config import ExperimentConfig, RunOptions, check_env_name
    from cartan.harness.experiment import run_experiment
    from cartan.harness.plan import Planner, PlannerConfig, run_episode
    from cartan.harness.symmetry import check_symmetry

    assert toy_env in environments.names() and toy_env in environments.planning_names()
    check_env_name(toy_env)  # the command line's check

    # collect, with the environment's own scripted policy
    path = data.collect(toy_env, 400, "goal", 0, tmp_path / "toy.npz", progress=False)
    ds = data.load(path)
    assert ds.meta["env"] == toy_env and ds.meta["policy"] == "goal" and len(ds) == 400
    assert ds.state_names == ("x", "y", "vx", "vy")

    # check-symmetry: translations commute with this step exactly
    report = check_symmetry(environments.make_env(toy_env), load_frame(str(
        ROOT / "specs" / "point_mass.yaml"), "numpy"), states=10, seed=0, tol=1e-12)
    assert report.passed and report.pairs == 10

    # experiment: its defaults (cap of 60 updates, width 16) and its spec as the frame
    cfg = ExperimentConfig.for_env(toy_env, arms=("baseline", "symmetric"), depths=(1,),
                                   seeds=1, fractions=(), data_seeds=(0,), sources=("goal",),
                                   rollout_horizons=(5,), equiv_states=8)
    assert cfg.width == 16 and cfg.train.updates == 60
    summary = run_experiment(cfg, RunOptions(out_dir=tmp_path / "exp", data_dir=tmp_path,
                                             progress=False))
    assert len(summary["results"]) == 2 and (tmp_path / "exp" / "models").is_dir()

    # plan: the environment's task with an exact model drives the mass home
    import torch

    def exact(x, u):  # the toy's own step, as a delta
        v = x[..., 2:] + 0.1 * u
        return torch.cat([x[..., :2] + 0.1 * v, v], -1) - x

    adapter = environments.make_env(toy_env)
    task = environments.make_task(toy_env)
    planner = Planner(exact, task.reward, adapter.action_low, adapter.action_high,
                      PlannerConfig(horizon=8, population=64, iterations=3, elites=8), seed=0)
    result = run_episode(adapter, planner, task, seed=3)
    assert result["success"] == {"home": True}
