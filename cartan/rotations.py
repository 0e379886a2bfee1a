"""Layer 3 helper: SO(3) frames of vectors moved by a rotation matrix (the Gram-Schmidt frame).

A unit quaternion q acts on a vector by its rotation matrix R(q), whose entries are quadratic
in q. Cross-section equations such as (R u)_y = (R u)_z = (R v)_z = 0 are then quadratic in q
with the two solutions +-q (one rotation), a system whose Groebner basis sympy does not reach
within minutes. They are *linear* in the nine entries of R, though, and each says that one row
of R is orthogonal to one vector of the state. This module solves them in that form:

1. every degree-2 monomial q_a q_b is a linear function of R's entries (with |q| = 1), so an
   action even in q of degree <= 2 is rewritten linearly in R (:func:`matrix_form`);
2. a row orthogonal to two vectors w1, w2 is +-(w1 x w2)/|w1 x w2|; a row orthogonal to a third
   vector w3 and to that row is +-(n x w3)/|n x w3| with n = w1 x w2; the third row completes a
   right-handed frame (:func:`gram_schmidt_rows`), four sign branches that the cross-section's
   where-conditions choose between;
3. the quaternion of the chosen R is read off by Shepperd's method (:func:`quaternion_of_matrix`):
   the column of 4 q q^T with the largest diagonal entry, normalized, with the sign making
   q_w >= 0. It is single-valued, never undefined, and continuous except at the rotations by pi
   (q_w = 0), where q and -q, both with q_w = 0, meet: no choice of sign is continuous there.

Square roots are held as symbols S with S**2 = f (f a polynomial factor of a row's squared
norm) while expressions are combined, so that :func:`simplify_radicals` can cancel them
exactly: rho of two vectors comes out as |u|, u.v/|u|, |u x v|/|u|.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from .spec import rotation_matrix

AXES = "xyz"


# --------------------------------------------------------------------------- matrix form

def _monomials(q):
    return [q[a] * q[b] for a in range(4) for b in range(a, 4)]


def monomials_in_matrix(q, entries: sp.Matrix) -> dict:
    """Each degree-2 monomial q_a q_b as a linear function of R's entries (and 1 = |q|^2).

    The nine entries of R(q), homogenized with 1 = |q|^2, and |q|^2 itself are ten independent
    quadratic forms in q: the linear system they make is solved once for the ten monomials.
    """
    mons = _monomials(q)
    norm2 = sum(c**2 for c in q)
    forms = [_homogeneous(e, q, norm2) for e in rotation_matrix(q)] + [norm2]
    rows = [[sp.Poly(f, *q).coeff_monomial(m) for m in mons] for f in forms]
    values = sp.Matrix(list(entries) + [1])
    return dict(zip(mons, sp.Matrix(rows).solve(values)))


def _homogeneous(expr, q, norm2):
    """``expr`` (of degree 0 or 2 in q) with its q-free terms multiplied by |q|^2 = 1."""
    poly = sp.Poly(sp.expand(expr), *q)
    out = 0
    for powers, coeff in poly.terms():
        term = coeff * sp.prod([c**k for c, k in zip(q, powers)])
        out += term * norm2 if sum(powers) == 0 else term
    return sp.expand(out)


def matrix_form(expr, q, table: dict):
    """``expr`` rewritten linearly in R's entries, or None where it is not even in q of degree
    0 or 2 (then it does not depend on q through R(q) alone, e.g. a quaternion state q * p)."""
    expr = sp.expand(expr)
    if not expr.has(*q):
        return expr
    if not expr.is_polynomial(*q):
        return None
    poly = sp.Poly(expr, *q)
    if any(sum(m) not in (0, 2) for m in poly.monoms()):
        return None
    homogeneous = sp.Poly(_homogeneous(expr, q, sum(c**2 for c in q)), *q)
    return sp.expand(sum(coeff * table[sp.prod([c**k for c, k in zip(q, powers)])]
                         for powers, coeff in homogeneous.terms()))


# --------------------------------------------------------------------------- radicals

class Radicals:
    """Square roots of polynomials held as positive symbols S with S**2 = radicand (``roots``:
    S -> radicand, a polynomial in the state, >= 0 where it is used)."""

    def __init__(self, reduce=lambda p: p):
        """``reduce`` maps a polynomial to its normal form modulo the state's constraints (the
        formulas are simplified on the constraint set, as everywhere in cartan)."""
        self.roots = {}
        self.reduce = reduce

    def sqrt(self, expr, symbols, points: np.ndarray):
        """sqrt(expr) for a polynomial expr >= 0: each factor f**e that is >= 0 at every sampled
        point gives f**(e // 2) and, for odd e, a root of its own; the other factors share one."""
        expr = self.reduce(sp.expand(expr))
        if expr.is_number:
            return sp.sqrt(expr)
        coeff, factors = sp.factor_list(expr, *symbols)
        out, rest = sp.Integer(1), coeff
        for f, e in factors:
            if _nonnegative(f, symbols, points):
                out *= f ** (e // 2) * (self._root(f) if e % 2 else 1)
            else:
                rest *= f**e
        return out * (sp.sqrt(rest) if rest.is_number and rest > 0 else self._root(rest))

    def _root(self, radicand):
        radicand = sp.expand(radicand)
        for s, f in self.roots.items():
            if sp.expand(f - radicand) == 0:
                return s
        s = sp.Dummy(f"S{len(self.roots)}", positive=True)
        self.roots[s] = radicand
        return s

    def simplify(self, expr):
        """``expr`` (rational in the state and the root symbols, with denominators that are
        products of roots and radicands, as everything built from the frame's rows is) in a
        canonical form: a sum over products of distinct roots, each coefficient a polynomial over
        a product of radicands, cancelled by exact division, and a root whose radicand divides its
        coefficient's denominator written as a division (u.v/|u|, not u.v |u|/|u|^2). Expressions
        of another shape are left to sympy's cancel."""
        roots = list(self.roots)
        num, den = (self._reduce(e) for e in sp.fraction(sp.together(sp.expand(expr))))
        if not roots:
            return sp.cancel(self.reduce(num) / self.reduce(den))
        den_terms = sp.Poly(den, *roots).terms()
        if len(den_terms) != 1:
            return sp.cancel(expr)
        (powers, rest), = den_terms  # den = rest * prod S**k, k in {0, 1}: rationalize it
        num = self._reduce(num * sp.prod([s**k for s, k in zip(roots, powers)]))
        exponents = {s: k for s, k in zip(roots, powers)}
        gens = sorted((num.free_symbols | rest.free_symbols) - set(roots), key=str)
        polys = {s: sp.Poly(self.roots[s], *gens) for s in roots} if gens else {}
        if gens:
            rest_poly = sp.Poly(rest, *gens)
            for s in roots:  # radicands in the rest of the denominator (from S**2 = f)
                while not rest_poly.is_ground:
                    quotient, remainder = sp.div(rest_poly, polys[s])
                    if not remainder.is_zero:
                        break
                    rest_poly, exponents[s] = quotient, exponents[s] + 1
            rest = rest_poly.as_expr()
        out = 0
        for key, coeff in sp.Poly(num, *roots).terms():
            e = dict(exponents)
            c = sp.Poly(coeff, *gens) if gens else coeff
            for s in roots:
                while gens and e[s] and not c.is_zero:
                    quotient, remainder = sp.div(c, polys[s])
                    if not remainder.is_zero:
                        break
                    c, e[s] = quotient, e[s] - 1
            factor = sp.Integer(1)
            for s, k in zip(roots, key):
                if k and e[s]:
                    e[s], factor = e[s] - 1, factor / s  # S / f = 1 / S
                elif k:
                    factor *= s
            c = self.reduce(c.as_expr()) if gens else c
            out += c * factor / (rest * sp.prod([self.roots[s] ** e[s] for s in roots]))
        return out

    def _reduce(self, expr):
        """S**k -> radicand**(k // 2) * S**(k % 2)."""
        if not self.roots:
            return sp.expand(expr)
        expr = sp.expand(expr)
        rep = {}
        for p in expr.atoms(sp.Pow):
            if p.base in self.roots and p.exp.is_Integer and p.exp > 1:
                rep[p] = self.roots[p.base] ** (p.exp // 2) * p.base ** (p.exp % 2)
        return sp.expand(expr.xreplace(rep))

    def positive_part(self, expr):
        """A simpler expression with the sign of ``expr`` (a product): root factors, positive
        where they are defined, and positive numbers dropped; None if nothing is left (then
        expr > 0 wherever it is defined)."""
        expr = self.simplify(expr)
        factors = expr.args if isinstance(expr, sp.Mul) else (expr,)
        kept = [f for f in factors if not (f.is_number and f > 0)
                and not (isinstance(f, sp.Pow) and f.base in self.roots) and f not in self.roots]
        if not kept:
            return None
        return self.expand_roots(sp.Mul(*kept))

    def expand_roots(self, expr):
        """The root symbols replaced by sqrt(radicand)."""
        return expr.xreplace({s: sp.sqrt(f) for s, f in self.roots.items()})


def _nonnegative(f, symbols, points) -> bool:
    fn = sp.lambdify(tuple(symbols), f, "numpy", dummify=True)
    with np.errstate(all="ignore"):
        v = np.broadcast_to(np.asarray(fn(*points.T), dtype=float), (len(points),))
    return bool(np.all(v >= -1e-12 * (1 + np.abs(v).max())))


# --------------------------------------------------------------------------- the frame

class NotGramSchmidt(Exception):
    """The equations are not of the shape solved here; the message says what is expected."""


def gram_schmidt_rows(equations, entries: sp.Matrix, symbols, points, radicals: Radicals):
    """The four sign branches of R's rows (each a 3x3 Matrix in state and root symbols) for
    ``equations`` linear in R's ``entries`` that say: row a is orthogonal to w1 and w2, row b to
    w3 (any a != b; the third row is then the cross product that makes det R = +1).

    Raises NotGramSchmidt when the equations are not of that shape.
    """
    by_row: dict[int, list] = {}
    for k, e in enumerate(equations):
        constant = sp.expand(e.xreplace({r: 0 for r in entries}))
        if constant != 0:
            raise NotGramSchmidt(f"equation {k} has a term free of the rotation ({sp.sstr(constant)}); expected "
                                 f"vector components normalized to 0")
        rows = {i for i in range(3) for j in range(3) if e.has(entries[i, j])}
        if len(rows) != 1:
            raise NotGramSchmidt(f"equation {k} mixes {len(rows)} rows of the rotation; expected each to be one "
                                 f"component of a rotated vector normalized to 0")
        i, = rows
        w = [sp.expand(e.coeff(entries[i, j])) for j in range(3)]
        if any(not c.is_polynomial(*symbols) for c in w):
            raise NotGramSchmidt(f"equation {k} is not linear in a vector of the state")
        by_row.setdefault(i, []).append(w)
    counts = sorted((len(v), i) for i, v in by_row.items())
    if [n for n, _ in counts] != [1, 2]:
        raise NotGramSchmidt("expected three equations: two components of one rotated vector and one of another "
                             "(e.g. u_y = u_z = 0 and v_z = 0); found " +
                             ", ".join(f"{n} on row {AXES[i]}" for n, i in counts))
    (_, b), (_, a) = counts
    w1, w2 = (sp.Matrix(w) for w in by_row[a])
    w3 = sp.Matrix(by_row[b][0])
    n = sp.expand(w1.cross(w2))
    if all(c == 0 for c in n):
        raise NotGramSchmidt(f"the two vectors that row {AXES[a]} must be orthogonal to are parallel")
    m = sp.expand(n.cross(w3))
    if all(c == 0 for c in m):
        raise NotGramSchmidt(f"the vector that row {AXES[b]} must be orthogonal to lies along row {AXES[a]}")
    ra = n / radicals.sqrt(n.dot(n), symbols, points)
    rb = m / radicals.sqrt(m.dot(m), symbols, points)
    c = 3 - a - b
    singular = _undefined_where(n, m, (w1, w2, w3), radicals)
    rows = {a: ra, b: rb}
    rows[c] = rows[(c + 1) % 3].cross(rows[(c + 2) % 3])  # r_x = r_y x r_z and cyclically
    rows = {i: [radicals.simplify(e) for e in rows[i]] for i in rows}
    branches = []
    for sa in (1, -1):
        for sb in (1, -1):
            sign = {a: sa, b: sb, c: sa * sb}
            branches.append(sp.Matrix([[sign[i] * rows[i][j] for j in range(3)] for i in range(3)]))
    return branches, singular


def _undefined_where(n, m, vectors, radicals: Radicals) -> list[tuple]:
    """Where the rows are undefined, as tuples of expressions vanishing together: n = 0 (w1, w2
    parallel) and m = 0, written as w3 = 0 when |m| = |n| |w3| and left out when implied by
    n = 0 (w3 is w1 or w2) or when the constraints fix the norm (|m1 x m2| = 1 on rotation
    matrices)."""
    w1, w2, w3 = vectors
    fixed = lambda v: radicals.reduce(sp.expand(v.dot(v))).is_number
    out = [] if fixed(n) else [tuple(n)]
    if not fixed(m):
        if sp.expand(n.dot(w3)) != 0:
            out.append(tuple(m))
        elif not any(sp.expand(w3 - s * w) == sp.zeros(3, 1) for w in (w1, w2) for s in (1, -1)):
            out.append(tuple(w3))
    return [tuple(e for e in s if e != 0) for s in out]


def quaternion_of_matrix(r: sp.Matrix) -> tuple:
    """The unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method).

    The columns of 4 q q^T are, in R's entries, (1 + tr R, R32 - R23, R13 - R31, R21 - R12),
    (R32 - R23, 1 + R11 - R22 - R33, R12 + R21, R13 + R31), ...; column k is 4 q_k q. The one with
    the largest diagonal entry 4 q_k^2 (>= 1) is normalized, so nothing is divided by a small
    number, and its sign is flipped where its w entry is negative.
    """
    (r11, r12, r13), (r21, r22, r23), (r31, r32, r33) = r.tolist()
    tr = r11 + r22 + r33
    columns = [(1 + tr, r32 - r23, r13 - r31, r21 - r12),
               (r32 - r23, 1 + r11 - r22 - r33, r12 + r21, r13 + r31),
               (r13 - r31, r12 + r21, 1 - r11 + r22 - r33, r23 + r32),
               (r21 - r12, r13 + r31, r23 + r32, 1 - r11 - r22 + r33)]
    # Column k is 4 q_k q; flipped where its w entry 4 q_k q_w is negative, so that q_w >= 0.
    # (Conditions on plain expressions only: sympy's printers run a boolean simplification on
    # And(...) or on a condition containing a Piecewise, which takes minutes here.)
    signs = [1] + [sp.Piecewise((-1, col[0] < 0), (1, True)) for col in columns[1:]]
    conds = [tr > 0, sp.Min(r11 - r22, r11 - r33) >= 0, r22 >= r33, True]
    chosen = [sp.Piecewise(*[(s * col[i], cond) for s, col, cond in zip(signs, columns, conds)]) for i in range(4)]
    # Normalized by the chosen column's length, a sum of squares >= 1: no branch can produce a
    # NaN (a root per branch would, in the branches not taken, and warn in numpy).
    norm = sp.sqrt(sum(c**2 for c in chosen))
    return tuple(c / norm for c in chosen)
