"""Hand-derived regressions for the library of systems beyond the paper.

Each expected rho (and canonical control) below was derived by hand from the spec's action and
cross-section, written out with numpy, and compared with both generated modules at random
states built here (not with cartan's sampler).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import derive, load_generated

RNG = np.random.default_rng(1234)
N = 64


def _unit(n):
    a = RNG.uniform(-np.pi, np.pi, n)
    return np.cos(a), np.sin(a)


def _check(stem, x, expected_rho, u=None, expected_u=None):
    for backend in ("numpy", "torch"):
        mod = load_generated(stem, backend)
        xin = x if backend == "numpy" else torch.tensor(x)
        got = mod.rho(xin)
        got = got if backend == "numpy" else got.numpy()
        assert got.shape == expected_rho.shape
        np.testing.assert_allclose(got, expected_rho, rtol=1e-12, atol=1e-12)
        if u is not None:
            uin = u if backend == "numpy" else torch.tensor(u)
            _, ubar = mod.canonicalize(xin, uin)
            ubar = ubar if backend == "numpy" else ubar.numpy()
            np.testing.assert_allclose(ubar, expected_u, rtol=1e-12, atol=1e-12)


def test_unicycle_has_nothing_left_to_reduce():
    c, s = _unit(N)
    x = np.stack([RNG.normal(size=N), RNG.normal(size=N), c, s], axis=1)
    _check("unicycle", x, np.zeros((N, 0)))
    g = load_generated("unicycle", "numpy")
    # gamma moves the robot to the origin heading along x: R(-heading) (-p).
    heading = np.arctan2(s, c)
    expected = np.stack([-(c * x[:, 0] + s * x[:, 1]), s * x[:, 0] - c * x[:, 1], -heading], axis=1)
    got = g.gamma(x)
    np.testing.assert_allclose(got[:, :2], expected[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(got[:, 2]), np.cos(expected[:, 2]), atol=1e-12)


def test_point_mass_rho_is_the_velocity():
    x = RNG.normal(size=(N, 4))
    _check("point_mass", x, x[:, 2:4])


def test_cartpole_rho_drops_the_cart_position():
    x = RNG.normal(size=(N, 4))
    u = RNG.normal(size=(N, 1))
    _check("cartpole", x, x[:, 1:4], u=u, expected_u=u)


def test_two_points_rho_is_the_distance_and_the_branch_puts_point_two_on_positive_x():
    x = RNG.normal(size=(N, 4)) * 3
    dist = np.hypot(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1])
    _check("two_points", x, dist[:, None])
    mod = load_generated("two_points", "numpy")
    moved = mod.phi(mod.gamma(x), x)
    np.testing.assert_allclose(moved[:, :2], 0, atol=1e-12)
    np.testing.assert_allclose(moved[:, 3], 0, atol=1e-12)
    np.testing.assert_allclose(moved[:, 2], dist, rtol=1e-12)  # on the positive axis


def test_linear_scaling_rho_and_control_are_ratios_on_the_domain():
    x = np.stack([RNG.uniform(0.2, 3.0, N), RNG.normal(size=N)], axis=1)  # domain x1 > 0
    u = RNG.normal(size=(N, 1))
    _check("linear_scaling", x, (x[:, 1] / x[:, 0])[:, None], u=u, expected_u=u / x[:, :1])
    mod = load_generated("linear_scaling", "numpy")
    np.testing.assert_allclose(mod.gamma(x)[:, 0], 1 / x[:, 0], rtol=1e-12)


def test_planar_quadrotor_keeps_attitude_and_velocities():
    x = RNG.normal(size=(N, 6))
    _check("planar_quadrotor", x, x[:, 2:6])


def test_parking_joint_rho_is_the_scene_in_car_one_frame():
    cars = []
    for _ in range(4):
        c, s = _unit(N)
        cars.append(np.stack([RNG.normal(size=N) * 10, RNG.normal(size=N) * 10, RNG.normal(size=N),
                              RNG.normal(size=N), c, s], axis=1))
    x = np.concatenate(cars, axis=1)
    c1, s1 = cars[0][:, 4], cars[0][:, 5]

    def to_car1(v):  # R(-heading_1) v
        return np.stack([c1 * v[:, 0] + s1 * v[:, 1], -s1 * v[:, 0] + c1 * v[:, 1]], axis=1)

    p1 = cars[0][:, :2]
    parts = [to_car1(cars[0][:, 2:4])]
    for other in cars[1:]:
        parts += [to_car1(other[:, :2] - p1), to_car1(other[:, 2:4]), to_car1(other[:, 4:6])]
    expected = np.concatenate(parts, axis=1)
    assert expected.shape == (N, 20)
    _check("parking_joint", x, expected)


@pytest.mark.parametrize("stem", ["unicycle", "two_points", "parking_joint", "linear_scaling"])
def test_library_summaries_name_the_singular_set(stem):
    d = derive(stem)  # cartan.derive("specs/<stem>.yaml") from the repository root, cached
    text = d.summary()
    assert "singular set" in text
    if stem == "linear_scaling":
        assert "x1 = 0" in text and "domain: x1 > 0" in text
