"""The ``ant`` environment: gymnasium MuJoCo Ant-v5 with its full 29-number state.

The adapter's layout is checked against MuJoCo's own model (joint and actuator order) and the
spec; setting a state from an observation reproduces it; collect and a quick experiment run,
and the symmetric model trained on the generated frame is equivariant under yaw and planar
translation to round-off while the baseline is not.
"""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

import cartan
from cartan.cli import main
from cartan.harness.data import load
from cartan.harness.envs import make_env

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def ant(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo's log, if any, goes there
    adapter = make_env("ant")
    yield adapter
    adapter.close()


def test_layout_matches_mujoco_and_the_spec(ant):
    x = ant.reset(seed=0)
    model = ant.env.unwrapped.model
    joints = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    assert joints[0] == "root" and model.nq == 15 and model.nv == 14 and x.shape == (29,)
    assert tuple(ant.state_names[7:15]) == tuple(joints[1:])
    actuated = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])
                for a in range(model.nu)]
    assert ant.control_names == tuple(f"tau_{j}" for j in actuated)
    frame = cartan.load_frame(ROOT / "generated/ant_numpy.py", "numpy")
    assert (frame.STATE_NAMES, frame.CONTROL_NAMES) == (ant.state_names, ant.control_names)
    # the observation is qpos then qvel
    data = ant.env.unwrapped.data
    assert np.array_equal(x, np.concatenate([data.qpos, data.qvel]))


def test_set_state_reproduces_an_observed_state(ant):
    ant.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, _, _ = ant.step(rng.uniform(-1, 1, 8))
    np.testing.assert_array_equal(ant.set_state(x), x)
    y1, _, _ = ant.step(np.full(8, 0.3))
    ant.set_state(x)
    y2, _, _ = ant.step(np.full(8, 0.3))
    np.testing.assert_array_equal(y1, y2)


def test_collect_and_quick_experiment(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["collect", "ant", "-n", "300", "-q", "-o", "ant.npz"]) == 0
    ds = load(tmp_path / "ant.npz")
    assert ds.x.shape == (300, 29) and ds.u.shape == (300, 8) and ds.meta["policy"] == "random"
    out = tmp_path / "results"
    assert main(["experiment", "ant", "--quick", "--out", str(out), "--data-dir",
                 str(tmp_path / "data"), "--updates", "100", "--fractions", "none", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["env"] == "ant"
    equi = {r["label"]: r["equivariance"]["symmetric"]["max"] for r in summary["runs"]}
    assert all(v < 1e-9 for k, v in equi.items() if k.startswith("symmetric")), equi
    assert all(v > 1e-3 for k, v in equi.items() if k.startswith("baseline")), equi
