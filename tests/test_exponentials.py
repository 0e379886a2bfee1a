"""Real parameters inside exp(), cosh() and sinh() (issue 10, item 4).

specs/exp_scaling.yaml scales by exp(s); specs/boost.yaml is the Lorentz boost of rapidity b
on two events (t, x), (t2, x2). The truths are hand-derived (tanh(b) = -x/t puts an event at
rest; t**2 - x**2 and t t2 - x x2 are the invariants) or the positive-kind scaling of
specs/linear_scaling.yaml.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import BACKENDS, ROOT, Backend, assert_close

per_backend = pytest.mark.parametrize("backend", BACKENDS)


def timelike(rng, n):
    """n events with |x| < |t| (both time orientations) and a second event anywhere."""
    t = rng.choice([-1.0, 1.0], n) * rng.uniform(0.5, 3.0, n)
    x = t * rng.uniform(-0.95, 0.95, n)
    return np.stack([t, x, rng.normal(scale=2.0, size=n), rng.normal(scale=2.0, size=n)], 1)


@per_backend
def test_exp_scaling_gamma_is_minus_log(backend):
    B = Backend("exp_scaling", backend)
    rng = np.random.default_rng(0)
    x = np.stack([np.exp(rng.uniform(-5, 5, 64)), rng.normal(size=64)], 1)
    assert_close(B("gamma", x)[:, 0], -np.log(x[:, 0]), tol=1e-12, what="gamma vs -log(x)")
    assert_close(B("gamma_inv", x)[:, 0], np.log(x[:, 0]), tol=1e-12, what="gamma_inv vs log(x)")
    assert_close(B("rho", x)[:, 0], x[:, 1] / x[:, 0], scale=1.0, tol=1e-12, what="rho vs v/x")
    g = rng.normal(scale=2.0, size=(64, 1))
    assert_close(B("phi", g, x), np.exp(g) * x, scale=1.0, tol=1e-12, what="phi vs exp(s) x")
    assert_close(B("compose", g, g[::-1]), g + g[::-1], tol=1e-12, what="compose vs s1 + s2")
    with np.errstate(all="ignore"):
        off = B("gamma", np.array([[-1.0, 2.0], [0.0, 1.0]]))
    assert np.isnan(off).all(), "gamma must be undefined (NaN) off the domain x > 0"


@per_backend
def test_exp_scaling_is_the_positive_scaling(backend):
    """exp(gamma) of the exp spelling is gamma of the positive kind (linear_scaling.yaml)."""
    E, P = Backend("exp_scaling", backend), Backend("linear_scaling", backend)
    rng = np.random.default_rng(1)
    x = np.stack([np.exp(rng.uniform(-3, 3, 64)), rng.normal(size=64)], 1)
    assert_close(np.exp(E("gamma", x)), P("gamma", x), tol=1e-12, what="exp(gamma) vs positive gamma")
    assert_close(E("rho", x), P("rho", x), scale=1.0, tol=1e-12, what="rho")


@per_backend
def test_boost_frame_is_hand_derived(backend):
    B = Backend("boost", backend)
    rng = np.random.default_rng(2)
    ev = timelike(rng, 64)
    t, x, t2, x2 = ev.T
    assert_close(B("gamma", ev)[:, 0], -np.arctanh(x / t), tol=1e-12, what="gamma vs -atanh(x/t)")
    rho = B("rho", ev)
    assert_close(rho[:, 0], np.sign(t) * np.sqrt(t**2 - x**2), tol=1e-12, what="rho vs proper time")
    assert_close(rho[:, 0] * rho[:, 1], t * t2 - x * x2, scale=10.0, tol=1e-12, what="Minkowski product")
    assert_close(rho[:, 1] ** 2 - rho[:, 2] ** 2, t2**2 - x2**2, scale=10.0, tol=1e-11, what="t2^2 - x2^2")
    assert_close(B("phi", B("gamma", ev), ev)[:, 1], np.zeros(64), tol=1e-12, what="the event at rest")


@per_backend
def test_boost_invariance_and_equivariance(backend):
    """Under random rapidities: t^2 - x^2 and rho are invariant, the frame is equivariant."""
    B = Backend("boost", backend)
    rng = np.random.default_rng(3)
    ev = timelike(rng, 64)
    b = rng.normal(scale=1.5, size=(64, 1))
    moved = B("phi", b, ev)
    t, x = moved[:, 0], moved[:, 1]
    assert_close(t**2 - x**2, ev[:, 0] ** 2 - ev[:, 1] ** 2, scale=10.0, tol=1e-10, what="t^2 - x^2")
    assert_close(B("rho", moved), B("rho", ev), scale=10.0, tol=1e-10, what="rho(phi_b x) vs rho(x)")
    assert_close(B("gamma", moved) + b, B("gamma", ev), scale=10.0, tol=1e-10, what="gamma(phi_b x) + b")
    assert_close(B("phi_inv", b, moved), ev, scale=10.0, tol=1e-10, what="phi_inv(b, phi(b, x))")


def test_boost_numpy_equals_torch():
    N, T = Backend("boost", "numpy"), Backend("boost", "torch")
    rng = np.random.default_rng(4)
    ev = timelike(rng, 64)
    b = rng.normal(scale=1.5, size=(64, 1))
    d = rng.normal(size=(64, 4))
    for fname, args in {"gamma": (ev,), "rho": (ev,), "phi": (b, ev), "reconstruct": (ev, d),
                        "reduce_delta": (ev, d)}.items():
        assert_close(T(fname, *args), N(fname, *args), scale=10.0, tol=1e-12, what=f"{fname}: torch vs numpy")


def test_stated_law_is_lifted_too(tmp_path):
    """group.law written in s (s_1 + s_2) is read as exp(s) = exp(s_1) exp(s_2) and accepted."""
    text = (ROOT / "specs" / "exp_scaling.yaml").read_text().replace(
        "  name: (R, +) by exp\n", "  name: (R, +) by exp\n  law: {s: s_1 + s_2}\n")
    assert "law:" in text
    (tmp_path / "law.yaml").write_text(text)
    run = subprocess.run([sys.executable, str(ROOT / "cli.py"), "derive", "law.yaml", "-o", "out"],
                         cwd=tmp_path, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stderr
    assert "g1 * g2     = (s_1 + s_2) (spec)" in run.stdout
