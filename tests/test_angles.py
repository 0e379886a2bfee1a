"""Angle-valued state components (issue 10, item 3): behaviour at the seam theta = +-pi.

specs/unicycle_angle.yaml is the unicycle with its heading as an angle theta; specs/trailer.yaml
adds a trailer heading psi, whose hitch angle psi - theta is the reduced coordinate. The truths
here are hand-derived (SE(2) in the plane) or the (cos, sin) unicycle of specs/unicycle.yaml.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BACKENDS, Backend, assert_close, wrap_angle

EPS = 1e-7
per_backend = pytest.mark.parametrize("backend", BACKENDS)


def seam_states(rng, n, columns):
    """n states with x, y ~ N(0, 2^2) and each angle column just below pi or just above -pi."""
    x = rng.normal(scale=2.0, size=(n, columns))
    for k in range(2, columns):
        x[:, k] = np.where(rng.random(n) < 0.5, np.pi, -np.pi) - np.sign(rng.random(n) - 0.5) * rng.uniform(0, 1e-3, n)
    return x


def random_group(rng, n):
    return np.stack([rng.normal(scale=2.0, size=n), rng.normal(scale=2.0, size=n), rng.uniform(-np.pi, np.pi, n)], 1)


@per_backend
def test_unicycle_gamma_is_hand_derived_and_single_valued(backend):
    B = Backend("unicycle_angle", backend)
    rng = np.random.default_rng(0)
    x = seam_states(rng, 64, 3)
    gam = B("gamma", x)
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    want = np.stack([-x[:, 0] * c - x[:, 1] * s, x[:, 0] * s - x[:, 1] * c, wrap_angle(-x[:, 2])], 1)
    assert_close(gam, want, scale=10.0, tol=1e-12, angle_mask=[False, False, True], what="gamma vs hand-derived")
    assert np.all((gam[:, 2] > -np.pi) & (gam[:, 2] <= np.pi)), "gamma's angle must lie in (-pi, pi]"
    # theta and theta + 2 pi k are the same state: the same gamma, exactly (not only modulo 2 pi),
    # except for the representatives +-pi of the same angle, which are equal modulo 2 pi
    for k in (-2, -1, 1, 3):
        shifted = x.copy()
        shifted[:, 2] += 2 * np.pi * k
        other = B("gamma", shifted)
        assert_close(other[:, :2], gam[:, :2], scale=10.0, tol=1e-12, what=f"gamma at theta + {k} * 2 pi")
        assert np.all(np.abs(wrap_angle(other[:, 2] - gam[:, 2])) < 1e-11)


@per_backend
def test_unicycle_gamma_continuous_across_the_seam(backend):
    """States just either side of theta = pi are close: so are their frames (modulo 2 pi)."""
    B = Backend("unicycle_angle", backend)
    rng = np.random.default_rng(1)
    below = rng.normal(scale=2.0, size=(32, 3))
    below[:, 2] = np.pi - EPS
    above = below.copy()
    above[:, 2] = -np.pi + EPS
    g_below, g_above = B("gamma", below), B("gamma", above)
    d = g_below - g_above
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-5
    # the angle jumps by 2 pi there (single-valued in (-pi, pi]), nothing else does
    assert np.abs(g_below[:, 2] - g_above[:, 2]).min() > 2 * np.pi - 1e-5


@per_backend
def test_unicycle_matches_the_cos_sin_unicycle(backend):
    """The angle unicycle is the (c, s) unicycle of specs/unicycle.yaml read through (cos, sin)."""
    A, C = Backend("unicycle_angle", backend), Backend("unicycle", backend)
    rng = np.random.default_rng(2)
    x = np.concatenate([seam_states(rng, 32, 3), rng.normal(scale=2.0, size=(32, 3))])
    xc = np.stack([x[:, 0], x[:, 1], np.cos(x[:, 2]), np.sin(x[:, 2])], 1)
    g = random_group(rng, len(x))
    assert_close(A("gamma", x), C("gamma", xc), scale=10.0, tol=1e-12, angle_mask=[False, False, True],
                 what="gamma: angle vs (c, s) unicycle")
    moved, moved_c = A("phi", g, x), C("phi", g, xc)
    assert_close(moved[:, :2], moved_c[:, :2], scale=10.0, tol=1e-12, what="phi on (x, y)")
    assert_close(np.stack([np.cos(moved[:, 2]), np.sin(moved[:, 2])], 1), moved_c[:, 2:], tol=1e-12,
                 what="phi on the heading")
    assert np.all((moved[:, 2] > -np.pi) & (moved[:, 2] <= np.pi)), "phi's angle must lie in (-pi, pi]"


@per_backend
def test_trailer_rho_continuous_across_the_seam(backend):
    """The hitch angle psi - theta, when theta and psi sit either side of the seam, is small."""
    B = Backend("trailer", backend)
    rng = np.random.default_rng(3)
    x = rng.normal(scale=2.0, size=(32, 4))
    gap = rng.uniform(-0.5, 0.5, 32)
    x[:, 2] = np.pi - EPS
    x[:, 3] = -np.pi + EPS + gap  # the trailer heading just across the seam
    r = B("rho", x)[:, 0]
    assert_close(r, wrap_angle(x[:, 3] - x[:, 2]), tol=1e-9, what="rho vs the hitch angle")
    assert np.abs(r - (2 * EPS + gap)).max() < 1e-9, "rho must not jump by 2 pi at the seam"
    # rho of the same states written with other representatives of the angles
    y = x + 2 * np.pi * np.array([0, 0, 1, -2])
    assert_close(B("rho", y), B("rho", x), tol=1e-9, what="rho at theta + 2 pi, psi - 4 pi")


@per_backend
@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_deltas_are_wrapped(stem, backend):
    B = Backend(stem, backend)
    rng = np.random.default_rng(4)
    n = len(B.mod.STATE_NAMES)
    angles = np.arange(n) >= 2
    x = seam_states(rng, 64, n)
    d = rng.normal(scale=2.0, size=(64, n))
    d[:, angles] = rng.uniform(-4 * np.pi, 4 * np.pi, (64, int(angles.sum())))  # many turns
    for fname in ("reconstruct", "reduce_delta"):
        out = B(fname, x, d)
        assert np.all((out[:, angles] > -np.pi) & (out[:, angles] <= np.pi)), f"{fname}: angle deltas in (-pi, pi]"
        assert_close(out[:, angles], wrap_angle(d[:, angles]), tol=1e-9, angle_mask=[True] * int(angles.sum()),
                     what=f"{fname} on the angles: d modulo 2 pi")
    # inverse of each other, up to the wrap of the angle deltas
    want = d.copy()
    want[:, angles] = wrap_angle(d[:, angles])
    assert_close(B("reconstruct", x, B("reduce_delta", x, d)), want, scale=10.0, tol=1e-9,
                 what="reconstruct(reduce_delta(d)) vs d wrapped")
    assert_close(B("reduce_delta", x, B("reconstruct", x, d)), want, scale=10.0, tol=1e-9,
                 what="reduce_delta(reconstruct(d)) vs d wrapped")
    # a step across the seam: theta from pi - 0.1 to -pi + 0.1 is a turn of 0.2, not -2 pi + 0.2
    step = np.zeros((64, n))
    step[:, angles] = 0.2
    after = x + B("reconstruct", x, step)
    after[:, angles] = wrap_angle(after[:, angles])  # as a simulator reports it: in (-pi, pi]
    assert np.abs(after - x)[:, angles].max() > 6, "the fixture must cross the seam"
    assert_close(B("reduce_delta", x, after - x), step, scale=10.0, tol=1e-9,
                 what="the step across the seam, its delta not wrapped first")


@per_backend
@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_equivariance_at_the_seam(stem, backend):
    """Under random group elements, at states on the seam: rho invariant, the frame equivariant,
    and the paper's model x + reconstruct(x, fbar(canonicalize(x, u))) equivariant."""
    B = Backend(stem, backend)
    rng = np.random.default_rng(5)
    n = len(B.mod.STATE_NAMES)
    amask = np.arange(n) >= 2
    x = seam_states(rng, 64, n)
    u = rng.normal(size=(64, 2))
    g = random_group(rng, 64)
    gx = B("phi", g, x)
    k = len(B.mod.REDUCED_NAMES)
    assert_close(B("rho", gx), B("rho", x), tol=1e-9, angle_mask=[True] * k, what="rho(phi_g x) vs rho(x)")
    assert_close(B("compose", B("gamma", gx), g), B("gamma", x), scale=10.0, tol=1e-9,
                 angle_mask=[False, False, True], what="gamma(phi_g x) * g vs gamma(x)")

    def fbar(xbar, ubar):
        z = np.concatenate([xbar, ubar], axis=-1)
        return np.tanh(z @ np.linspace(-1, 1, z.shape[1] * n).reshape(z.shape[1], n)) * 2.0

    def F(xs, us):
        xbar, ubar = B("canonicalize", xs, us)
        return xs + B("reconstruct", xs, fbar(xbar, ubar))

    assert_close(F(gx, u), B("phi", g, F(x, u)), scale=10.0, tol=1e-9, angle_mask=amask,
                 what="F(phi_g x, u) vs phi_g F(x, u)")


@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_numpy_equals_torch_at_the_seam(stem):
    N, T = Backend(stem, "numpy"), Backend(stem, "torch")
    rng = np.random.default_rng(6)
    n = len(N.mod.STATE_NAMES)
    x = seam_states(rng, 64, n)
    g = random_group(rng, 64)
    d = rng.uniform(-4 * np.pi, 4 * np.pi, (64, n))
    for fname, args in {"gamma": (x,), "gamma_inv": (x,), "rho": (x,), "phi": (g, x), "phi_inv": (g, x),
                        "reconstruct": (x, d), "reduce_delta": (x, d)}.items():
        a, b = N(fname, *args), T(fname, *args)
        # equal to rounding; an angle at exactly +-pi may come out as either representative
        diff = np.abs(a - b)
        diff = np.minimum(diff, np.abs(np.abs(diff) - 2 * np.pi))
        assert np.all(diff < 1e-12), f"{fname}: torch vs numpy differ by {diff.max(initial=0.0)}"
