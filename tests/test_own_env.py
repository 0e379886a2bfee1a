"""The user's own environment: ``gym:<ID>`` with a spec, on MuJoCo HalfCheetah-v5 (docs/own_env.md).

The spec's symmetry is checked against the simulator itself; the documented quick walkthrough is
extracted from the docs and run as written; bad layouts and options end in one-line errors.
"""

from __future__ import annotations

import json
import math
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest

import cartan
from cartan.cli import main
from cartan.harness.data import load

ROOT = Path(__file__).resolve().parents[1]
SPEC = "specs/half_cheetah.yaml"
KWARGS = {"exclude_current_positions_from_observation": False}


@pytest.fixture()
def in_tmp(tmp_path, monkeypatch):
    """A user's folder holding only the spec; frames derived into a private cache (and MuJoCo's
    MUJOCO_LOG.TXT written there, not into the checkout)."""
    (tmp_path / "specs").mkdir()
    shutil.copy(ROOT / SPEC, tmp_path / SPEC)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    return tmp_path


def test_half_cheetah_translation_commutes_with_the_simulator(in_tmp):
    """phi_t (the generated action) of the stepped state == the step of phi_t(state)."""
    import gymnasium as gym

    frame = cartan.load_frame(ROOT / "generated/half_cheetah_numpy.py", "numpy")
    env = gym.make("HalfCheetah-v5", **KWARGS)
    env.reset(seed=0)
    sim = env.unwrapped
    rng = np.random.default_rng(7)
    assert env.observation_space.shape == (len(frame.STATE_NAMES),)
    assert env.action_space.shape == (len(frame.CONTROL_NAMES),)

    def run(x, actions):
        sim.set_state(x[:9], x[9:])
        for a in actions:
            obs = env.step(a)[0]
        return obs

    worst = 0.0
    for _ in range(10):
        x = np.concatenate([sim.init_qpos + rng.normal(0, 0.3, 9), rng.normal(0, 1, 9)])
        g = frame.sample_group(1, rng)[0]
        actions = rng.uniform(-1, 1, (5, 6))
        gx = frame.phi(g, x)
        assert gx[0] == x[0] + g[0] and np.array_equal(gx[1:], x[1:])  # rootx only
        worst = max(worst, float(np.abs(run(gx, actions) - frame.phi(g, run(x, actions))).max()))
    assert worst < 1e-9
    # and the check can fail: height is not a symmetry
    x = np.concatenate([sim.init_qpos, np.zeros(9)])
    up = x.copy()
    up[1] += 0.5
    lifted = run(x, actions)
    lifted[1] += 0.5
    assert np.abs(run(up, actions) - lifted).max() > 0.1
    env.close()


def _walkthrough() -> list[list[str]]:
    """The commands of the quick block of docs/own_env.md, continuation lines joined."""
    text = (ROOT / "docs/own_env.md").read_text()
    block = re.search(r"<!-- own-env quick walkthrough[^>]*-->\s*```\n(.*?)```", text, re.S)
    assert block, "docs/own_env.md lost its quick walkthrough block"
    joined = block.group(1).replace("\\\n", " ")
    return [shlex.split(line)[1:] for line in joined.splitlines() if line.startswith("cartan ")]


def test_documented_quick_walkthrough_runs(in_tmp, capsys):
    commands = _walkthrough()
    assert [c[0] for c in commands] == ["collect", "experiment"]
    for argv in commands:
        assert main(argv) == 0, argv
    capsys.readouterr()

    data = load(in_tmp / "runs/half_cheetah_quick.npz")
    assert data.x.shape == (2000, 18) and data.u.shape == (2000, 6)
    assert data.meta["env"] == "gym:HalfCheetah-v5" and data.n_episodes == 20
    env_config = data.meta["env_config"]
    assert env_config["spec"] == "half_cheetah.yaml" or env_config["spec"].endswith("half_cheetah.yaml")
    assert env_config["env_kwargs"]["exclude_current_positions_from_observation"] is False
    assert env_config["spec_sha256"] == cartan.load_frame(ROOT / "generated/half_cheetah_torch.py").SPEC_SHA256
    # rows are the observation (qpos, qvel): x_next continues x inside an episode
    same = data.episode[1:] == data.episode[:-1]
    np.testing.assert_array_equal(data.x_next[:-1][same], data.x[1:][same])

    out = in_tmp / "runs/gym_HalfCheetah-v5-quick"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["env_options"]["spec"] == SPEC
    assert summary["dataset"]["path"] == "runs/half_cheetah_quick.npz"
    for run in summary["runs"]:
        assert math.isfinite(run["final"]) and run["final"] > 0
        # the arms built on the frame (symmetric, ensemble_symmetric) need it to load
        symmetric = summary["arms"][run["spec"]["arm"]]["frame"] is not None
        model = cartan.nn.load(out / run["model"], frame=ROOT / SPEC if symmetric else None)
        assert model.n == 18 and model.m == 6
        if symmetric and run["equivariance"]:
            assert run["equivariance"]["symmetric"]["max"] < 1e-9


@pytest.mark.parametrize("argv, expected", [
    (["--spec", SPEC], r"has observation space .*\(17 numbers\) but specs/half_cheetah.yaml "
                       r"declares 18 state components"),
    (["--spec", str(ROOT / "specs/car.yaml"), "--env-kwargs", json.dumps(KWARGS)],
     r"\(18 numbers\) but \S*specs/car.yaml declares 6 state components"),
    ([], r"needs --spec SPEC"),
    (["--spec", SPEC, "--env-kwargs", json.dumps(KWARGS), "--policy", "goal"],
     r"no goal policy .*--policy random"),
    (["--spec", SPEC, "--env-kwargs", '{"no_such_option": 1}'],
     r"cannot make gymnasium environment 'HalfCheetah-v5'"),
], ids=["positions-excluded", "other-spec", "no-spec", "goal-policy", "bad-kwargs"])
def test_bad_gym_setups_exit_2_with_one_line(in_tmp, capfd, argv, expected):
    code = main(["collect", "gym:HalfCheetah-v5", "-n", "50", "-o", "x.npz", "-q"] + argv)
    err = [ln for ln in capfd.readouterr().err.splitlines()
           if ln.strip() and not ln.startswith("WARNING: compiler attribute")]  # MuJoCo's own notice
    assert code == 2 and len(err) == 1 and re.search(expected, err[0]), err
    assert not (in_tmp / "x.npz").exists()


def test_unknown_gym_id_and_misplaced_options(in_tmp, capsys):
    assert main(["collect", "gym:NoSuchEnv-v0", "--spec", SPEC, "-n", "5", "-o", "x.npz"]) == 2
    assert "cannot make gymnasium environment 'NoSuchEnv-v0'" in capsys.readouterr().err
    assert main(["experiment", "reacher", "--spec", SPEC, "--quick"]) == 2
    assert "--spec and --env-kwargs are for gym:<ID>" in capsys.readouterr().err
    assert not {p.name for p in in_tmp.iterdir()} - {"specs", "MUJOCO_LOG.TXT"}  # nothing made
