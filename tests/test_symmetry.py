"""``cartan check-symmetry``: declared symmetries checked against the simulators themselves.

The shipped specs must commute with the step to round-off on parking, Reacher, HalfCheetah and
Ant; deliberately wrong specs (HalfCheetah translating the height too, Ant leaving the
world-frame velocity unrotated, parking rotating a car but not its velocity, parking
translating a goal's heading vector) must be caught, with the components that break named; bad
input ends in one line and exit status 2.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import cartan
from cartan.cli import main
from cartan.harness.envs import make_env
from cartan.harness.symmetry import check_symmetry

ROOT = Path(__file__).resolve().parents[1]
CHEETAH = {"exclude_current_positions_from_observation": False}
ANT = {"exclude_current_positions_from_observation": False,
       "include_cfrc_ext_in_observation": False}


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    """Frames derived into a private cache; MuJoCo's log written there, not into the checkout."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    return tmp_path


def generated(stem: str):
    return cartan.load_frame(ROOT / f"generated/{stem}_numpy.py", "numpy")


def wrong_spec(tmp_path: Path, stem: str, old: str, new: str):
    """specs/<stem>.yaml with one line of its action replaced, derived (numpy)."""
    text = (ROOT / f"specs/{stem}.yaml").read_text()
    assert old in text
    path = tmp_path / f"{stem}_wrong.yaml"
    path.write_text(text.replace(old, new))
    return cartan.load_frame(path, "numpy")


def check(env, frame, options=None, **kwargs):
    adapter = make_env(env, **(options or {}))
    try:
        return check_symmetry(adapter, frame, **kwargs)
    finally:
        adapter.close()


def gym_env(spec, kwargs):
    return {"spec": str(ROOT / spec), "env_kwargs": kwargs}


# --------------------------------------------------------------------------------------------
# the shipped specs hold
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("env, stem, options", [
    ("reacher", "reacher", {}),
    ("reacher_v5", "reacher_v5", {}),
    ("gym:HalfCheetah-v5", "half_cheetah", gym_env("specs/half_cheetah.yaml", CHEETAH)),
    ("gym:Ant-v5", "ant", gym_env("specs/ant.yaml", ANT)),
])
def test_shipped_specs_commute_with_the_simulator(env, stem, options):
    report = check(env, generated(stem), states=15, horizon=3, options=options)
    assert report.pairs == 15 and report.passed, report.format()
    assert float(np.max(report.max_error)) < 1e-10
    # the group really moved the states: translations of the data's size, not zero
    assert max(report.scales) > 0.05


def test_parking_commutes_with_the_simulator():
    """The shipped parking spec (two cars, each goal with its own SE(2) x R^2): every component,
    the goals' headings included, commutes to round-off with the goals really moved."""
    frame = generated("parking")
    report = check("parking", frame, states=15)
    assert report.passed and report.pairs >= 10, report.format()
    assert float(np.max(report.max_error)) < 1e-12
    scales = dict(zip(frame.PARAM_NAMES, report.scales))
    assert min(scales["goal1_ty"], scales["goal1_tz"], scales["goal2_ty"]) > 0.05
    assert scales["goal1_theta"] == 1.0  # angles drawn uniformly


# The goal group the paper's parking experiment used first: (R^6, +) translating every goal
# component, the heading vector (h_y, h_z) included (no unit vector any more).
GOAL_TRANSLATED = """\
name: goal
description: a parking spot whose group translates all six components
reference: the test suite
state: [y, z, v_y, v_z, h_y, h_z]
group:
  name: (R^6, +)
  params:
    - {name: d1, kind: real}
    - {name: d2, kind: real}
    - {name: d3, kind: real}
    - {name: d4, kind: real}
    - {name: d5, kind: real}
    - {name: d6, kind: real}
  law: {d1: d1_1 + d1_2, d2: d2_1 + d2_2, d3: d3_1 + d3_2, d4: d4_1 + d4_2, d5: d5_1 + d5_2, d6: d6_1 + d6_2}
action:
  state: {y: y + d1, z: z + d2, v_y: v_y + d3, v_z: v_z + d4, h_y: h_y + d5, h_z: h_z + d6}
cross_section:
  normalize: {y: 0, z: 0, v_y: 0, v_z: 0, h_y: 0, h_z: 0}
"""


def test_parking_with_translated_goal_headings_is_caught(tmp_path):
    """A goal spec that translates the (cos, sin) heading like a position: the moved heading is
    no unit vector, so no parking spot has it (the set residual of the goal headings); the cars
    and goal positions still commute, and with the heading translations off all of it does."""
    (tmp_path / "car.yaml").write_text((ROOT / "specs/car.yaml").read_text())
    (tmp_path / "goal.yaml").write_text(GOAL_TRANSLATED)
    (tmp_path / "parking.yaml").write_text((ROOT / "specs/parking.yaml").read_text())
    frame = cartan.load_frame(tmp_path / "parking.yaml", "numpy")
    report = check("parking", frame, states=15)
    assert report.broken and set(report.broken) <= {"goal1_h_y", "goal1_h_z", "goal2_h_y",
                                                     "goal2_h_z"}, report.format()
    assert {"goal1_h_z", "goal2_h_z"} <= set(report.broken)
    assert "FAIL" in report.format()
    headings = ("goal1_d5", "goal1_d6", "goal2_d5", "goal2_d6")
    off = check("parking", frame, states=15, scale={name: 0.0 for name in headings})
    assert off.passed, off.format()


# --------------------------------------------------------------------------------------------
# wrong specs are caught
# --------------------------------------------------------------------------------------------

def test_half_cheetah_translating_the_height_is_caught(tmp_path):
    frame = wrong_spec(tmp_path, "half_cheetah", "rootz: rootz\n", "rootz: rootz + t\n")
    report = check("gym:HalfCheetah-v5", frame, states=15,
                   options=gym_env("specs/half_cheetah.yaml", CHEETAH))
    assert not report.passed and "rootz" in report.broken
    assert "FAIL" in report.format() and "BROKEN" in report.format()


def test_ant_with_unrotated_velocity_is_caught(tmp_path):
    text = (ROOT / "specs/ant.yaml").read_text()
    text = re.sub(r"(?m)^    vx: .*$", "    vx: vx", text)
    text = re.sub(r"(?m)^    vy: .*$", "    vy: vy", text)
    (tmp_path / "ant_wrong.yaml").write_text(text)
    frame = cartan.load_frame(tmp_path / "ant_wrong.yaml", "numpy")
    report = check("gym:Ant-v5", frame, states=15, options=gym_env("specs/ant.yaml", ANT))
    assert not report.passed and {"vx", "vy", "x", "y"} <= set(report.broken)
    assert float(np.max(report.max_error[list(report.names).index("vx")])) > 0.05


def test_parking_with_unrotated_velocity_is_caught(tmp_path):
    """A car spec whose rotation leaves the velocity alone (v_y: v_y, v_z: v_z): the moved
    velocity is not the car's speed along its moved heading."""
    car = (ROOT / "specs/car.yaml").read_text()
    for name in ("v_y", "v_z"):
        line = re.search(rf"(?m)^    {name}: .*$", car).group(0)
        car = car.replace(line, f"    {name}: {name}")
    (tmp_path / "car.yaml").write_text(car)
    (tmp_path / "goal.yaml").write_text((ROOT / "specs/goal.yaml").read_text())
    (tmp_path / "parking.yaml").write_text((ROOT / "specs/parking.yaml").read_text())
    frame = cartan.load_frame(tmp_path / "parking.yaml", "numpy")
    report = check("parking", frame, states=15)
    assert not report.passed and {"car1_v_y", "car1_v_z", "car2_v_y"} <= set(report.broken)


# --------------------------------------------------------------------------------------------
# the command line: exit status 0 / 1 / 2
# --------------------------------------------------------------------------------------------

def test_cli_exit_status_0_when_it_holds_and_1_when_it_breaks(tmp_path, capsys):
    kwargs = ["--env-kwargs", '{"exclude_current_positions_from_observation": false}']
    assert main(["check-symmetry", "gym:HalfCheetah-v5", str(ROOT / "specs/half_cheetah.yaml"),
                 *kwargs, "--states", "5"]) == 0
    assert "OK: the action commutes" in capsys.readouterr().out
    wrong = (ROOT / "specs/half_cheetah.yaml").read_text().replace("rootz: rootz\n",
                                                                   "rootz: rootz + t\n")
    (tmp_path / "half_cheetah_wrong.yaml").write_text(wrong)
    assert main(["check-symmetry", "gym:HalfCheetah-v5", str(tmp_path / "half_cheetah_wrong.yaml"),
                 *kwargs, "--states", "5"]) == 1
    out = capsys.readouterr().out
    assert re.search(r"(?m)^rootz .*BROKEN$", out) and "FAIL: the symmetry breaks in" in out


@pytest.mark.parametrize("args, message", [
    (["reacher", "specs/half_cheetah.yaml"], "has 18 state and 6 control components but reacher has 11 and 2"),
    (["parking", "specs/parking.yaml", "--scale", "nope=0"], "--scale names nope, not parameters"),
    (["gym:Reacher-v5", "specs/reacher_v5.yaml"], "cannot set the state of Reacher-v5 from its observation"),
    (["reacher", "specs/reacher.yaml", "--env-kwargs", '{"a": 1}'], "--env-kwargs is for gym:<ID>"),
    (["nowhere", "specs/reacher.yaml"], "unknown environment 'nowhere'"),
    (["reacher", "specs/missing.yaml"], "missing.yaml"),
])
def test_cli_bad_input_is_one_line_and_status_2(args, message, capsys):
    args = [a if not a.startswith("specs/") else str(ROOT / a) for a in args]
    assert main(["check-symmetry", *args, "--states", "2"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize("value", ["goal1_d5", "=1", "goal1_d5=-1", "goal1_d5=nan"])
def test_cli_bad_scale_is_a_usage_error(value, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["check-symmetry", "parking", str(ROOT / "specs/parking.yaml"), "--scale", value])
    assert exc.value.code == 2
    assert "expected NAME=SCALE" in capsys.readouterr().err
