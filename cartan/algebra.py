"""Symbolic and numerical tools shared by the group model and the frame solver.

- :class:`Ideal`: normal forms modulo polynomial constraints (a Groebner basis).
- :func:`solve_system`: every solution branch of a polynomial system, in closed form, by a
  lex-order Groebner basis and back-substitution. Rotations enter as pairs (c, s) with
  c**2 + s**2 = 1, which keeps the solutions free of half-angle tangents.
- :class:`Sampler`: random points on a constraint set (Gauss-Newton projection), used for the
  numerical checks that back up inconclusive symbolic ones.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.polys.fields import FracField
from sympy.polys.polyerrors import BasePolynomialError
from sympy.polys.rings import sring


class NoSolution(Exception):
    """The system has no solution for generic values of the known symbols."""


def ops(expr) -> int:
    return sp.count_ops(expr, visual=False)


def numerator(expr):
    """The numerator of ``expr`` over a common denominator, expanded. A polynomial is its own
    numerator: ``together`` (slow on large sums: it factors out common terms) only runs where
    there are denominators."""
    return sp.expand(expr) if expr.is_polynomial() else sp.expand(sp.numer(sp.together(expr)))


def together(expr):
    """``expr`` as one fraction, sooner than ``sp.together`` on sums: the terms are added up per
    denominator (``as_numer_denom`` of each) and the few distinct denominators multiplied
    together, without ``together``'s search for common factors (an expanded rational frame has
    every term over the same determinant, or over 1). The same rational function, not reduced:
    for ``cancel``, which reduces it."""
    expr = sp.sympify(expr)
    if not expr.is_Add:
        return sp.together(expr)
    groups: dict = {}
    for term in expr.args:
        num, den = term.as_numer_denom()
        groups.setdefault(den, []).append(num)
    dens = list(groups)
    num = sp.Add(*(sp.Add(*groups[d]) * sp.Mul(*dens[:k], *dens[k + 1:]) for k, d in enumerate(dens)))
    return num / sp.Mul(*dens)


def cancel(expr):
    """``sp.cancel(expr)``, sooner on a rational function of symbols: :func:`together`, then the
    numerator and the denominator reduced by their gcd in a polynomial ring, which is the heart
    of ``sp.cancel``, without its ``factor_terms`` pass over the whole (large, expanded)
    expression first. The same reduced fraction, written the same way (``P/Q`` with ``P``, ``Q``
    as ``cancel`` writes them); anything else (not a sum, numbers, radicals, functions) goes to
    ``sp.cancel(sp.together(expr))``."""
    expr = sp.sympify(expr)
    if expr.is_Add and expr.free_symbols:
        num, den = sp.fraction(together(expr))
        if num.is_polynomial() and den.is_polynomial() and not (num.has(sp.Float) or den.has(sp.Float)):
            try:
                _, (p, q) = sring((num, den))
                p, q = p.cancel(q)
                return p.as_expr() / q.as_expr()
            except BasePolynomialError:
                pass
    return sp.cancel(sp.together(expr))


def substitute(expr, values: dict):
    """``sp.cancel(expr.xreplace(values))`` for a rational ``expr`` and rational ``values``,
    computed in the field of rational functions of the values' symbols: the numerator and the
    denominator of ``expr`` are evaluated there (each product reduced as it is formed), instead
    of expanding the nested fractions that the substitution writes (the inverse of the affine
    group, rational through det(A), at the affine frame: 1.4 s -> 0.3 s). The result is passed
    through ``cancel`` once more (cheap on one reduced fraction), so it is written as ``cancel``
    writes it. Falls back to ``cancel`` where something is not rational over the rationals."""
    expr = sp.sympify(expr)
    inner = sorted((s for s in expr.free_symbols if s in values), key=sp.default_sort_key)
    if not inner:
        return sp.cancel(expr)
    images = [sp.sympify(values[s]) for s in inner]
    outer = set().union(*(v.free_symbols for v in images)) | (expr.free_symbols - set(inner))
    try:
        if not outer or expr.has(sp.Float) or any(v.has(sp.Float) for v in images):
            raise sp.PolynomialError("not a rational function over the rationals")  # QQ would round a float
        field = FracField(sorted(outer, key=sp.default_sort_key), sp.QQ)
        points = [field.from_expr(v) for v in images]

        def at(poly_expr):
            total = field.zero
            for monom, coeff in sp.Poly(poly_expr, *inner).terms():
                term = field.from_expr(coeff)
                for point, k in zip(points, monom):
                    if k:
                        term *= point ** k
                total += term
            return total

        num, den = sp.fraction(sp.cancel(expr))
        value = at(num) / at(den)
    except (BasePolynomialError, ValueError, ZeroDivisionError):
        return sp.cancel(expr.xreplace(values))
    return sp.cancel(value.as_expr())


def poly_coeffs(expr, variables) -> list:
    """The nonzero coefficients of the expanded ``expr`` as a polynomial in ``variables``, in
    the order of ``sp.Poly(expr, *variables).coeffs()`` (monomials in decreasing lex order).

    Reads the terms of the sum directly: ``sp.Poly`` first builds a polynomial ring over every
    other symbol, which on the composition of four coupled rotations (32 coordinate symbols)
    took seconds per equation. ``sp.PolynomialError`` where a term is not polynomial in them.
    """
    variables = tuple(variables)
    index = {v: k for k, v in enumerate(variables)}
    wanted = set(variables)
    groups: dict[tuple, list] = {}
    for term in sp.Add.make_args(sp.expand(expr)):
        if term == 0:
            continue
        exps = [0] * len(variables)
        rest = []
        for factor in sp.Mul.make_args(term):
            base, exp = factor.as_base_exp()
            if base in index and exp.is_Integer and exp >= 0:
                exps[index[base]] += int(exp)
            elif factor.free_symbols & wanted:
                raise sp.PolynomialError(f"{factor} is not polynomial in {variables}")
            else:
                rest.append(factor)
        groups.setdefault(tuple(exps), []).append(sp.Mul(*rest))
    coeffs = ((mono, sp.Add(*parts)) for mono, parts in groups.items())
    return [c for mono, c in sorted(coeffs, key=lambda mc: mc[0], reverse=True) if c != 0]


class Ideal:
    """The ideal of polynomial constraints on some symbols; reduces expressions modulo it."""

    def __init__(self, constraints, gens):
        self.gens = tuple(gens)
        self.constraints = tuple(sp.expand(sp.numer(sp.together(c))) for c in constraints)
        self.basis = (sp.groebner(self.constraints, *self.gens, order="grevlex")
                      if self.constraints else None)
        self._bases = {}

    def _basis_for(self, extras):
        # Other symbols go last in grevlex: the basis stays a Groebner basis with them added.
        if not extras:
            return self.basis
        key = tuple(extras)
        if key not in self._bases:
            self._bases[key] = sp.groebner(self.constraints, *(self.gens + key), order="grevlex")
        return self._bases[key]

    def reduce_poly(self, p):
        p = sp.expand(p)
        if self.basis is None or p == 0:
            return p
        extras = tuple(sorted(p.free_symbols - set(self.gens), key=lambda s: s.name))
        try:
            return sp.expand(self._basis_for(extras).reduce(p)[1])
        except (sp.PolynomialError, sp.GeneratorsNeeded, sp.CoercionFailed):
            return p

    def simplify(self, expr):
        """A simple representative of ``expr`` modulo the constraints (never a more complex one)."""
        expr = sp.sympify(expr)
        if expr.is_number:
            return sp.nsimplify(expr) if expr.is_Float else expr
        num, den = sp.fraction(cancel(expr))
        num_r, den_r = self.reduce_poly(num), self.reduce_poly(den)
        if den_r == 0:
            den_r = den
        candidates = [sp.expand(expr), sp.cancel(num_r / den_r), sp.factor_terms(sp.expand(num_r)) / sp.factor_terms(den_r)]
        if not expr.is_polynomial(*self.gens):
            candidates.append(expr)
        return min(candidates, key=lambda e: (ops(e), sp.default_sort_key(e)))

    def is_zero(self, expr) -> bool:
        """True when ``expr`` is provably 0 on the constraint set (numerator reduces to 0)."""
        return self.remainder(expr) == 0

    def remainder(self, expr):
        """The normal form of ``expr``'s numerator modulo the constraints: 0 when ``expr`` is
        provably 0 on the constraint set, a nonzero polynomial when it provably is not (the
        numerator is a polynomial outside the ideal: a counterexample exists), None when
        undecided (not a polynomial numerator, or the reduction failed) and ``simplify`` did
        not make it 0.

        The fractions are brought together before anything is expanded: expanding first
        spreads a numerator over its denominator term by term, and bringing those terms back
        together was most of the invariance check of the affine group on four points."""
        num = sp.expand(sp.numer(sp.together(expr)))
        if num == 0:
            return sp.Integer(0)
        if not num.is_polynomial(*self.gens):
            return sp.Integer(0) if sp.simplify(expr) == 0 else None
        if self.basis is None:
            return num
        extras = tuple(sorted(num.free_symbols - set(self.gens), key=lambda s: s.name))
        try:
            return sp.expand(self._basis_for(extras).reduce(num)[1])
        except (sp.PolynomialError, sp.GeneratorsNeeded, sp.CoercionFailed):
            return None


# --------------------------------------------------------------------------- sampling

class Sampler:
    """Random points on {constraints = 0}: Gaussian draws projected by Gauss-Newton steps."""

    def __init__(self, symbols, constraints, scale: float = 1.0):
        self.symbols = tuple(symbols)
        self.scale = scale
        cons = [c for c in constraints if c.free_symbols & set(self.symbols)]
        self.residual = sp.lambdify(self.symbols, cons, "numpy", dummify=True) if cons else None
        jac = [[sp.diff(c, s) for s in self.symbols] for c in cons]
        self.jacobian = sp.lambdify(self.symbols, jac, "numpy", dummify=True) if cons else None
        self.n_cons = len(cons)

    def __call__(self, rng: np.random.Generator, n: int) -> np.ndarray:
        x = rng.normal(scale=self.scale, size=(n, len(self.symbols)))
        if self.residual is None:
            return x
        with np.errstate(all="ignore"):
            for _ in range(60):
                g = self._stack(self.residual(*x.T), n).T  # (n, k)
                J = np.moveaxis(self._stack_jac(self.jacobian(*x.T), n), -1, 0)  # (n, k, d)
                JJt = J @ np.swapaxes(J, 1, 2)
                try:
                    step = np.swapaxes(J, 1, 2) @ np.linalg.solve(JJt + 1e-300 * np.eye(self.n_cons), g[..., None])
                except np.linalg.LinAlgError:  # dependent constraints (det M = 1 besides M^T M = I)
                    step = np.swapaxes(J, 1, 2) @ (np.linalg.pinv(JJt) @ g[..., None])
                x = x - step[..., 0]
            g = self._stack(self.residual(*x.T), n).T
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.abs(g) < 1e-11, axis=1)
        return x[ok]

    @staticmethod
    def _stack(values, n):
        return np.stack([np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in values])

    def _stack_jac(self, rows, n):
        return np.stack([self._stack(r, n) for r in rows])  # (k, d, n)


def evaluate(exprs, symbols, points: np.ndarray) -> np.ndarray:
    """Evaluate expressions at points (N, len(symbols)) -> (N, len(exprs)); NaN where undefined."""
    if not exprs:
        return np.zeros((len(points), 0))
    # dummify: arguments are bound by identity, never by name (a state named like a numpy name,
    # or two symbols sharing a name, cannot change a number).
    # Piecewise expressions (the quaternion of a rotation matrix) repeat large subexpressions
    # in every branch: evaluated through common subexpressions, as the generated code does.
    cse = any(isinstance(e, sp.Basic) and e.has(sp.Piecewise) for e in exprs)
    fn = sp.lambdify(tuple(symbols), list(exprs), "numpy", dummify=True, cse=cse)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        out = fn(*points.T)
    return np.stack([np.broadcast_to(np.asarray(v, dtype=complex), (len(points),)) for v in out], axis=1)


def real_values(values: np.ndarray) -> np.ndarray:
    """Complex evaluations -> real, NaN where the imaginary part is not negligible."""
    scale = 1.0 + np.abs(values)
    bad = np.abs(values.imag) > 1e-9 * scale
    out = values.real.copy()
    out[bad] = np.nan
    return out


# --------------------------------------------------------------------------- solving

@dataclass(frozen=True)
class Unknown:
    """One unknown of a system: a scalar, or a rotation pair (c, s) with c**2 + s**2 = 1."""

    symbols: tuple  # (u,) or (c, s)
    name: str = ""  # the group parameter it stands for, for messages

    @property
    def label(self) -> str:
        return self.name or ", ".join(map(str, self.symbols))

    @property
    def is_pair(self) -> bool:
        return len(self.symbols) == 2


def solve_system(equations, unknowns, knowns, known_constraints, sampler, rng, max_branches=8):
    """Return every solution branch of ``equations = 0`` as a list of {symbol: expression}.

    ``unknowns`` is a list of :class:`Unknown`; pairs get their circle equation added.
    ``knowns`` are the other symbols (the data), constrained by ``known_constraints``;
    ``sampler(rng, n)`` draws points of the known symbols on that constraint set, for the
    numerical checks of candidate branches. Raises :class:`NoSolution` when there is none for
    generic knowns (the message names the condition that would be needed).
    """
    flat = [s for u in unknowns for s in u.symbols]
    circles = [u.symbols[0] ** 2 + u.symbols[1] ** 2 - 1 for u in unknowns if u.is_pair]
    polys = [numerator(e) for e in equations]
    polys = [p for p in polys if p != 0]
    known_ideal = Ideal(known_constraints, knowns)
    linear = _solve_linear(polys, unknowns, known_ideal)
    if linear is not None:
        return [linear]
    gens = tuple(flat) + tuple(knowns)
    basis = list(sp.groebner(polys + circles + list(known_ideal.constraints), *gens, order="lex").exprs)
    if basis == [1]:
        raise NoSolution("the equations are inconsistent (their Groebner basis is {1})")
    for b in basis:
        if not (b.free_symbols & set(flat)) and not known_ideal.is_zero(b):
            raise NoSolution(f"a solution exists only where {sp.sstr(b)} = 0, not for generic states")

    points = sampler(rng, 64)
    branches = [{}]
    # Back-substitute: the last unknown in lex order is determined first.
    for k in range(len(unknowns) - 1, -1, -1):
        unknown = unknowns[k]
        later_unsolved = set(s for u in unknowns[:k] for s in u.symbols)
        relevant = [b for b in basis if (b.free_symbols & set(unknown.symbols)) and not (b.free_symbols & later_unsolved)]
        undetermined = [s for s in unknown.symbols if not any(b.has(s) for b in relevant)]
        if undetermined and not (unknown.is_pair and len(undetermined) < 2):
            raise NoSolution(f"{unknown.label} is not determined by the equations (infinitely many "
                             f"solutions: normalize components that this parameter moves)")
        new = []
        for sol in branches:
            elems = [known_ideal.simplify(sp.expand(b.xreplace(sol))) for b in relevant]
            elems = [e for e in elems if e != 0]
            for cand in _solve_unknown(unknown, elems):
                full = {**sol, **{s: known_ideal.simplify(v) for s, v in cand.items()}}
                if _satisfies(elems + (circles_of(unknown)), full, knowns, points, known_ideal):
                    new.append(full)
        branches = _dedupe(new, knowns, points)
        if not branches:
            raise NoSolution(f"no closed-form solution found for {unknown.label}")
        if len(branches) > max_branches:
            raise NoSolution(f"too many solution branches ({len(branches)})")
    return branches


def _solve_linear(polys, unknowns, known_ideal: Ideal):
    """The unique solution of equations linear in scalar unknowns (an affine action's law,
    inverse and frame: products and inverses of its matrices), by exact elimination over the
    field of rational functions of the knowns, far faster than a lex Groebner basis. None when
    the shortcut does not apply (a rotation pair, a nonlinear equation) or the solution is not
    unique for generic knowns: the Groebner path then finds the branches or says why not."""
    if any(u.is_pair for u in unknowns) or not polys:
        return None
    flat = [u.symbols[0] for u in unknowns]
    if any(sp.Poly(p, *flat).total_degree() > 1 for p in polys):
        return None
    solutions = sp.linsolve(polys, flat)
    if not isinstance(solutions, sp.FiniteSet) or len(solutions) != 1:
        return None
    (values,) = solutions
    if any(v.free_symbols & set(flat) for v in values):
        return None  # not unique: some unknowns are free
    return {u: known_ideal.simplify(v) for u, v in zip(flat, values)}


def circles_of(unknown: Unknown):
    return [unknown.symbols[0] ** 2 + unknown.symbols[1] ** 2 - 1] if unknown.is_pair else []


def _solve_unknown(unknown: Unknown, elems):
    """Candidate values of one unknown from basis elements already free of later unknowns."""
    if not unknown.is_pair:
        (u,) = unknown.symbols
        return [{u: v} for v in _roots(u, elems)]
    c, s = unknown.symbols
    # Both coordinates determined linearly on their own (the car: c - h_y, s + h_z).
    lin_c = [e for e in elems if sp.degree(e, c) == 1 and not e.has(s)]
    lin_s = [e for e in elems if sp.degree(e, s) == 1 and not e.has(c)]
    if lin_c and lin_s:
        return [{c: _linear_root(c, min(lin_c, key=ops)), s: _linear_root(s, min(lin_s, key=ops))}]
    # s alone, then c linear given s.
    out = []
    if lin_c:
        e = min(lin_c, key=ops)
        cv = _linear_root(c, e)
        for sv in _roots(s, [sp.expand(x.xreplace({c: cv})) for x in elems if x.has(s)] + [sp.expand(cv**2 + s**2 - 1)]):
            out.append({c: cv, s: sv})
        return out
    # A homogeneous linear relation a*c + b*s = 0 with the circle: (c, s) = +-(b, -a)/|(a, b)|.
    for e in sorted(elems, key=ops):
        poly = sp.Poly(e, c, s)
        if poly.total_degree() == 1 and poly.coeff_monomial(1) == 0:
            a, b = poly.coeff_monomial(c), poly.coeff_monomial(s)
            r = sp.sqrt(sp.expand(a**2 + b**2))
            return [{c: b / r, s: -a / r}, {c: -b / r, s: a / r}]
    sols = sp.solve(list(elems) + [c**2 + s**2 - 1], [c, s], dict=True)
    return [sol for sol in sols if c in sol and s in sol]


def _linear_root(u, e):
    a, b = sp.Poly(e, u).all_coeffs()
    return sp.cancel(-b / a)


def _roots(u, elems):
    elems = [e for e in elems if e.has(u)]
    if not elems:
        return []
    best = min(elems, key=lambda e: (sp.degree(e, u), ops(e)))
    if sp.degree(best, u) == 1:
        return [_linear_root(u, best)]
    return list(sp.solve(best, u))


def _satisfies(elems, sol, knowns, points, ideal: Ideal) -> bool:
    residuals = [sp.expand(e.xreplace(sol)) for e in elems]
    pending = [r for r in residuals if not ideal.is_zero(r)]
    if not pending:
        return True
    vals = evaluate(pending, knowns, points)
    finite = np.isfinite(vals).all(axis=1)
    if finite.sum() < len(points) // 2:
        return False
    return bool(np.all(np.abs(vals[finite]) < 1e-8 * (1 + np.abs(points[finite]).max())))


def _dedupe(branches, knowns, points):
    out, seen = [], []
    for b in branches:
        keys = sorted(b, key=sp.default_sort_key)
        vals = real_values(evaluate([b[k] for k in keys], knowns, points[:16]))
        if any(v.shape == vals.shape and np.allclose(np.nan_to_num(v), np.nan_to_num(vals), atol=1e-10) for v in seen):
            continue
        seen.append(vals)
        out.append(b)
    return out


# --------------------------------------------------------------------------- angles

def angle_expression(c, s, angle_syms=(), simplify=lambda e: e):
    """The angle whose (cos, sin) is (c, s): a recognised sum of angles, or atan2(s, c).

    ``angle_syms`` are angle symbols the expressions are written in (as cos/sin of them); a
    combination k1*a1 + k2*a2 + ... with k in {-1, 0, 1} is tried first, so that the law of
    SO(2) reads theta_1 + theta_2 rather than an atan2 of products.
    """
    for ks in _angle_sum_candidates(c, s, angle_syms):
        L = sum(k * a for k, a in zip(ks, angle_syms))
        if (sp.expand(sp.expand_trig(c - sp.cos(L))) == 0 and sp.expand(sp.expand_trig(s - sp.sin(L))) == 0):
            return L
    if c == 1 and s == 0:
        return sp.Integer(0)
    cn, cd = sp.fraction(sp.cancel(c))
    sn, sd = sp.fraction(sp.cancel(s))
    if cd == sd and _positive(cd):
        return sp.atan2(simplify(sn), simplify(cn))
    return sp.atan2(s, c)


def _angle_sum_candidates(c, s, angle_syms, points: int = 3):
    """The k in {-1, 0, 1}^n (not all 0, in itertools.product order) for which (c, s) equals
    (cos, sin) of k . angle_syms at a few random points: the only ones worth the symbolic check
    (3^n - 1 of them: a chain of four rotations has 8 angle symbols in its law, 6560 sums, and
    expanding each symbolically took about a minute)."""
    combos = [ks for ks in itertools.product((0, 1, -1), repeat=len(angle_syms)) if any(ks)]
    if not combos:
        return []
    syms = sorted((c.free_symbols | s.free_symbols) - set(angle_syms), key=sp.default_sort_key)
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, (points, len(angle_syms)))
    others = rng.uniform(-2.0, 2.0, (points, len(syms)))
    try:
        f = sp.lambdify(list(angle_syms) + syms, [c, s], modules="numpy")
        with np.errstate(all="ignore"):
            cv, sv = (np.broadcast_to(np.asarray(v, dtype=np.float64), (points,))
                      for v in f(*angles.T, *others.T))
    except (TypeError, ValueError, ZeroDivisionError, NameError, AttributeError):
        return combos  # not numerically evaluable: leave every sum to the symbolic check
    if not (np.all(np.isfinite(cv)) and np.all(np.isfinite(sv))):
        return combos
    sums = np.asarray(combos, dtype=np.float64) @ angles.T  # (combos, points)
    close = (np.abs(np.cos(sums) - cv) < 1e-9) & (np.abs(np.sin(sums) - sv) < 1e-9)
    return [ks for ks, ok in zip(combos, close.all(axis=1)) if ok]


def _positive(expr) -> bool:
    if expr.is_positive:
        return True
    # sqrt of a sum of squares, or a positive constant times one.
    coeff, rest = expr.as_coeff_Mul()
    return bool(coeff > 0 and isinstance(rest, sp.Pow) and rest.exp == sp.Rational(1, 2))
