"""``cartan discover``: the symmetry found from the simulator, against the truth.

* The mechanisms on their own (closed-form exponentials, normalization, reduced row echelon
  form) against hand-derived cases.
* Small simulators whose symmetry is known by construction (tests/discover_systems.py): the
  group found is the true one, controls included; a wall that breaks a translation only where
  it is reached is caught because the decision takes the largest defect (the median is 0
  there); nothing is proposed for a system without symmetry.
* The shipped environments (Reacher-v4/v5, HalfCheetah-v5, Ant-v5, parking): the group found
  has the orbits of the shipped spec's: the shipped rho is constant on the discovered orbits,
  the two groups' fields span the same tangent space at every sampled state, and (where the
  discovered spec is derived here) the discovered rho is constant on the shipped orbits.
* Environments it was never tuned on: Swimmer-v5 (planar SE(2), its heading an angle state),
  Hopper-v5 (rootx only), InvertedPendulum-v5 (nothing: its slider is limited) and a MuJoCo
  double pendulum under gravity (nothing at all).
* The command: files written, the spec derived and checked, bad input refused in one line.

Sample counts are small (8 to 16 states, horizon 1) to keep the suite short; the statistics
themselves are tested on the small simulators, where the truth is known.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import cartan
from cartan.cli import main
from cartan.harness import discover as D
from cartan.harness.envs import EnvAdapter, make_env

sys.path.insert(0, str(Path(__file__).parent))
from discover_systems import Pendulum, PointMass, Pucks, Unicycle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FAST = D.Settings(states=12, horizon=1, elementary_states=8, min_states=2)


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    return tmp_path


def run(adapter, settings=FAST):
    try:
        return D.discover(adapter, settings, progress=False)
    finally:
        adapter.close()


def labels(d):
    return [g.kind for g in d.group]


# --------------------------------------------------------------------------------------------
# mechanisms
# --------------------------------------------------------------------------------------------

def test_expm_is_the_exponential():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    # exp(a) exp(-a) = I and d/dt exp(t a) = a exp(t a)
    assert np.allclose(D.expm(a) @ D.expm(-a), np.eye(5), atol=1e-10)
    h = 1e-6
    assert np.allclose((D.expm((1 + h) * a) - D.expm((1 - h) * a)) / (2 * h), a @ D.expm(a), atol=1e-6)
    theta = 2.1
    r = D.expm(np.array([[0.0, -theta], [theta, 0.0]]))
    assert np.allclose(r, [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])


def test_yaw_with_half_angle_quaternion_is_normalized_to_integer_frequencies():
    """Ant's yaw: (x, y) turn at twice the rate of the quaternion's pairs (qw, qz), (qx, qy).
    Given at an arbitrary scale, it comes out with frequencies (1, 2), period 2 pi, and an
    exact closed form."""
    n = 6  # x, y, qw, qx, qy, qz
    a = np.zeros((n, n))
    a[0, 1], a[1, 0] = -2.0, 2.0  # x, y at frequency 2
    a[2, 5], a[5, 2] = -1.0, 1.0  # qw, qz
    a[3, 4], a[4, 3] = -1.0, 1.0  # qx, qy
    g, why = D.make_generator(0.37 * a, np.zeros(n), np.zeros((0, 0)), "x y qw qx qy qz".split(),
                              np.zeros(n, dtype=bool))
    assert g is not None, why
    assert g.kind == "rotation" and g.freqs == (1, 2)
    for t in (0.3, -2.0, math.pi):
        assert np.allclose(g.matrix(t), D.expm(t * g.hat), atol=1e-12)
    assert np.allclose(g.matrix(2 * math.pi), np.eye(n + 1), atol=1e-12)
    assert np.allclose(g.matrix(math.pi)[2:6, 2:6], -np.eye(4))  # the double cover: q -> -q


def test_generator_kinds_and_refusals():
    names = ("a", "b")
    no = np.zeros(2, dtype=bool)
    t, _ = D.make_generator(np.zeros((2, 2)), np.array([2.0, -1.0]), np.zeros((0, 0)), names, no)
    assert t.kind == "translation" and np.allclose(t.hat[:2, 2], [1.0, -0.5])
    s, _ = D.make_generator(np.diag([3.0, -3.0]), np.zeros(2), np.zeros((0, 0)), names, no)
    assert s.kind == "scaling" and np.allclose(s.matrix(0.5)[:2, :2], np.diag([math.e ** 0.5, math.e ** -0.5]))
    spiral = np.array([[0.1, -1.0], [1.0, 0.1]])
    g, why = D.make_generator(spiral, np.zeros(2), np.zeros((0, 0)), names, no)
    assert g is None and "spiral" in why
    shear = np.array([[0.0, 1.0], [0.0, 0.0]])
    g, why = D.make_generator(shear, np.zeros(2), np.zeros((0, 0)), names, no)
    assert g is None and "shear" in why
    # a rotation that shifts a component that is not an angle is refused; an angle is fine
    rot = np.zeros((3, 3))
    rot[0, 1], rot[1, 0] = -1.0, 1.0
    b = np.array([0.0, 0.0, 1.0])
    g, why = D.make_generator(rot, b, np.zeros((0, 0)), ("x", "y", "h"), np.zeros(3, dtype=bool))
    assert g is None and "not an angle" in why
    g, why = D.make_generator(rot, b, np.zeros((0, 0)), ("x", "y", "h"), np.array([False, False, True]))
    assert g is not None and np.allclose(g.matrix(1.0)[2, 3], 1.0)


def test_rref_separates_a_rotation_from_the_translations():
    """span{e_x, e_y, rotation about (1, 2)}: translations first, then the rotation about the
    origin (the translation part eliminated)."""
    n = 3
    rot = np.zeros((n, n))
    rot[0, 1], rot[1, 0] = -1.0, 1.0
    c = np.array([1.0, 2.0, 0.0])
    about = np.concatenate([-rot @ c, rot.reshape(-1, order="F")])
    rows = np.array([np.concatenate([np.eye(n)[0], np.zeros(n * n)]) + about,
                     np.concatenate([np.eye(n)[1], np.zeros(n * n)]), about])
    out = D.rref(rows)
    assert out.shape[0] == 3
    assert np.allclose(out[0, :n], [1, 0, 0]) and not np.any(out[0, n:])
    assert np.allclose(out[1, :n], [0, 1, 0]) and not np.any(out[1, n:])
    assert not np.any(out[2, :n]) and np.allclose(np.abs(out[2, n:].reshape(n, n, order="F")), np.abs(rot))


# --------------------------------------------------------------------------------------------
# small simulators: the truth is known
# --------------------------------------------------------------------------------------------

def test_point_mass_se2_with_the_force_turning_along():
    d = run(PointMass(), D.Settings(states=16, horizon=2, elementary_states=8))
    assert labels(d) == ["translation", "translation", "rotation"]
    rot = d.group[2]
    # the found rotation is R(theta) on position, velocity and the world-frame force
    r = lambda t: np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])  # noqa: E731
    for t in (0.4, -1.9):
        m = rot.matrix(t)
        sign = 1.0 if np.isclose(m[1, 0], math.sin(t)) else -1.0
        assert np.allclose(m[:2, :2], r(sign * t)) and np.allclose(m[2:4, 2:4], r(sign * t))
        assert np.allclose(rot.control_matrix(t), r(sign * t))
    assert d.group_test.kept and d.group_test.defect < 1e-10
    assert d.section.choices == ["x = 0", "y = 0", "vy = 0 with vx > 0"]


def test_a_wall_breaks_the_translation_only_where_it_is_reached():
    """The wall at x = 2 changes nothing for most states and elements: the median defect of the
    x translation is 0, its largest is of order 1. Taking the largest refuses it."""
    d = run(PointMass(wall=2.0), D.Settings(states=24, horizon=2, elementary_states=8))
    assert labels(d) == ["translation"]
    assert d.group[0].hat[1, -1] == 1.0  # y
    x_shift = [c for c in d.candidates if c.family == "combination" and c.label == "translate: x +t"]
    assert len(x_shift) == 1 and not x_shift[0].kept
    c = x_shift[0]
    assert c.median <= d.settings.tol < 0.1 < c.defect
    assert 0 < c.broken_fraction < 1 and "breaks only for" in c.reason


def test_many_translations_in_a_bounded_region_still_find_admissible_elements():
    """Three pucks, each with its SE(2), in an arena the adapter admits the inside of: random
    elements of all nine parameters at once are rarely admissible at the largest sizes; the
    redraws narrow the sizes, so the whole group is tested on every state (it used to be
    skipped on all of them, and the group dropped generator by generator to nothing)."""
    d = run(Pucks(3), D.Settings(states=12, horizon=1, elementary=False))
    assert sorted(labels(d)) == ["rotation"] * 3 + ["translation"] * 6
    assert d.group_test.kept and d.group_test.states >= 10


def test_unicycle_heading_as_an_angle_state_derives_and_checks(tmp_path):
    adapter = Unicycle()
    d = run(adapter, D.Settings(states=16, horizon=2, elementary_states=8))
    assert labels(d) == ["translation", "translation", "rotation"]
    assert d.section.angle_states == [2] and "theta = 0" in d.section.choices
    text = D.spec_text(d, "unicycle_found", "test")
    # the state is called theta: the group's angle gets another name
    assert "{name: theta, kind: angle}" in text and "theta: theta + theta_2" in text
    path = tmp_path / "unicycle_found.yaml"
    path.write_text(text)
    frame = cartan.load_frame(path, "numpy")
    from cartan.harness.symmetry import check_symmetry

    report = check_symmetry(Unicycle(), frame, states=20, horizon=3)
    assert report.passed, report.format()
    assert report.angles == ("theta",)
    assert frame.REDUCED_NAMES == ()


def test_unicycle_heading_as_a_circle_pair_gets_its_constraint(tmp_path):
    d = run(Unicycle(circle=True), D.Settings(states=16, horizon=2, elementary_states=8))
    assert labels(d) == ["translation", "translation", "rotation"]
    assert "(c, s) = (1, 0)" in d.section.choices
    text = D.spec_text(d, "unicycle_circle", "test")
    assert "c**2 + s**2 = 1" in text
    path = tmp_path / "unicycle_circle.yaml"
    path.write_text(text)
    frame = cartan.load_frame(path, "numpy")
    x = np.array([[0.3, -1.2, math.cos(0.7), math.sin(0.7)]])
    assert np.allclose(frame.gamma_inv(x), [[0.3, -1.2, 0.7]])


def test_pendulum_under_gravity_has_no_symmetry():
    d = run(Pendulum(), D.Settings(states=16, horizon=2, elementary_states=8))
    assert not d.found and d.group == []
    assert [d.state_names[i] for i in d.angle_valued] == ["theta"]  # its 2 pi shift holds
    assert all(not c.kept for c in d.candidates if c.family != "period")
    with pytest.raises(cartan.CartanError):
        D.spec_text(d, "x")


# --------------------------------------------------------------------------------------------
# the shipped environments: the orbits of the shipped spec
# --------------------------------------------------------------------------------------------

def _identity(kinds):
    return np.array([1.0 if k == "positive" else 0.0 for k in kinds])


def shipped_fields(frame, x, params):
    """d/dt phi(e + t e_j, x) at t = 0 for the parameters ``params`` (names)."""
    e = _identity(frame.PARAM_KINDS)
    out = []
    for name in params:
        j = frame.PARAM_NAMES.index(name)
        g1, g0 = e.copy(), e.copy()
        g1[j] += 1e-6
        g0[j] -= 1e-6
        out.append((frame.phi(g1, x) - frame.phi(g0, x)) / 2e-6)
    return np.array(out)


def _rank(rows, tol=1e-6):
    sv = np.linalg.svd(np.atleast_2d(rows), compute_uv=False)
    return int(np.sum(sv > tol * max(1.0, sv[0])))


def assert_same_orbits(d, stem, off_states=()):
    """The discovered group and specs/<stem>.yaml's have the same orbits on the simulator's
    states. ``off_states``: shipped parameters that move only components the simulator holds
    constant (discover refuses them: their set residual), left at the identity."""
    shipped = cartan.load_frame(ROOT / f"generated/{stem}_numpy.py", "numpy")
    xs = d.states
    rng = np.random.default_rng(1)
    kept = [p for p in shipped.PARAM_NAMES if p not in off_states]
    # 1. the shipped invariants are constant on the discovered orbits (finite elements)
    tester = D.Tester(None, xs, xs.std(axis=0), d.state_names, d.settings, rng)
    tester.settings = D.Settings(max_scale=3.0)
    for x in xs:
        p = tester.draw(d.group)
        moved = D.Tester.act(d.group, p, x)
        assert np.allclose(shipped.rho(moved), shipped.rho(x), atol=1e-8), (stem, p)
    # 2. at every state, both groups' fields span the same tangent space
    scale = np.where(xs.std(axis=0) > 0, xs.std(axis=0), 1.0)
    for x in xs:
        fd = np.array([g.field(x) for g in d.group]) / scale
        fs = shipped_fields(shipped, x, kept) / scale
        r = _rank(fd)
        assert r == len(d.group) == _rank(fs) == _rank(np.vstack([fd, fs])), stem
    return shipped


def derived(d, stem, tmp_path):
    path = tmp_path / f"{stem}_found.yaml"
    path.write_text(D.spec_text(d, f"{stem}_found", "test"))
    return cartan.load_frame(path, "numpy")


def assert_discovered_rho_constant_on_shipped_orbits(found, shipped, xs, off_states=()):
    rng = np.random.default_rng(2)
    g = shipped.sample_group(len(xs), rng, scale=0.1)
    for name in off_states:
        g[:, shipped.PARAM_NAMES.index(name)] = 0.0
    moved = shipped.phi(g, xs)
    assert np.allclose(found.rho(moved), found.rho(xs), atol=1e-8)


@pytest.mark.parametrize("env, stem, off", [
    ("reacher", "reacher", ("d3",)),  # x11 is the fingertip's z, always 0: not a state the
    ("reacher_v5", "reacher_v5", ()),  # simulator holds (setting it changes nothing)
])
def test_reacher_orbits_are_the_shipped_ones(env, stem, off, tmp_path):
    d = run(make_env(env))
    assert labels(d) == ["translation", "translation", "rotation"]
    shipped = assert_same_orbits(d, stem, off)
    assert_discovered_rho_constant_on_shipped_orbits(derived(d, stem, tmp_path), shipped, d.states, off)
    if env == "reacher":  # the shipped d3 (x11 + d3) is refused, by its set residual
        x11 = [c for c in d.candidates if c.family == "translation" and c.label.startswith("translate x11")]
        assert not x11[0].kept and "set residual" in x11[0].reason
    # the target is limited to +-0.27: only admissible elements were tested
    assert d.group_test.kept


def test_half_cheetah_orbits_are_the_shipped_ones(tmp_path):
    adapter = D.make_adapter("gym:HalfCheetah-v5")
    assert adapter.added_kwargs == {"exclude_current_positions_from_observation": False}
    d = run(adapter)
    assert labels(d) == ["translation"]
    shipped = assert_same_orbits(d, "half_cheetah")
    assert_discovered_rho_constant_on_shipped_orbits(derived(d, "half_cheetah", tmp_path),
                                                     shipped, d.states)
    rootz = [c for c in d.candidates if c.label == "translate rootz"]
    assert not rootz[0].kept and rootz[0].defect > 1e-3


def test_ant_orbits_are_the_shipped_ones():
    d = run(make_env("ant"))
    assert labels(d) == ["translation", "translation", "rotation"]
    assert d.group[2].freqs == (1, 2)  # the quaternion turns at half the rate of the plane
    assert_same_orbits(d, "ant")
    assert "qz = 0 with qw > 0" in d.section.choices


def test_parking_orbits_are_the_shipped_ones():
    """Each car's SE(2) and each goal's (position and heading); the shipped goal group also
    translates the goal's velocity, which the simulator holds at 0: refused here."""
    # highway-env steps are slow (a few hundred a second): few states, the fewest derivatives
    # (n + 2 = 26 states: 1,248 equations for 520 unknowns), and no elementary candidates (that
    # stage is the same code as for the MuJoCo environments above)
    d = run(make_env("parking"), D.Settings(states=6, horizon=1, lie_samples=1, elementary=False))
    assert sorted(labels(d)) == ["rotation"] * 4 + ["translation"] * 8
    off = tuple(f"goal{k}_{p}" for k in (1, 2) for p in ("dy", "dz"))
    assert_same_orbits(d, "parking", off)
    assert d.group_test.kept


# --------------------------------------------------------------------------------------------
# environments it was never tuned on
# --------------------------------------------------------------------------------------------

def test_swimmer_is_planar_se2_with_its_heading_an_angle():
    d = run(D.make_adapter("gym:Swimmer-v5"))
    assert labels(d) == ["translation", "translation", "rotation"]
    names = d.state_names
    assert [names[i] for i in d.section.angle_states] == ["free_body_rot"]
    m = d.group[2].matrix(0.5)
    r = np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
    assert np.isclose(m[2, -1], 0.5)  # the heading shifts by the angle ...
    assert np.allclose(m[0:2, 0:2], r) and np.allclose(m[5:7, 5:7], r)  # position, velocity turn
    assert not np.any(m[3:5, :-1] - np.eye(11)[3:5, :-1])  # the joint angles do not


def test_hopper_translates_along_x_only():
    d = run(D.make_adapter("gym:Hopper-v5"))
    assert labels(d) == ["translation"] and d.state_names[d.group[0].pivot] == "rootx"
    rootz = [c for c in d.candidates if c.label == "translate rootz"]
    assert not rootz[0].kept and rootz[0].defect > 1e-3


def test_inverted_pendulum_slider_limits_leave_no_symmetry():
    """The cart's translation commutes with the step for most states (median defect ~1e-16)
    and breaks where the slider's limit is reached: refused; nothing is proposed."""
    d = run(D.make_adapter("gym:InvertedPendulum-v5"), D.Settings(states=24, horizon=2))
    assert not d.found
    slider = [c for c in d.candidates if c.label.startswith("translate") and "slider" in c.label
              and c.family == "translation"]
    assert not slider[0].kept and slider[0].defect > 0.1


DOUBLE_PENDULUM = """
<mujoco>
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <worldbody>
    <body pos="0 0 2">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05" mass="1"/>
      <body pos="0 0 -0.5">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05" mass="1"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="shoulder" gear="5" ctrlrange="-1 1"/><motor joint="elbow" gear="5" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


class DoublePendulum(EnvAdapter):
    """A MuJoCo double pendulum under gravity (unlimited hinges), observed as qpos, qvel."""

    name = "double_pendulum"

    def __init__(self):
        import mujoco

        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(DOUBLE_PENDULUM)
        self.data = mujoco.MjData(self.model)
        self.state_names, self.control_names = D.mujoco_names(self.model)
        super().__init__()

    def make(self, seed=None):
        return None

    def obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).copy()

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.data.qpos[:] = rng.uniform(-np.pi, np.pi, 2)
        self.data.qvel[:] = rng.normal(0, 1, 2)
        self.mujoco.mj_forward(self.model, self.data)
        return self.obs()

    def step(self, u):
        self.data.ctrl[:] = u
        for _ in range(4):
            self.mujoco.mj_step(self.model, self.data)
        return self.obs(), False, False

    def set_state(self, x):
        self.data.qpos[:], self.data.qvel[:] = x[:2], x[2:]
        self.data.qacc_warmstart[:] = 0.0
        self.mujoco.mj_forward(self.model, self.data)
        return self.obs()

    def close(self):
        pass


def test_a_double_pendulum_under_gravity_has_none_at_all():
    d = run(DoublePendulum(), D.Settings(states=16, horizon=2))
    assert d.state_names == ("shoulder", "elbow", "v_shoulder", "v_elbow")
    assert not d.found
    assert [d.state_names[i] for i in d.angle_valued] == ["shoulder", "elbow"]
    assert not any(c.kept for c in d.candidates if c.family in ("combination", "rotation",
                                                                "translation", "scaling"))


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------

def test_discover_command_writes_a_spec_that_derives_and_checks(tmp_path, capsys):
    code = main(["discover", "gym:Swimmer-v5", "-o", "found/swimmer.yaml", "--states", "10",
                 "--horizon", "1", "-q"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "check-symmetry OK" in out and "group: SO(2) x| R^2" in out
    spec = tmp_path / "found/swimmer.yaml"
    report = json.loads((tmp_path / "found/swimmer.discover.json").read_text())
    assert report["verification"]["check_passed"] and report["spec"] == "found/swimmer.yaml"
    assert report["env_kwargs"] == {"exclude_current_positions_from_observation": False}
    assert len(report["candidates"]) > 50
    md = (tmp_path / "found/swimmer.discover.md").read_text()
    assert "## Every candidate" in md and "rotate (slider1, v_slider1)" in md
    kwargs = json.dumps(report["env_kwargs"])
    assert main(["check-symmetry", "gym:Swimmer-v5", str(spec), "--env-kwargs", kwargs,
                 "--states", "10"]) == 0


def test_discover_command_without_a_symmetry_writes_the_report_only(tmp_path, capsys):
    code = main(["discover", "gym:InvertedPendulum-v5", "--states", "16", "-q"])
    out = capsys.readouterr().out
    assert code == 1 and "no symmetry found" in out
    assert not (tmp_path / "discovered/invertedpendulum_v5.yaml").exists()
    assert (tmp_path / "discovered/invertedpendulum_v5.discover.md").is_file()


@pytest.mark.parametrize("argv, message", [
    (["discover", "nosuchenv"], "unknown environment"),
    (["discover", "gym:Pusher-v5"], "cannot set the state of Pusher-v5"),
    (["discover", "gym:Swimmer-v5", "-o", "x.txt"], "ends in .yaml"),
    (["discover", "reacher", "--env-kwargs", '{"a": 1}'], "--env-kwargs is for gym"),
])
def test_discover_command_refuses_bad_input_in_one_line(argv, message, tmp_path, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]
    assert not any(tmp_path.rglob("*.yaml")) and not any(tmp_path.rglob("*.md"))
