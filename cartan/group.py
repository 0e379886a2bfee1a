"""Layer 2: the symbolic group and its action, in solver coordinates.

A group element is held as *coordinates*: one symbol per real or positive parameter and a pair
(c, s) = (cos, sin) per angle. The action becomes polynomial in them, which is what lets the
solvers return closed forms. This layer checks the group-action axioms, and derives the
composition law and the inverse when the spec does not state them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .algebra import (Ideal, NoSolution, Sampler, Unknown, angle_expression, evaluate, numerator, poly_coeffs,
                      real_values, solve_system, substitute)
from .budget import step
from .errors import Collector
from .spec import System, identity_values, law_symbols, quaternion_groups, quaternion_product


@dataclass(frozen=True)
class Element:
    """A group element as parameter values (angles in radians) and as coordinates."""

    params: tuple  # one expression per parameter
    coords: dict  # coordinate symbol -> expression


def coordinate_symbols(params, tag=""):
    """Solver coordinates of parameters: (p,) for real/positive, (c, s) for angles.

    Untagged, a real or positive parameter is its own coordinate; every other coordinate (the
    cos/sin pair of an angle, and the copies tagged for g1, g2 or g in the law and inverse
    solves) is a fresh sympy Dummy, so that no spec name (``c_theta``, ``ty_1``, ``ty_g``) can
    ever be mistaken for one. The Dummies' names only help debugging.
    """
    out = []
    for p in params:
        if p.kind == "angle":
            out.append((sp.Dummy(f"c_{p.name}{tag}", real=True), sp.Dummy(f"s_{p.name}{tag}", real=True)))
        elif not tag:
            out.append((p.symbol,))
        else:
            out.append((sp.Dummy(f"{p.name}{tag}", **p.symbol.assumptions0),))
    return tuple(out)


def unknowns_of(params, coords) -> list[Unknown]:
    """The unknowns of a solve for a group element: scalars first, then rotation pairs."""
    pairs = [Unknown(cs, p.name) for p, cs in zip(params, coords)]
    return [u for u in pairs if not u.is_pair] + [u for u in pairs if u.is_pair]


def unit_constraints(params, coord_groups) -> list:
    """c**2 + s**2 - 1 per angle and w**2 + x**2 + y**2 + z**2 - 1 per quaternion, for one or more
    copies of ``coordinate_symbols(params, tag)`` concatenated."""
    out = []
    for start in range(0, len(coord_groups), max(len(params), 1)):
        coords = coord_groups[start:start + len(params)]
        out += [cs[0] ** 2 + cs[1] ** 2 - 1 for cs in coords if len(cs) == 2]
        out += [sum(coords[k][0] ** 2 for k in group) - 1 for group in quaternion_groups(params)]
    return out


def uniform_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z), uniform on SO(3): normalized Gaussian 4-vectors,
    with the sign that makes w >= 0 (q and -q are the same rotation)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def sample_params(kinds, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random group elements (n, r): angles uniform on (-pi, pi), reals N(0, 2^2), positives
    exp(U(-1, 1)), quaternions (four consecutive columns) uniform on SO(3) with w >= 0."""
    cols = []
    kinds = list(kinds)
    while len(cols) < len(kinds):
        kind = kinds[len(cols)]
        if kind == "quaternion":
            cols += list(uniform_quaternions(rng, n).T)
        elif kind == "angle":
            cols.append(rng.uniform(-np.pi, np.pi, n))
        elif kind == "positive":
            cols.append(np.exp(rng.uniform(-1.0, 1.0, n)))
        else:
            cols.append(rng.normal(scale=2.0, size=n))
    return np.stack(cols, axis=1) if cols else np.zeros((n, 0))


class GroupModel:
    """The group of a :class:`System` with its action in coordinates, and the axioms checked."""

    def __init__(self, system: System, rng: np.random.Generator):
        self.system = system
        self.params = system.params
        self.coords = coordinate_symbols(self.params)
        self.flat = tuple(s for cs in self.coords for s in cs)
        self.circles = tuple(unit_constraints(self.params, self.coords))  # circles of angles, spheres of quaternions
        self.rng = rng
        # The freeness and constraint checks draw from their own stream: adding a check never
        # changes the random points (and so the reported numbers) of the others.
        self.check_rng = rng.spawn(1)[0]
        c = system.collector()
        with step("reading the action", ("action",)):
            self.phi = tuple(self._to_coords(e, c, ("action", "state", x.name))
                             for e, x in zip(system.action_state, system.state))
            self.psi = tuple(self._to_coords(e, c, ("action", "control", u.name))
                             for e, u in zip(system.action_control, system.control))
            for i, e in enumerate(system.constraints):
                if not _is_polynomial(e, system.state):
                    c.add(("constraints", i), f"{brief(e)} = 0 is not a polynomial equation in the state; "
                          f"expected polynomial constraints such as h_y**2 + h_z**2 = 1")
            c.raise_if_any()
        self.identity = Element(identity_values(self.params), self.coords_of(identity_values(self.params)))
        with step("the constraints' normal forms", ("constraints",)):
            self.state_ideal = Ideal(system.constraints, system.state)
            self.state_sampler = Sampler(system.state, system.constraints)
            self._check_real_states()
        with step("the identity check", ("action", "state")):
            self._check_identity()
        with step("the rotation check", ("group", "params")):
            self._check_commuting_angles()
        with step("the freeness check", ("action", "state")):
            self._check_free()
        with step("the constraint check", ("constraints",)):
            self._check_constraints()
        self.law_source = "spec" if system.law is not None else "derived"
        if system.law is not None:
            with step("reading the composition law", ("group", "law")):
                self.law = self._law_from_spec()
        else:
            with step("the composition law", ("action", "state"),
                      "state it under group.law, so that cartan only has to check it"):
                self.law = self._derive_law()
        with step("the composition check", ("group", "law") if system.law is not None else ("action", "state"),
                  "a group with many parameters acting on many components is slow to check; split the "
                  "system into blocks if parts of it move independently"):
            self._check_composition()
        with step("the inverse", ("action", "state"), "split the system into blocks if parts of it move independently"):
            self.inverse = self._derive_inverse()

    # ----------------------------------------------------------------- coordinates

    def _to_coords(self, expr, c: Collector, path):
        """Rewrite cos/sin of angle parameters as their coordinates; refuse other uses, and
        anything not rational in the state and the coordinates (exp, log, sqrt of a parameter,
        a real parameter inside cos/sin, ...)."""
        expr = sp.expand_trig(sp.expand(expr))
        rep = {}
        for p, cs in zip(self.params, self.coords):
            if p.kind == "angle":
                rep[sp.cos(p.symbol)] = cs[0]
                rep[sp.sin(p.symbol)] = cs[1]
        out = sp.expand(expr.xreplace(rep))
        bad = [p.name for p in self.params if p.kind == "angle" and out.has(p.symbol)]
        if bad:
            c.add(path, f"angle parameter(s) {', '.join(bad)} must appear only inside cos() and sin() "
                        f"(as in a rotation), found {brief(expr)}")
        elif not out.is_rational_function(*(self.flat + tuple(self.system.state) + tuple(self.system.control))):
            culprit = _non_rational_part(out, self.flat + tuple(self.system.state) + tuple(self.system.control))
            params = {p.symbol for p in self.params}
            if culprit.free_symbols & params and isinstance(culprit, (sp.cos, sp.sin, sp.tan)):
                why = "a trigonometric function of a parameter that is not an angle"
            elif culprit.free_symbols & params:
                why = "not a rational function of the group parameters"
            else:
                why = "not a rational function of the state"
            c.add(path, f"{brief(culprit)} in {brief(expr)} is {why}; cartan solves actions that are "
                        f"rational functions of the state, of real and positive parameters and of cos() and sin() "
                        f"of angle parameters")
        return out

    def coords_of(self, values) -> dict:
        """Coordinates of the element with these parameter values."""
        out = {}
        for v, cs in zip(values, self.coords):
            if len(cs) == 2:
                out[cs[0]], out[cs[1]] = sp.cos(v), sp.sin(v)
            else:
                out[cs[0]] = v
        return out

    def params_of(self, coords: dict, angle_syms=(), simplify=lambda e: e) -> tuple:
        """Parameter values (angles via atan2 or a recognised sum) of coordinates."""
        out = []
        for cs in self.coords:
            if len(cs) == 2:
                out.append(angle_expression(coords[cs[0]], coords[cs[1]], angle_syms, simplify))
            else:
                out.append(coords[cs[0]])
        return tuple(out)

    def act(self, coords: dict, state_values: dict | None = None):
        """phi_g(x) with g given by coordinates (and x optionally substituted)."""
        sub = {**coords, **(state_values or {})}
        return tuple(sp.expand(e.xreplace(sub)) for e in self.phi)

    def act_control(self, coords: dict, control_values: dict | None = None):
        sub = {**coords, **(control_values or {})}
        return tuple(sp.expand(e.xreplace(sub)) for e in self.psi)

    # ----------------------------------------------------------------- random elements

    def sample_params(self, rng, n) -> np.ndarray:
        return sample_params([p.kind for p in self.params], rng, n)

    def coords_numeric(self, values: np.ndarray) -> np.ndarray:
        cols = []
        for k, cs in enumerate(self.coords):
            if len(cs) == 2:
                cols += [np.cos(values[:, k]), np.sin(values[:, k])]
            else:
                cols.append(values[:, k])
        return np.stack(cols, axis=1)

    # ----------------------------------------------------------------- axioms

    def _check_identity(self):
        c = self.system.collector()
        moved = self.act(self.identity.coords)
        for x, image in zip(self.system.state, moved):
            if not self.state_ideal.is_zero(image - x):
                c.add(("action", "state", x.name), f"the action at the identity "
                      f"({self._identity_text()}) is not the identity: {x.name} becomes {brief(image)}; "
                      f"expected {x.name} (a group action must satisfy phi_e(x) = x)")
        for u, image in zip(self.system.control, self.act_control(self.identity.coords)):
            if sp.expand(image - u) != 0:
                c.add(("action", "control", u.name), f"the action at the identity ({self._identity_text()}) "
                      f"is not the identity: {u.name} becomes {brief(image)}")
        c.raise_if_any()

    def _generators(self):
        """The tangent coordinates at the identity (the parameter, sin of an angle, x, y, z of a
        quaternion: w is 1 to first order) and J(x) = d phi_g(x)/d tangent there, a list of rows."""
        w_of_quaternions = {self.coords[group[0]][0] for group in quaternion_groups(self.params)}
        tangent = [cs[-1] for cs in self.coords if cs[-1] not in w_of_quaternions]
        at_identity = self.identity.coords
        # Column k: fix every other coordinate at the identity first (small expressions), then differentiate.
        jac = [[sp.diff(e.xreplace({s: v for s, v in at_identity.items() if s != t}), t).xreplace(at_identity)
                for t in tangent] for e in self.phi]
        return tangent, jac

    def _check_commuting_angles(self):
        """Refuse angle parameters whose rotations do not commute (SO(3) by Euler angles).

        The infinitesimal generators V_a, V_b of two angles (columns of J) have the Lie bracket
        [V_a, V_b] = 0 exactly when the rotations commute (a chain of planar rotations). When they
        do not, the angles of a product are not rational in the cos and sin of the factors' angles
        (square roots, undefined at gimbal lock): the law and inverse solves cannot find them, and
        the Groebner bases they try run for many minutes. Checked before any of that, in moments.
        """
        tangent, jac = self._generators()
        angles = [(p, tangent.index(cs[1])) for p, cs in zip(self.params, self.coords) if p.kind == "angle"]
        state = self.system.state

        def bracket(a, b):  # component i of [V_a, V_b] = sum_j V_a^j d V_b^i / dx_j - V_b^j d V_a^i / dx_j
            return [sum(jac[j][a] * sp.diff(jac[i][b], x) - jac[j][b] * sp.diff(jac[i][a], x)
                        for j, x in enumerate(state)) for i in range(len(state))]

        for (p, a), (q, b) in itertools.combinations(angles, 2):
            if not all(self.state_ideal.is_zero(e) for e in bracket(a, b)):
                c = self.system.collector()
                c.add(("group", "params"), f"the rotations of the angle parameters {p.name} and {q.name} do not "
                      f"commute (as with Euler angles of SO(3)): the composition law of such angles is not "
                      f"rational in their cos and sin (it needs square roots and is undefined at gimbal lock), "
                      f"so cartan cannot derive it; write a 3D rotation as one parameter of kind quaternion "
                      f"(docs/spec.md, 'Rotations in 3D'), whose product is built in")
                c.raise_if_any()

    def _check_free(self):
        """Refuse an action whose generic stabiliser is non-trivial (no unique frame exists).

        The columns of J(x) = d phi_g(x)/dg at the identity are the action's infinitesimal
        generators at x; rank J < r at generic states means a direction v of parameters with
        J(x) v = 0, whose one-parameter subgroup fixes x. A v that works at every state is a
        combination of parameters that moves nothing at all (the action is not effective).
        """
        tangent, jac = self._generators()
        xs = self.state_sampler(self.check_rng, 16)
        if not len(xs) or not self.params:
            return
        values = real_values(evaluate([e for row in jac for e in row], self.system.state, xs))
        values = values.reshape(len(xs), len(self.phi), len(tangent))
        values = values[np.isfinite(values).all(axis=(1, 2))]
        if not len(values):
            return
        sv = np.linalg.svd(values, compute_uv=False)
        tol = 1e-9 * np.maximum(1.0, sv[:, :1])
        deficient = np.flatnonzero((sv > tol).sum(axis=1) < len(tangent))
        if len(deficient) < len(values) / 2:
            return
        k = int(deficient[0])
        v = np.linalg.svd(values[k])[2][-1]
        v = v / v[np.argmax(np.abs(v))]
        names = ", ".join(f"{p.name} = {t:.3g}" for p, t in zip(self.params, v) if abs(t) > 1e-9)
        everywhere = np.abs(values @ v).max() < 1e-9 * (1 + np.abs(values).max())
        c = self.system.collector()
        if everywhere:
            c.add(("action", "state"), f"the action is not effective: moving the parameters along ({names}) "
                  f"from the identity moves no state at all, so different group elements act the same; "
                  f"remove the redundant parameter(s) (the stabiliser of every state is non-trivial)")
        else:
            x = ", ".join(f"{s.name} = {t:.4g}" for s, t in zip(self.system.state, xs[k]))
            c.add(("action", "state"), f"the action is not free: the stabiliser of a generic state is "
                  f"non-trivial, e.g. at x = ({x}) moving the parameters along ({names}) from the identity "
                  f"leaves x fixed; a moving frame needs the group element that moves a generic state to be "
                  f"unique: remove a parameter or let the group act on more components")
        c.raise_if_any()

    def _check_real_states(self):
        """Some real state satisfies the constraints (else there is nothing to move, sample or
        check). Tried from 64 random starting points, each projected onto the constraint set by
        Gauss-Newton steps, with a generator of its own (the other checks' points are unchanged)."""
        if not self.system.constraints or len(self.state_sampler(np.random.default_rng(0), 64)):
            return
        c = self.system.collector()
        shown = "; ".join(f"{brief(e)} = 0" for e in self.system.constraints)
        c.add(("constraints",), f"no real state satisfies the constraints ({shown}): none of 64 random "
                               f"states could be moved onto them; expected constraints that real states "
                               f"satisfy, such as h_y**2 + h_z**2 = 1")
        c.raise_if_any()

    def _check_constraints(self):
        """Every constraint still holds after the action (else canonical states are not states).

        Checked numerically, at random states on the constraint set moved by random group
        elements: a polynomial that vanishes at 100 random points of the set vanishes on it."""
        if not self.system.constraints:
            return
        moved = dict(zip(self.system.state, self.phi))
        gens = tuple(self.system.state) + self.flat
        images = [e.xreplace(moved) for e in self.system.constraints]
        xs = self.state_sampler(self.check_rng, 100)
        params = self.sample_params(self.check_rng, len(xs))
        pts = np.concatenate([xs, self.coords_numeric(params)], axis=1)
        values = real_values(evaluate(images, gens, pts))
        scale = 1 + np.abs(pts).max(axis=1)
        c = self.system.collector()
        fmt = lambda v: "(" + ", ".join(f"{t:.4g}" for t in v) + ")"
        for i, constraint in enumerate(self.system.constraints):
            err = np.nan_to_num(np.abs(values[:, i]), nan=np.inf) / scale
            worst = int(np.argmax(err))
            if err[worst] > 1e-9:
                c.add(("constraints", i), f"the action does not preserve the constraint {brief(constraint)} = 0: "
                      f"at x = {fmt(xs[worst])}, g = {fmt(params[worst])} (parameters "
                      f"{', '.join(self.system.param_names)}) the moved state gives {values[worst, i]:.4g} instead "
                      f"of 0; expected an action that maps states satisfying the constraints to states that do")
        c.raise_if_any()

    def _identity_text(self):
        return ", ".join(f"{p.name}={v}" for p, v in zip(self.params, identity_values(self.params)))

    def _law_from_spec(self):
        """The spec's law as coordinates of g1*g2 in terms of the coordinates of g1, g2."""
        g1, g2 = law_symbols(self.params)
        k1, k2 = coordinate_symbols(self.params, "_1"), coordinate_symbols(self.params, "_2")
        c = self.system.collector()
        # Parameters of g1, g2 in the law -> coordinates (cos/sin of angles -> c, s).
        sub = {}
        for p, a, b, ca, cb in zip(self.params, g1, g2, k1, k2):
            if p.kind != "angle":
                sub[a], sub[b] = ca[0], cb[0]
        out = {}
        for p, expr, cs in zip(self.params, self.system.law, self.coords):
            expr = expr.xreplace(sub)
            if p.kind == "angle":
                pair = (sp.cos(expr), sp.sin(expr))
            else:
                pair = (expr,)
            for sym, value in zip(cs, pair):
                value = sp.expand(sp.expand_trig(value))
                trig = {}
                for q, a, b, ca, cb in zip(self.params, g1, g2, k1, k2):
                    if q.kind == "angle":
                        trig.update({sp.cos(a): ca[0], sp.sin(a): ca[1], sp.cos(b): cb[0], sp.sin(b): cb[1]})
                value = sp.expand(value.xreplace(trig))
                angle_syms = [a for q, a1, a2 in zip(self.params, g1, g2) if q.kind == "angle" for a in (a1, a2)]
                leftover = [s.name for s in angle_syms if value.has(s)]
                if leftover:
                    c.add(("group", "law", p.name), f"angle parameter(s) {', '.join(sorted(leftover))} must appear "
                          f"in the law as sums (theta_1 + theta_2) or inside cos() and sin()")
                out[sym] = value
        c.raise_if_any()
        return Law(self, out, k1, k2)

    def _derive_law(self):
        """Solve phi_h = phi_{g1} o phi_{g2} for h (coefficient matching in the state)."""
        k1, k2 = coordinate_symbols(self.params, "_1"), coordinate_symbols(self.params, "_2")
        c1 = dict(zip(self.flat, (s for cs in k1 for s in cs)))
        c2 = dict(zip(self.flat, (s for cs in k2 for s in cs)))
        inner = self.act(c2)
        outer = self.act(c1, dict(zip(self.system.state, inner)))
        inner_u = self.act_control(c2)
        outer_u = self.act_control(c1, dict(zip(self.system.control, inner_u)))
        known = self._quaternion_parts([quaternion_product([k1[k][0] for k in group], [k2[k][0] for k in group])
                                        for group in quaternion_groups(self.params)])
        eqs = self._coefficient_equations(self.phi, outer, self.system.state, known)
        eqs += self._coefficient_equations(self.psi, outer_u, self.system.control, known)
        sols = self._solve_elements(eqs, k1 + k2, known)
        if sols is None:
            self._refuse("the composition phi_{g1}(phi_{g2}(x)) is not phi_h(x) for any h", None)
        return Law(self, sols, k1, k2)

    def _derive_inverse(self):
        """Solve phi_h(phi_g(x)) = x for h."""
        kg = coordinate_symbols(self.params, "_g")
        cg = dict(zip(self.flat, (s for cs in kg for s in cs)))
        moved = self.act(cg)
        back = self.act({}, dict(zip(self.system.state, moved)))
        known = self._quaternion_parts([(kg[w][0], -kg[x][0], -kg[y][0], -kg[z][0])  # the conjugate
                                        for w, x, y, z in quaternion_groups(self.params)])
        eqs = self._coefficient_equations(back, self.system.state, self.system.state, known)
        moved_u = self.act_control(cg)
        back_u = self.act_control({}, dict(zip(self.system.control, moved_u)))
        eqs += self._coefficient_equations(back_u, self.system.control, self.system.control, known)
        sols = self._solve_elements(eqs, kg, known)
        if sols is None:
            self._refuse("phi_g has no inverse of the form phi_h", None)
        return Inverse(self, sols, kg)

    def _quaternion_parts(self, values) -> dict:
        """{coordinate of h: value} for the quaternion parameters, one (w, x, y, z) value each:
        the parts of a product or an inverse that are known in closed form (never solved for)."""
        return {self.coords[k][0]: v for group, q in zip(quaternion_groups(self.params), values)
                for k, v in zip(group, q)}

    @staticmethod
    def _coefficient_equations(lhs, rhs, variables, known=None):
        eqs = []
        for a, b in zip(lhs, rhs):
            num = numerator(sp.expand((a - b).xreplace(known or {})))
            try:
                eqs += poly_coeffs(num, variables) if variables else [num]
            except sp.PolynomialError:
                raise NoSolution("the action is not polynomial in the state; state group.law explicitly") from None
        return [e for e in eqs if e != 0]

    def _solve_elements(self, eqs, known_groups, given):
        """Solve for the coordinates of h given the coordinates of known elements.

        ``known_groups`` holds one or more copies of ``coordinate_symbols(params, tag)``
        concatenated (g1 and g2 for the law, g for the inverse); their circles and spheres are
        constraints. ``given``: coordinates of h already known (quaternions), not solved for.
        """
        known = tuple(s for cs in known_groups for s in cs)
        copies = len(known_groups) // len(self.coords)
        unknowns = [u for u in unknowns_of(self.params, self.coords) if u.symbols[0] not in given]
        if not unknowns:
            return dict(given)

        def sampler(rng, n):  # random known elements, in coordinates
            return np.concatenate([self.coords_numeric(self.sample_params(rng, n)) for _ in range(copies)], axis=1)

        try:
            branches = solve_system(eqs, unknowns, known, unit_constraints(self.params, known_groups), sampler,
                                    self.rng)
        except NoSolution:
            return None
        positive = [cs[0] for p, cs in zip(self.params, self.coords) if p.kind == "positive"]
        if positive:
            pts = sampler(self.rng, 64)
            keep = []
            for b in branches:
                vals = real_values(evaluate([b[s] for s in positive], known, pts))
                if np.all(vals > 0):
                    keep.append(b)
            branches = keep
        return {**given, **branches[0]} if len(branches) == 1 else None

    def _check_composition(self):
        """phi_{g1}(phi_{g2}(x)) = phi_{g1*g2}(x) for every state component, symbolically.

        Each difference is reduced modulo the constraints (the state's, and the circles and
        spheres of g1's and g2's coordinates). A nonzero remainder is a proof that the law is
        wrong, however small the difference is near the identity (a law with a term
        tx_1**20/10**30 differs by 1e-24 at |tx| = 1 and by 1e10 at tx = 100): it is refused,
        with the difference and the clearest numerical witness found (:meth:`_witness`). Only
        a difference the reduction cannot decide is checked numerically."""
        g1 = self.law.left
        g2 = self.law.right
        c1 = dict(zip(self.flat, (s for cs in g1 for s in cs)))
        c2 = dict(zip(self.flat, (s for cs in g2 for s in cs)))
        lhs = self.act(c1, dict(zip(self.system.state, self.act(c2))))
        rhs = self.act(self.law.coords)
        known = tuple(s for cs in g1 + g2 for s in cs)
        ideal = Ideal(list(self.system.constraints) + unit_constraints(self.params, g1 + g2),
                      tuple(self.system.state) + known)
        remainders = [ideal.remainder(a - b) for a, b in zip(lhs, rhs)]
        if all(r == 0 for r in remainders):
            return
        syms = tuple(self.system.state) + known
        law = 'as given in group.law' if self.law_source == 'spec' else 'as derived'
        wrong = [(x, a - b) for x, a, b, r in zip(self.system.state, lhs, rhs, remainders) if r is not None and r != 0]
        if wrong:
            x, diff = wrong[0]
            shown = brief(self._in_params(sp.together(diff), g1, g2))
            self._refuse(f"the action is not a group action under its composition law ({law}): "
                         f"phi_g1(phi_g2(x)) - phi_(g1*g2)(x) is {shown} in component {x.name}, which is not 0 "
                         f"on the constraint set",
                         self._witness(lhs, rhs, syms, 1e-12))
        # Undecided (not polynomial): look for a counterexample numerically, near the identity
        # scale (far out, rounding in a correct non-polynomial law could pass for an error).
        rng = self.rng
        xs = self.state_sampler(rng, 200)
        n = len(xs)
        p1, p2 = self.sample_params(rng, n), self.sample_params(rng, n)
        pts = np.concatenate([xs, self.coords_numeric(p1), self.coords_numeric(p2)], axis=1)
        diff = real_values(evaluate([a - b for a, b in zip(lhs, rhs)], syms, pts))
        err = np.nanmax(np.abs(diff), axis=1)
        worst = int(np.nanargmax(err))
        if err[worst] > 1e-8:
            self._refuse(f"the action is not a group action under its composition law ({law})",
                         (xs[worst], p1[worst], p2[worst], lhs, rhs, syms, pts[worst]))

    def _in_params(self, expr, g1, g2):
        """``expr`` in law coordinates written in the law's parameter names (tx_1, cos(theta_2), ...)."""
        s1, s2 = law_symbols(self.params)
        back = {}
        for p, a, b, la, lb in zip(self.params, s1, s2, g1, g2):
            if p.kind == "angle":
                back.update({la[0]: sp.cos(a), la[1]: sp.sin(a), lb[0]: sp.cos(b), lb[1]: sp.sin(b)})
            else:
                back.update({la[0]: a, lb[0]: b})
        return expr.xreplace(back)

    def _witness(self, lhs, rhs, syms, tol):
        """For a law proved wrong: the random (x, g1, g2) where phi_g1(phi_g2(x)) and
        phi_(g1*g2)(x) differ most relative to their size, over group elements whose real and
        positive parameters are drawn at scales 1, 10, 100 and 1000 (a wrong term may be
        invisible near the identity); None when no relative difference exceeds ``tol`` (or
        nothing could be evaluated)."""
        best, best_err = None, tol
        diffs = [a - b for a, b in zip(lhs, rhs)]
        rng = self.check_rng
        for scale in (1.0, 10.0, 100.0, 1000.0):
            xs = self.state_sampler(rng, 200)
            n = len(xs)
            p1, p2 = self._scaled(self.sample_params(rng, n), scale), self._scaled(self.sample_params(rng, n), scale)
            pts = np.concatenate([xs, self.coords_numeric(p1), self.coords_numeric(p2)], axis=1)
            diff = real_values(evaluate(diffs, syms, pts))
            size = 1 + np.abs(real_values(evaluate(list(rhs), syms, pts)))
            with np.errstate(invalid="ignore"):
                err = np.nanmax(np.abs(diff) / size, axis=1, initial=0.0)
            err = np.where(np.isfinite(err), err, 0.0)
            worst = int(np.argmax(err)) if len(err) else 0
            if len(err) and err[worst] > best_err:
                best, best_err = (xs[worst], p1[worst], p2[worst], lhs, rhs, syms, pts[worst]), err[worst]
        return best

    def _scaled(self, params: np.ndarray, scale: float) -> np.ndarray:
        """Group elements with their real parameters times ``scale`` and positive ones raised to
        the power 1 + log10(scale) (angles and quaternions as drawn)."""
        out = params.copy()
        for k, p in enumerate(self.params):
            if p.kind == "real":
                out[:, k] *= scale
            elif p.kind == "positive":
                out[:, k] **= 1 + np.log10(scale)
        return out

    def _refuse(self, what, example):
        c = self.system.collector()
        msg = what
        if example is not None:
            x, p1, p2, lhs, rhs, syms, pt = example
            a = real_values(evaluate(list(lhs), syms, pt[None]))[0]
            b = real_values(evaluate(list(rhs), syms, pt[None]))[0]
            names = self.system.param_names
            fmt = lambda v: "(" + ", ".join(f"{t:.4g}" for t in v) + ")"
            msg += (f". Counterexample: x = {fmt(x)}, g1 = {fmt(p1)}, g2 = {fmt(p2)} "
                    f"(parameters {', '.join(names)}): phi_g1(phi_g2(x)) = {fmt(a)} but phi_(g1*g2)(x) = {fmt(b)}")
        if self.law_source == "spec" and "law" in what:
            msg += ". Fix group.law, or omit it and let cartan derive the law"
        c.add(("group", "law") if self.law_source == "spec" else ("action", "state"), msg)
        c.raise_if_any()


def brief(expr, limit: int = 160) -> str:
    """An expression as text for a message, cut to ``limit`` characters."""
    text = sp.sstr(expr)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _is_polynomial(expr, symbols) -> bool:
    return sp.numer(sp.together(expr)).is_polynomial(*symbols)


def _non_rational_part(expr, symbols):
    """The smallest subexpression that makes ``expr`` non-rational in ``symbols``."""
    found = expr
    for node in sp.preorder_traversal(expr):
        if node.free_symbols & set(symbols) and not node.is_rational_function(*symbols):
            found = node
    return found


class Law:
    """g1 * g2 in coordinates, with parameter-form expressions for people."""

    def __init__(self, model: GroupModel, coords: dict, left, right):
        self.model = model
        self.coords = coords  # model coordinate symbol -> expression in left/right coordinates
        self.left, self.right = left, right

    def apply(self, a: dict, b: dict) -> dict:
        """Coordinates of a*b given coordinate values of a and b (dicts keyed by model coordinates)."""
        sub = {}
        for cs, l_cs, r_cs in zip(self.model.coords, self.left, self.right):
            for s, ls, rs in zip(cs, l_cs, r_cs):
                sub[ls], sub[rs] = a[s], b[s]
        return {k: sp.expand(v.xreplace(sub)) for k, v in self.coords.items()}

    def param_exprs(self):
        """g1*g2 in the spec's parameters with suffixes _1, _2 (angles recognised as sums)."""
        g1, g2 = law_symbols(self.model.params)
        back = {}
        for p, a, b, la, lb in zip(self.model.params, g1, g2, self.left, self.right):
            if p.kind == "angle":
                back.update({la[0]: sp.cos(a), la[1]: sp.sin(a), lb[0]: sp.cos(b), lb[1]: sp.sin(b)})
            else:
                back.update({la[0]: a, lb[0]: b})
        values = {k: v.xreplace(back) for k, v in self.coords.items()}
        angles = [s for p, a, b in zip(self.model.params, g1, g2) if p.kind == "angle" for s in (a, b)]
        return self.model.params_of(values, angles)


class Inverse:
    """g^-1 in coordinates."""

    def __init__(self, model: GroupModel, coords: dict, of):
        self.model = model
        self.coords = coords
        self.of = of

    def apply(self, a: dict) -> dict:
        sub = {}
        for cs, o_cs in zip(self.model.coords, self.of):
            for s, os_ in zip(cs, o_cs):
                sub[os_] = a[s]
        # A rational inverse (an affine group's, through A^-1) of rational coordinates is
        # cancelled: expanding would multiply out nested fractions.
        of = [s for cs in self.of for s in cs]
        return {k: sp.expand(v.xreplace(sub)) if v.is_polynomial(*of) else substitute(v, sub)
                for k, v in self.coords.items()}

    def param_exprs(self):
        back = {}
        angles = []
        for p, o in zip(self.model.params, self.of):
            if p.kind == "angle":
                back.update({o[0]: sp.cos(p.symbol), o[1]: sp.sin(p.symbol)})
                angles.append(p.symbol)
            else:
                back[o[0]] = p.symbol
        values = {k: v.xreplace(back) for k, v in self.coords.items()}
        return self.model.params_of(values, angles)
