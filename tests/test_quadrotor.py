"""specs/quadrotor.yaml against an independent quadrotor model written here.

The model (not cartan's): a rigid body with mass m and a diagonal, non-symmetric inertia J,
four rotors on the body x and y axes at arm length L pushing along the body z axis, gravity
-g e_z in the world frame. State (x, y, z, p_w, p_x, p_y, p_z, v (world), omega (body)):

    position' = v
    v'        = R(p) (0, 0, f_1 + f_2 + f_3 + f_4) / m - (0, 0, g)
    p'        = p * (0, omega) / 2                     (Hamilton product)
    omega'    = J^-1 (tau - omega x J omega),  tau = (L (f_2 - f_4), L (f_3 - f_1), k (f_1 - f_2 + f_3 - f_4))

stepped with RK4. The symmetry claimed by the spec is checked the way the paper defines it:
step(phi_g(x), psi_g(u)) = phi_g(step(x, u)) for random states, thrusts and group elements, with
phi_g the generated module's. A roll (rotation about a horizontal axis) is not a symmetry
(gravity), and a spec that leaves the world-frame velocity unrotated is not either: both must
break the same check. The generated phi is also compared with the physical transformation
written here (yaw quaternion times p, R_z(alpha) on position and velocity, alpha = 2 beta).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import cartan
from conftest import BACKENDS, Backend, assert_close, spec_path

ROOT = Path(__file__).resolve().parents[1]
MASS, GRAVITY, ARM, DRAG = 0.9, 9.81, 0.17, 0.016
INERTIA = np.array([0.0042, 0.0051, 0.0083])  # Jx != Jy: no symmetry about the body z axis
DT, STEPS = 0.01, 20


def qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotation(p):
    """R(p) (..., 3, 3) of a unit quaternion (w, x, y, z), body to world."""
    w, x, y, z = np.moveaxis(p, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def derivative(s, f):
    p, v, w = s[..., 3:7], s[..., 7:10], s[..., 10:13]
    thrust = f.sum(-1)
    acc = rotation(p)[..., :, 2] * (thrust / MASS)[..., None]
    acc[..., 2] -= GRAVITY
    pdot = 0.5 * qmul(p, np.concatenate([np.zeros_like(w[..., :1]), w], -1))
    tau = np.stack([ARM * (f[..., 1] - f[..., 3]), ARM * (f[..., 2] - f[..., 0]),
                    DRAG * (f[..., 0] - f[..., 1] + f[..., 2] - f[..., 3])], -1)
    wdot = (tau - np.cross(w, INERTIA * w)) / INERTIA
    return np.concatenate([v, pdot, acc, wdot], -1)


def step(s, f):
    """STEPS RK4 steps of DT with the thrusts held."""
    for _ in range(STEPS):
        k1 = derivative(s, f)
        k2 = derivative(s + DT / 2 * k1, f)
        k3 = derivative(s + DT / 2 * k2, f)
        k4 = derivative(s + DT * k3, f)
        s = s + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def states(rng, n):
    p = rng.standard_normal((n, 4))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return np.concatenate([rng.normal(0, 3, (n, 3)), p, rng.normal(0, 2, (n, 3)),
                           rng.normal(0, 1.5, (n, 3))], 1)


def thrusts(rng, n):
    return rng.uniform(0.5, 4.0, (n, 4))


def physical_phi(alpha, t, s):
    """Yaw by alpha about the vertical, then translation t: by hand, not from the spec."""
    c, sn = np.cos(alpha), np.sin(alpha)
    rz = np.stack([np.stack([c, -sn, 0 * c], -1), np.stack([sn, c, 0 * c], -1),
                   np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2)
    q = np.stack([np.cos(alpha / 2), 0 * c, 0 * c, np.sin(alpha / 2)], -1)
    return np.concatenate([np.einsum("nij,nj->ni", rz, s[:, 0:3]) + t, qmul(q, s[:, 3:7]),
                           np.einsum("nij,nj->ni", rz, s[:, 7:10]), s[:, 10:13]], 1)


def group(rng, n):
    return np.concatenate([rng.uniform(-np.pi, np.pi, (n, 1)), rng.normal(0, 5, (n, 3))], 1)


def test_the_model_conserves_what_it_should():
    """The reference model itself: hovering thrust keeps a level body still, the quaternion
    stays unit up to RK4's truncation, and free fall with no thrust drops z by g t^2 / 2."""
    rng = np.random.default_rng(0)
    s = states(rng, 50)
    after = step(s, thrusts(rng, 50))
    np.testing.assert_allclose(np.linalg.norm(after[:, 3:7], axis=1), 1.0, atol=1e-5)  # RK4
    level = np.zeros((1, 13))
    level[0, 3] = 1.0
    hover = step(level, np.full((1, 4), MASS * GRAVITY / 4))
    np.testing.assert_allclose(hover, level, atol=1e-12)
    fall = step(level, np.zeros((1, 4)))
    t = DT * STEPS
    np.testing.assert_allclose(fall[0, 2], -GRAVITY * t * t / 2, rtol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_generated_phi_is_the_physical_yaw_and_translation(backend):
    spec_path("quadrotor")
    rng = np.random.default_rng(1)
    B = Backend("quadrotor", backend)
    assert tuple(B.mod.PARAM_NAMES) == ("beta", "t_x", "t_y", "t_z")
    s, g = states(rng, 200), group(rng, 200)
    assert_close(B("phi", g, s), physical_phi(2 * g[:, 0], g[:, 1:4], s), scale=10.0, tol=1e-12,
                 what="phi vs the yaw quaternion and R_z(2 beta)")
    u = thrusts(rng, 200)
    assert_close(B("psi", g, u), u, what="thrusts invariant")


@pytest.mark.parametrize("backend", BACKENDS)
def test_symmetry_commutes_with_the_independent_model(backend):
    """step(phi_g x, psi_g u) = phi_g(step(x, u)) with the generated phi and psi."""
    spec_path("quadrotor")
    rng = np.random.default_rng(2)
    B = Backend("quadrotor", backend)
    s, u = states(rng, 300), thrusts(rng, 300)
    g = group(rng, 300)
    moved_then_stepped = step(B("phi", g, s), B("psi", g, u))
    stepped_then_moved = B("phi", g, step(s, u))
    err = np.abs(moved_then_stepped - stepped_then_moved).max()
    assert err < 1e-10, err
    # and the group really moved things
    assert np.abs(B("phi", g, s) - s).max() > 1.0


def test_roll_is_not_a_symmetry_and_the_check_sees_it():
    """The same check with a rotation about the x axis (gravity is not invariant under it)."""
    rng = np.random.default_rng(3)
    s, u = states(rng, 100), thrusts(rng, 100)
    a = rng.uniform(0.3, 1.0, 100)
    q = np.stack([np.cos(a / 2), np.sin(a / 2), 0 * a, 0 * a], -1)
    rx = rotation(q)

    def roll(x):
        return np.concatenate([np.einsum("nij,nj->ni", rx, x[:, 0:3]), qmul(q, x[:, 3:7]),
                               np.einsum("nij,nj->ni", rx, x[:, 7:10]), x[:, 10:13]], 1)

    err = np.abs(step(roll(s), u) - roll(step(s, u))).max()
    assert err > 1e-3


def test_unrotated_velocity_spec_breaks_the_model(tmp_path):
    """A quadrotor spec whose yaw leaves the world-frame velocity alone derives, passes its own
    group axioms, and is caught by the independent model."""
    text = (ROOT / "specs/quadrotor.yaml").read_text()
    text = re.sub(r"(?m)^    v_x: .*$", "    v_x: v_x", text)
    text = re.sub(r"(?m)^    v_y: .*$", "    v_y: v_y", text)
    (tmp_path / "quadrotor_wrong.yaml").write_text(text)
    frame = cartan.load_frame(tmp_path / "quadrotor_wrong.yaml", "numpy")
    rng = np.random.default_rng(4)
    s, u = states(rng, 100), thrusts(rng, 100)
    g = frame.sample_group(100, rng, scale=5.0)
    err = np.abs(step(frame.phi(g, s), frame.psi(g, u)) - frame.phi(g, step(s, u)))
    assert err.max() > 1e-2
    names = list(frame.STATE_NAMES)
    assert err[:, names.index("x")].max() > 1e-3  # the position drifts the unrotated way


@pytest.mark.parametrize("backend", BACKENDS)
def test_frame_removes_yaw_and_position(backend):
    """gamma(x) moves x to the origin with p_z = 0 and p_w > 0, and the tilt and body rate are
    what rho keeps: its (p_w, p_x, p_y) is the attitude with its yaw taken off."""
    spec_path("quadrotor")
    rng = np.random.default_rng(5)
    B = Backend("quadrotor", backend)
    s = states(rng, 200)
    on = B("phi", B("gamma", s), s)
    assert_close(on[:, [0, 1, 2, 6]], np.zeros((200, 4)), scale=5.0, tol=1e-12,
                 what="position and p_z on the cross-section")
    assert (on[:, 3] > 0).all()
    rho = B("rho", s)
    assert_close(rho, on[:, [3, 4, 5, 7, 8, 9, 10, 11, 12]], scale=5.0, tol=1e-12, what="rho")
    # the yaw-free attitude has the same body z axis tilt angle as the original
    assert_close(rotation(on[:, 3:7])[:, 2, 2], rotation(s[:, 3:7])[:, 2, 2], tol=1e-12,
                 what="tilt of the body z axis")
