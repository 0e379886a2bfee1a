"""cartan.algebra's faster rational-function helpers against sympy's own (the truth they replace).

``together``, ``cancel`` and ``substitute`` exist for speed (the affine group on three points:
benchmarks/results/derive_times.md); what they must give is exactly what ``sp.together``,
``sp.cancel(sp.together(.))`` and ``sp.cancel(expr.xreplace(values))`` give, written the same
way (the generated modules are compared byte for byte), also where they fall back.
"""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from cartan.algebra import cancel, substitute, together

x, y, z, w = sp.symbols("x y z w", real=True)
b11, b12, b21, b22, t1, t2 = sp.symbols("b11 b12 b21 b22 t1 t2", real=True)
X = sp.symbols("x1:4 y1:4", real=True)  # x1, x2, x3, y1, y2, y3


def random_rational(rng, symbols, terms=6, dens=2, degree=2):
    """A sum of monomial terms over a few shared polynomial denominators, expanded (the shape
    of an expanded rational frame), plus a polynomial part."""
    def poly(k):
        return sp.Add(*(int(rng.integers(-3, 4)) * sp.Mul(*(s ** int(rng.integers(0, degree + 1)) for s in symbols))
                        for _ in range(k)))
    denominators = [poly(3) + 1 for _ in range(dens)]
    return sp.expand(sp.Add(*(poly(terms) / d for d in denominators)) + poly(2))


def same(a, b):
    return sp.srepr(a) == sp.srepr(b)


def numerically_equal(a, b, symbols, rng):
    pts = rng.normal(size=(20, len(symbols)))
    fa, fb = (sp.lambdify(symbols, e, "numpy") for e in (a, b))
    return np.allclose(fa(*pts.T), fb(*pts.T), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_cancel_is_sympys_cancel(seed):
    rng = np.random.default_rng(seed)
    syms = (x, y, z, w)[: 2 + seed % 3]
    e = random_rational(rng, syms, dens=1 + seed % 3)
    assert e.is_Add
    assert same(cancel(e), sp.cancel(sp.together(e)))
    t = together(e)
    assert numerically_equal(t, e, syms, rng)
    assert len(sp.Add.make_args(sp.fraction(t)[0])) >= 1


def test_cancel_on_a_shared_denominator_reduces_it():
    """An affine frame's kind of sum: every term over det, which divides the numerator."""
    det = X[0] * X[4] - X[0] * X[5] - X[1] * X[3] + X[1] * X[5] + X[2] * X[3] - X[2] * X[4]
    e = sp.expand((X[0] - X[2]) * det / det) + sp.Add(*(X[k] / det for k in range(3)))
    e = sp.expand(sp.expand(e) + (X[1] * det) / det)
    assert same(cancel(e), sp.cancel(sp.together(e)))
    assert sp.fraction(cancel(e))[1] == det or sp.fraction(cancel(e))[1] == -det


@pytest.mark.parametrize("e", [x, x * y / (x + 1), sp.Integer(3), x / 2 + y / 2, x + sp.sqrt(2) * y / (x + 1),
                               sp.cos(x) / y + 1 / y, sp.Float(0.5) * x / y + 1, sp.sqrt(x) / y + x])
def test_cancel_falls_back_to_sympy_exactly(e):
    assert same(cancel(e), sp.cancel(sp.together(e)))


def affine_inverse():
    """(A^-1 - I, -A^-1 t) for A = I + B: rational in B through det(A) (hand-derived)."""
    det = (1 + b11) * (1 + b22) - b12 * b21
    inv = sp.Matrix([[1 + b22, -b12], [-b21, 1 + b11]]) / det
    shift = -inv * sp.Matrix([t1, t2])
    return [sp.cancel(e) for e in (inv[0, 0] - 1, inv[0, 1], inv[1, 0], inv[1, 1] - 1, shift[0], shift[1])]


def test_substitute_is_cancel_of_the_substitution():
    """The inverse of the affine group at the affine frame of three points (rational in the
    points through their determinant): gamma^-1 is polynomial (the points themselves)."""
    x1, x2, x3, y1, y2, y3 = X
    det = x1 * y2 - x1 * y3 - x2 * y1 + x2 * y3 + x3 * y1 - x3 * y2
    # gamma: the element moving (x1, y1), (x2, y2), (x3, y3) to (0, 0), (1, 0), (0, 1)
    M = sp.Matrix([[x2 - x1, x3 - x1], [y2 - y1, y3 - y1]])
    A = M.inv()
    t = -A * sp.Matrix([x1, y1])
    gamma = {b11: sp.cancel(A[0, 0] - 1), b12: sp.cancel(A[0, 1]), b21: sp.cancel(A[1, 0]),
             b22: sp.cancel(A[1, 1] - 1), t1: sp.cancel(t[0]), t2: sp.cancel(t[1])}
    assert sp.fraction(gamma[b11])[1] in (det, -det)
    inverse = affine_inverse()
    out = [substitute(e, gamma) for e in inverse]
    assert out == [x2 - x1 - 1, x3 - x1, y2 - y1, y3 - y1 - 1, x1, y1]  # gamma^-1 = (M - I, p1)
    for k in (0, 4):  # written as sympy's cancel writes it (the slow way: two of the six)
        assert same(out[k], sp.cancel(inverse[k].xreplace(gamma)))


@pytest.mark.parametrize("seed", range(4))
def test_substitute_random(seed):
    """A bilinear fraction in (b11, b12) at fractions linear in (x, y), random integers."""
    rng = np.random.default_rng(100 + seed)

    def ints(k):
        return [int(v) for v in rng.integers(-3, 4, k)]

    a = ints(8)
    e = (a[0] * b11 * b12 + a[1] * b11 + a[2] * b12 + 1) / (a[3] * b11 + a[4] * b12 + a[5] * b11 * b12 + 2) + a[6] * b12
    values = {}
    for b in (b11, b12):
        c = ints(5)
        values[b] = (c[0] * x + c[1] * y + 1) / (c[2] * x + c[3] * y + c[4] + 5)
    got = substitute(e, values)
    assert same(got, sp.cancel(e.xreplace(values)))
    assert numerically_equal(got, e.xreplace(values), (x, y), rng)


@pytest.mark.parametrize("values", [{x: sp.cos(y)}, {x: sp.Float(0.5) * y}, {x: sp.Integer(2)}, {z: y}])
def test_substitute_falls_back_to_sympy_exactly(values):
    e = x * y / (x + y + 1) + x
    assert same(substitute(e, values), sp.cancel(e.xreplace(values)))
