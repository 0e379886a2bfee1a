"""Solver scale: the shortcuts that made the rotation chain and the affine group fast give the
same answers as the slow routes they replace.

- ``poly_coeffs`` (coefficients read from the expanded sum) equals ``sp.Poly(...).coeffs()``,
  order included, and refuses what is not polynomial in the variables;
- ``angle_expression`` with the numerical pre-selection of angle sums still recognises every
  sum k . angles (k in {-1, 0, 1}) and falls back to atan2 where there is none;
- the four-link rotation chain derives with the law read as sums of angles, and its frame is
  right (derived without a time budget: a wall-clock budget that must not fire fails on a
  loaded machine, and speed is for benchmark scripts, not tests);
- ``Ideal.is_zero`` on an unexpanded difference of fractions agrees with the expanded route.
"""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import cartan
from cartan.algebra import Ideal, angle_expression, poly_coeffs

ROOT = Path(__file__).resolve().parents[1]


def test_poly_coeffs_is_sp_poly_coeffs():
    x, y, z, a, b = sp.symbols("x y z a b", real=True)
    rng = random.Random(7)
    atoms = [a, b, sp.cos(a), sp.sqrt(b ** 2 + 1), a * b, sp.Rational(3, 2), 1]
    for _ in range(300):
        expr = sum(rng.randint(-3, 3) * rng.choice(atoms) * x ** rng.randint(0, 3)
                   * y ** rng.randint(0, 2) * rng.choice([1, z, z ** 2, a * z]) for _ in range(7))
        expr = sp.expand(expr)
        if expr == 0:
            continue
        assert poly_coeffs(expr, (x, y, z)) == sp.Poly(expr, x, y, z).coeffs(), expr
        assert poly_coeffs(expr, (z, x)) == sp.Poly(expr, z, x).coeffs(), expr


@pytest.mark.parametrize("bad", ["sqrt(x) + a", "1/x + a", "exp(x)*a", "cos(x)"])
def test_poly_coeffs_refuses_non_polynomials(bad):
    x, a = sp.symbols("x a", real=True)
    with pytest.raises(sp.PolynomialError):
        poly_coeffs(sp.sympify(bad, locals={"x": x, "a": a}), (x,))


def test_angle_sums_are_recognised():
    angles = sp.symbols("a1:6", real=True)
    for ks in [(1, 1, 0, 0, 0), (1, -1, 1, 0, 1), (0, 0, 0, 0, -1), (1, 1, 1, 1, 1)]:
        total = sum(k * a for k, a in zip(ks, angles))
        c, s = sp.expand(sp.expand_trig(sp.cos(total))), sp.expand(sp.expand_trig(sp.sin(total)))
        assert angle_expression(c, s, angles) == total


def test_no_angle_sum_falls_back_to_atan2():
    a, b, t = sp.symbols("a b t", real=True)
    c, s = sp.cos(a) * sp.cos(b) - t * sp.sin(a), sp.sin(a) * sp.cos(b) + t * sp.cos(a)
    assert angle_expression(c, s, (a, b)) == sp.atan2(s, c)
    # twice an angle is not a k in {-1, 0, 1} sum either
    c2, s2 = sp.expand(sp.expand_trig(sp.cos(2 * a))), sp.expand(sp.expand_trig(sp.sin(2 * a)))
    assert isinstance(angle_expression(c2, s2, (a, b)), sp.atan2)


def test_four_link_rotation_chain_derives_with_the_law_as_sums():
    d = cartan.derive(ROOT / "tests" / "slow_specs" / "rotation_chain.yaml", timeout=None)
    assert [sp.sstr(e) for e in d.frame.law] == ["a1_1 + a1_2", "a2_1 + a2_2", "a3_1 + a3_2",
                                                  "a4_1 + a4_2"]
    frame = cartan.load_frame(ROOT / "tests" / "slow_specs" / "rotation_chain.yaml", "numpy")
    rng = np.random.default_rng(0)
    heads = rng.uniform(-np.pi, np.pi, (200, 4))
    x = np.stack([f(heads[:, k]) for k in range(4) for f in (np.cos, np.sin)], -1)
    g = frame.gamma(x)
    # link k's absolute angle is heads[k]: the joint angles that undo it are the differences
    want = -np.diff(np.concatenate([np.zeros((200, 1)), heads], 1), axis=1)
    assert np.allclose(np.angle(np.exp(1j * (g - want))), 0, atol=1e-10)
    on = frame.phi(g, x)
    assert np.allclose(on, np.tile([1.0, 0.0], 4), atol=1e-10)
    g1, g2 = frame.sample_group(50, rng), frame.sample_group(50, rng)
    assert np.allclose(frame.phi(frame.compose(g1, g2), x[:50]), frame.phi(g1, frame.phi(g2, x[:50])),
                       atol=1e-10)


def test_is_zero_of_unexpanded_fractions():
    x, y, a = sp.symbols("x y a", real=True)
    ideal = Ideal([], (x, y, a))
    r = (x * y + 1) / (x ** 2 + y ** 2 + 1)
    moved = {x: a * x, y: y / a}
    assert ideal.is_zero(r.xreplace({x: y, y: x}) - r)  # symmetric in x, y
    assert not ideal.is_zero(r.xreplace(moved) - r)
    circle = Ideal([x ** 2 + y ** 2 - 1], (x, y))
    assert circle.is_zero((x * y + 1) / (x ** 2 + y ** 2 + 1) - (x * y + 1) / 2)
    assert not circle.is_zero((x * y + 1) / (x ** 2 + 1) - (x * y + 1) / 2)
    for a_, b_ in itertools.product([r, r.xreplace(moved)], repeat=2):
        assert ideal.is_zero(a_ - b_) == ideal.is_zero(sp.expand(a_ - b_))
