"""``cartan check-symmetry`` on angle-valued states: differences compared modulo 2 pi.

No shipped environment observes a heading as an angle, so the simulators here are small
gymnasium environments of this file: a unicycle and a car with a trailer, their headings
integrated by Euler steps and observed either unwrapped (as MuJoCo observes a hinge) or wrapped
to [0, 2 pi) (another convention than the generated phi's (-pi, pi]). Episodes start with the
heading near the seam pi and turn fast (up to 1 rad a step), so the states cross it. The
shipped specs (specs/unicycle_angle.yaml, specs/trailer.yaml) must pass; compared as real
numbers (``angles=()``) the same pairs differ by multiples of 2 pi, and specs that leave a
heading unrotated or turn it the wrong way must still fail.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cartan
from cartan.errors import CartanError
from cartan.harness.envs import ObservationAdapter
from cartan.harness.symmetry import angle_components, check_symmetry
from cartan.spec import load

ROOT = Path(__file__).resolve().parents[1]
DT, LENGTH = 0.5, 0.4


class Headings(gym.Env):
    """Planar kinematics with headings: a unicycle (x, y, theta) or a car towing a trailer
    (x, y, theta, psi); controls (speed, turn rate) in [-1, 1] x [-2, 2]. ``wrap``: None
    (headings unbounded) or "positive" (observed in [0, 2 pi))."""

    def __init__(self, trailer: bool = False, wrap: str | None = None):
        n = 4 if trailer else 3
        self.trailer, self.wrap = trailer, wrap
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)
        self.action_space = gym.spaces.Box(np.array([-1.0, -2.0]), np.array([1.0, 2.0]),
                                           dtype=np.float64)
        self.state = np.zeros(n)

    def _obs(self):
        obs = self.state.copy()
        if self.wrap == "positive":
            obs[2:] = np.mod(obs[2:], 2 * np.pi)
        return obs

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        r = self.np_random
        heading = np.pi + r.uniform(-0.3, 0.3, len(self.state) - 2)  # at the seam
        self.state = np.concatenate([r.normal(0.0, 1.0, 2), heading])
        return self._obs(), {}

    def step(self, action):
        v, w = np.asarray(action, dtype=np.float64)
        x, y, theta = self.state[:3]
        new = [x + v * np.cos(theta) * DT, y + v * np.sin(theta) * DT, theta + w * DT]
        if self.trailer:
            psi = self.state[3]
            new.append(psi + v / LENGTH * np.sin(theta - psi) * DT)
        self.state = np.array(new)
        return self._obs(), 0.0, False, False, {}


class HeadingsAdapter(ObservationAdapter):
    """The adapter cartan's own environments have: state = observation, set_state by value."""

    def __init__(self, trailer: bool, wrap: str | None):
        self.trailer, self.wrap = trailer, wrap
        self.name = f"headings({'trailer' if trailer else 'unicycle'}, {wrap})"
        self.state_names = ("x", "y", "theta", "psi")[:4 if trailer else 3]
        self.control_names = ("speed", "turn_rate")
        super().__init__()
        self.action_low, self.action_high = np.array([-1.0, -2.0]), np.array([1.0, 2.0])

    def _build(self):
        return Headings(self.trailer, self.wrap)

    def set_state(self, x):
        env = self._require_env()
        env.state = np.asarray(x, dtype=np.float64).copy()
        return env._obs()


def generated(stem: str):
    return cartan.load_frame(ROOT / f"generated/{stem}_numpy.py", "numpy")


def derived(tmp_path, monkeypatch, stem: str, old: str, new: str):
    """specs/<stem>.yaml with one line of its action replaced, derived (numpy)."""
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    text = (ROOT / f"specs/{stem}.yaml").read_text()
    assert old in text
    path = tmp_path / f"{stem}_wrong.yaml"
    path.write_text(text.replace(old, new))
    return cartan.load_frame(path, "numpy")


def run(trailer, wrap, frame, **kwargs):
    adapter = HeadingsAdapter(trailer, wrap)
    try:
        return check_symmetry(adapter, frame, states=30, horizon=3, **kwargs)
    finally:
        adapter.close()


CASES = [(False, None, "unicycle_angle"), (False, "positive", "unicycle_angle"),
         (True, None, "trailer"), (True, "positive", "trailer")]


@pytest.mark.parametrize("trailer, wrap, stem", CASES)
def test_correct_spec_passes_across_the_seam(trailer, wrap, stem):
    frame = generated(stem)
    report = run(trailer, wrap, frame)
    headings = ("theta", "psi") if trailer else ("theta",)
    assert report.angles == headings
    assert report.pairs == 30 and report.passed, report.format()
    assert float(np.max(report.max_error)) < 1e-12
    assert "compared modulo 2 pi: " + ", ".join(headings) in report.format()
    # the same pairs compared as real numbers: the headings are off by multiples of 2 pi
    raw = run(trailer, wrap, frame, angles=())
    assert set(raw.broken) == set(headings), raw.format()
    for name in headings:
        err = raw.max_error[raw.names.index(name)]
        assert abs(err / (2 * np.pi) - round(err / (2 * np.pi))) < 1e-9 and err > 6, raw.format()
    if wrap == "positive":  # [0, 2 pi) is not the frame's (-pi, pi]: the set residual too
        assert raw.max_residual[raw.names.index("theta")] > 6
    else:
        assert float(np.max(raw.max_residual)) == 0.0


@pytest.mark.parametrize("wrap", [None, "positive"])
def test_trailer_heading_not_rotated_is_caught(tmp_path, monkeypatch, wrap):
    """psi: psi (the car turns with the group, its trailer does not): the hitch angle changes,
    so psi breaks; the car's own components still commute."""
    frame = derived(tmp_path, monkeypatch, "trailer", "psi: psi + alpha", "psi: psi")
    report = run(True, wrap, frame)
    assert report.angles == ("theta", "psi")
    assert not report.passed and report.broken == ("psi",), report.format()
    assert float(np.max(report.max_error[:3])) < 1e-12
    assert report.max_error[3] > 0.1


def test_heading_turned_the_wrong_way_is_caught(tmp_path, monkeypatch):
    """theta: theta - alpha: the heading's own step (theta + w dt) commutes with any turn, but
    the position it drives does not, so x and y break."""
    frame = derived(tmp_path, monkeypatch, "unicycle_angle", "theta: theta + alpha",
                    "theta: theta - alpha")
    report = run(False, "positive", frame)
    assert report.angles == ("theta",)
    assert not report.passed and report.broken == ("x", "y"), report.format()
    assert report.max_error[2] < 1e-12 and min(report.max_error[:2]) > 0.1


def test_angle_components_are_the_specs_angle_states():
    """Read off every shipped numpy module: exactly its spec's ``kind: angle`` states."""
    rng = np.random.default_rng(0)
    seen = 0
    for spec in sorted((ROOT / "specs").glob("*.yaml")):
        module = ROOT / f"generated/{spec.stem}_numpy.py"
        if not module.is_file():
            continue
        frame = cartan.load_frame(module, "numpy")
        states = rng.normal(0.0, 1.0, (8, len(frame.STATE_NAMES)))
        expected = tuple(a.name for a in load(spec).angles)
        assert angle_components(frame, states) == expected, spec.name
        seen += bool(expected)
    assert seen >= 2  # unicycle_angle, trailer


def test_unknown_angle_name_is_an_error():
    with pytest.raises(CartanError, match=r"angles heading are not state components"):
        run(False, None, generated("unicycle_angle"), angles=("heading",))
