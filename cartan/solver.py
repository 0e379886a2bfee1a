"""Layer 3: solve the cross-section equations for the moving frame and derive what follows.

For a system with group G acting by phi, the frame gamma(x) solves phi^a_{gamma(x)}(x) = c
(the normalized components moved to their constants). From it: gamma^-1, the invariant map
rho(x) = phi^b_{gamma(x)}(x), the canonical control psi_{gamma(x)}(u), and the paper's Delta F
reconstruction. Composite specs are solved block by block (a spec used by several blocks is
solved once) and assembled.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import sympy as sp

from . import angles, exponentials, rotations
from .algebra import Ideal, NoSolution, Sampler, evaluate, real_values, solve_system
from .budget import block, step
from .errors import Collector
from .group import GroupModel, coordinate_symbols, unknowns_of
from .spec import Param, System, law_symbols, quaternion_groups


class DeltaSymbol(sp.Symbol):
    """The increment delta_x of a state component x (in ``reconstruct`` and ``reduce_delta``).

    Printed as ``delta_<x>`` but never equal to a spec symbol: sympy symbols of different
    classes are different, so a state that is itself named ``delta_y`` stays distinct. It sorts
    among plain symbols by name, so printed expressions read as they would with plain symbols.
    """

    @classmethod
    def class_key(cls):
        return sp.Symbol.class_key()


def delta_symbol(x: sp.Symbol) -> sp.Symbol:
    return DeltaSymbol(f"delta_{x.name}", real=True)


@dataclass
class Frame:
    """Everything derived for one system, as sympy expressions in its own symbols.

    Angles of group elements are in radians (``atan2`` of the solved cos/sin coordinates);
    ``*_coords`` hold the same elements in solver coordinates (cos/sin pairs), which the
    generated code uses directly to avoid atan2/cos/sin round trips.
    """

    system: System
    param_kinds: tuple
    coords: tuple  # per parameter: (p,) or (c_p, s_p)
    phi: tuple  # in state and coordinate symbols
    psi: tuple  # in control and coordinate symbols
    law: tuple  # g1*g2 in law_symbols (parameter form)
    inverse: tuple  # g^-1 in parameter symbols
    inverse_coords: tuple  # coordinates of g^-1 in terms of the coordinates of g (parameter form)
    equations: tuple  # the cross-section equations solved, in parameter form
    gamma: tuple
    gamma_coords: tuple
    gamma_inv: tuple
    gamma_inv_coords: tuple
    rho: tuple
    reduced: tuple  # state symbols that rho's components correspond to
    canonical_control: tuple
    reconstruct: tuple  # in state and delta symbols
    reduce_delta: tuple
    singular: tuple  # where gamma is undefined: tuples of expressions vanishing together
    domain: tuple  # expressions that must be > 0 for gamma to exist (positivity, where-conditions)
    invariance: str  # which check held: "symbolic" or "numerical (...)"
    law_source: str  # "spec" or "derived"
    branches: int  # solution branches found before the conditions picked one
    clusters: tuple = field(default_factory=tuple)  # names of independently solved parts
    # (k, R): gamma's quaternion parameter starting at params[k] is the quaternion of the rotation
    # matrix R(x) (9 entries, row-major), the Gram-Schmidt frame; printed as R, not as q's formula.
    rotations: tuple = field(default_factory=tuple)

    @property
    def reduced_names(self):
        return tuple(s.name for s in self.reduced)

    def coords_as_params(self):
        """Map solver coordinates to cos/sin of the parameters (for printing phi(group, state))."""
        out = {}
        for p, cs in zip(self.system.params, self.coords):
            if len(cs) == 2:
                out[cs[0]], out[cs[1]] = sp.cos(p.symbol), sp.sin(p.symbol)
            else:
                out[cs[0]] = p.symbol
        return out


# --------------------------------------------------------------------------- one cluster

def solve_frame(system: System, rng: np.random.Generator) -> Frame:
    """Derive the frame of an atomic system (one group acting on all of its state)."""
    if system.blocks:
        return _solve_composite(system, rng)
    if system.angles:
        lifted, pairs = angles.lift(system)
        return angles.lower(solve_frame(lifted, rng), system, pairs, delta_symbol)
    exponential = exponentials.exponential_params(system)
    if exponential:
        return exponentials.lower(solve_frame(exponentials.lift(system, exponential), rng), system)
    group = GroupModel(system, rng)
    c = system.collector()
    norm = system.normalize
    _check_section_point(system, c)
    eqs = [group.phi[system.state.index(x)] - v for x, v in norm.items()]
    if _rotation_only(system, group, eqs):
        return _solve_rotation_frame(system, group, c, rng)
    _check_quaternion_linear(system, group, eqs, c)
    eqs += [sum(group.coords[k][0] ** 2 for k in q) - 1 for q in quaternion_groups(system.params)]  # |q| = 1
    unknowns = unknowns_of(system.params, group.coords)
    eq_text = "; ".join(f"{x.name}' = {sp.sstr(v)}" for x, v in norm.items())
    with step("the cross-section solve", ("cross_section", "normalize"),
              "normalize components that the group moves simply (translations, rotations), or split the "
              "system into blocks that move independently"):
        try:
            branches = solve_system(eqs, unknowns, system.state, system.constraints, group.state_sampler, rng)
        except NoSolution as exc:
            c.add(("cross_section", "normalize"), f"the cross-section equations ({eq_text}) have no unique "
                  f"solution: {exc}; expected exactly one group element moving a generic state onto the "
                  f"cross-section")
            c.raise_if_any()
    n_branches = len(branches)
    with step("choosing a solution branch", ("cross_section", "where")):
        chosen, domain = _pick_branch(system, group, branches, c, eq_text)
    with step("the simplification of gamma, rho and the deltas", ("cross_section",),
              "a smaller cross-section (fewer coupled components) gives simpler closed forms"):
        simplify = group.state_ideal.simplify
        gamma_c = {k: simplify(v) for k, v in chosen.items()}
        moved = group.act(gamma_c)
        idx_reduced = [i for i, x in enumerate(system.state) if x not in norm]
        reduced = tuple(system.state[i] for i in idx_reduced)
        rho = tuple(simplify(moved[i]) for i in idx_reduced)
        gi_c = {k: simplify(v) for k, v in group.inverse.apply(gamma_c).items()}
        gamma = group.params_of(gamma_c, simplify=simplify)
        gamma_inv = group.params_of(gi_c, simplify=simplify)
        canon_u = tuple(simplify(e) for e in group.act_control(gamma_c))
        # The canonical point phi_{gamma(x)}(x): constants where normalized, rho elsewhere.
        canon = {}
        for i, x in enumerate(system.state):
            canon[x] = norm[x] if x in norm else rho[idx_reduced.index(i)]
        deltas = {x: delta_symbol(x) for x in system.state}
        back = group.act(gi_c, {x: deltas[x] + canon[x] for x in system.state})
        reconstruct = tuple(simplify(b - x) for b, x in zip(back, system.state))
        fwd = group.act(gamma_c, {x: x + deltas[x] for x in system.state})
        reduce_delta = tuple(simplify(f - canon[x]) for f, x in zip(fwd, system.state))
        law, inverse, inverse_coords = group.law.param_exprs(), group.inverse.param_exprs(), _inverse_coords(group)
    with step("the singular set", ("cross_section",)):
        singular = _singular_set(group, gamma_c, [rho, tuple(gi_c.values())])
    frame = Frame(
        system=system, param_kinds=tuple(p.kind for p in system.params), coords=group.coords,
        phi=group.phi, psi=group.psi, law=law, inverse=inverse, inverse_coords=tuple(inverse_coords),
        equations=tuple(sp.Eq(system.action_state[system.state.index(x)], v) for x, v in norm.items()),
        gamma=gamma, gamma_coords=tuple(gamma_c[s] for cs in group.coords for s in cs),
        gamma_inv=gamma_inv, gamma_inv_coords=tuple(gi_c[s] for cs in group.coords for s in cs),
        rho=rho, reduced=reduced, canonical_control=canon_u, reconstruct=reconstruct, reduce_delta=reduce_delta,
        singular=tuple(singular), domain=tuple(domain),
        invariance="", law_source=group.law_source, branches=n_branches, clusters=(system.name,),
    )
    with step("the invariance check", ("cross_section",)):
        frame.invariance = _check_invariance(frame, group, rng)
    return frame


def _linear_quaternion_equations(group: GroupModel, q, eqs) -> list:
    coords = [group.coords[k][0] for k in q]
    others = set(group.flat) - set(coords)
    return [e for e in eqs if e.has(*coords) and not e.has(*others)
            and sp.Poly(sp.numer(sp.together(e)), *coords).total_degree() == 1]


def _rotation_only(system: System, group: GroupModel, eqs) -> bool:
    """SO(3) alone (one quaternion parameter) fixed by fewer than three equations linear in it:
    the cross-section reaches q through R(q) only, the case of :func:`_solve_rotation_frame`."""
    quats = quaternion_groups(system.params)
    return (len(quats) == 1 and len(system.params) == 4
            and len(_linear_quaternion_equations(group, quats[0], eqs)) < 3)


def _solve_rotation_frame(system: System, group: GroupModel, c: Collector, rng) -> Frame:
    """The frame of SO(3) acting on vectors by R(q): the Gram-Schmidt frame (cartan.rotations).

    The cross-section equations and the action are rewritten linearly in R's entries; R's rows
    are solved in closed form (four sign branches, chosen by the where-conditions); rho, the
    canonical control and the deltas follow from R and R^T with their square roots cancelled
    exactly; gamma's quaternion is R's by Shepperd's method (q_w >= 0).
    """
    where = ("cross_section", "normalize")
    norm = system.normalize
    q = tuple(group.coords[k][0] for k in quaternion_groups(system.params)[0])
    name = system.params[0].name[:-2]
    entries = sp.Matrix(3, 3, lambda i, j: sp.Dummy(f"R{i + 1}{j + 1}", real=True))
    table = rotations.monomials_in_matrix(q, entries)
    phi_r = [rotations.matrix_form(e, q, table) for e in group.phi]
    psi_r = [rotations.matrix_form(e, q, table) for e in group.psi]
    other = [x.name for x, e in zip(system.state + system.control, phi_r + psi_r) if e is None]
    if other:
        c.add(where, f"the cross-section fixes the quaternion {name} by fewer than 3 equations linear in it, and "
              f"the action moves {', '.join(other)} other than through the rotation matrix R({name}) (degree 0 "
              f"or 2 in {name}); expected either vectors moved by R({name}) (the Gram-Schmidt frame, see "
              f"docs/spec.md) or a quaternion-valued state p moved by {name} * p and normalized to (1, 0, 0, 0)")
        c.raise_if_any()
    pts = group.state_sampler(group.rng, 200)
    radicals = rotations.Radicals(_coefficientwise(group.state_ideal, system.state))
    eq_text = "; ".join(f"{x.name}' = {sp.sstr(v)}" for x, v in norm.items())
    with step("the rotation frame", where):
        try:
            branches, singular = rotations.gram_schmidt_rows(
                [phi_r[system.state.index(x)] - v for x, v in norm.items()], entries, system.state, pts, radicals)
        except rotations.NotGramSchmidt as exc:
            c.add(where, f"the cross-section ({eq_text}) reaches the quaternion {name} only through its rotation "
                  f"matrix, and cartan solves that in closed form for the Gram-Schmidt shape only: {exc}; "
                  f"or add the body's attitude as a quaternion-valued state p (kind: quaternion, moved by "
                  f"{name} * p) and normalize it to (1, 0, 0, 0)")
            c.raise_if_any()

    def rotate(exprs, matrix, values=None, minus=None):
        """The matrix-form expressions at R = matrix (and the state at ``values``), less
        ``minus``, simplified once."""
        sub = dict(zip(entries, matrix))
        sub.update(values or {})
        minus = minus or [0] * len(exprs)
        return [radicals.simplify(e.xreplace(sub) - d) for e, d in zip(exprs, minus)]

    with step("choosing a solution branch", ("cross_section", "where")):
        chosen, domain = _pick_rotation_branch(system, branches, phi_r, entries, radicals, pts, c, eq_text)
    with step("the simplification of gamma, rho and the deltas", ("cross_section",)):
        moved = rotate(phi_r, chosen)
        idx_reduced = [i for i, x in enumerate(system.state) if x not in norm]
        reduced = tuple(system.state[i] for i in idx_reduced)
        rho_s = [moved[i] for i in idx_reduced]
        canon = {x: norm[x] if x in norm else rho_s[idx_reduced.index(i)] for i, x in enumerate(system.state)}
        deltas = {x: delta_symbol(x) for x in system.state}
        expand = radicals.expand_roots
        reconstruct = tuple(expand(e) for e in rotate(phi_r, chosen.T, {x: deltas[x] + canon[x] for x in system.state},
                                                      system.state))
        reduce_delta = tuple(expand(e) for e in rotate(phi_r, chosen, {x: x + deltas[x] for x in system.state},
                                                       [canon[x] for x in system.state]))
        rho = tuple(expand(e) for e in rho_s)
        canon_u = tuple(expand(e) for e in rotate(psi_r, chosen))
        quaternion = rotations.quaternion_of_matrix(chosen.applyfunc(expand))
        gamma = tuple(quaternion)
        gamma_inv = (quaternion[0],) + tuple(-e for e in quaternion[1:])
    singular = [tuple(_tidy_sign(e) for e in s) for s in singular]
    frame = Frame(
        system=system, param_kinds=tuple(p.kind for p in system.params), coords=group.coords,
        phi=group.phi, psi=group.psi, law=group.law.param_exprs(), inverse=group.inverse.param_exprs(),
        inverse_coords=tuple(_inverse_coords(group)),
        equations=tuple(sp.Eq(system.action_state[system.state.index(x)], v) for x, v in norm.items()),
        gamma=gamma, gamma_coords=gamma, gamma_inv=gamma_inv, gamma_inv_coords=gamma_inv,
        rho=rho, reduced=reduced, canonical_control=canon_u, reconstruct=reconstruct, reduce_delta=reduce_delta,
        singular=tuple(singular), domain=tuple(expand(d) for d in domain),
        invariance="", law_source=group.law_source, branches=len(branches), clusters=(system.name,),
        rotations=((0, tuple(expand(e) for e in chosen)),),
    )
    with step("the invariance check", ("cross_section",)):
        frame.invariance = _check_invariance(frame, group, rng, symbolic=not radicals.roots)
    return frame


def _coefficientwise(ideal: Ideal, state):
    """Reduction modulo state constraints of polynomials that also hold other symbols (deltas,
    controls): coefficient by coefficient, with the state's own basis. (Ideal.reduce_poly would
    compute a Groebner basis per set of other symbols, minutes for rotation-matrix states.)"""
    state = set(state)

    def reduce(p):
        p = sp.expand(p)
        extras = sorted(p.free_symbols - state, key=str)
        if not extras:
            return ideal.reduce_poly(p)
        return sp.expand(sum(ideal.reduce_poly(c) * sp.prod([s**k for s, k in zip(extras, powers)])
                             for powers, c in sp.Poly(p, *extras).terms()))
    return reduce


def _pick_rotation_branch(system, branches, phi_r, entries, radicals, pts, c, eq_text):
    """The one sign branch of the rotation's rows on which every where-condition holds."""
    if not system.where:
        c.add(("cross_section",), f"the cross-section equations ({eq_text}) fix the rotation up to the signs of "
              f"two of its rows: {len(branches)} solutions; expected one. Add one condition per normalized "
              f"vector under cross_section.where on a component it keeps (e.g. u_x > 0 and v_y > 0 for "
              f"u_y = u_z = v_z = 0)")
        c.raise_if_any()
    conds, masks = [], []
    for matrix in branches:
        sub = dict(zip(entries, matrix))
        moved = {x: e.xreplace(sub) for x, e in zip(system.state, phi_r)}
        values = [w.xreplace(moved) for w in system.where]  # simplified for the chosen branch only
        v = real_values(evaluate([radicals.expand_roots(e) for e in values], system.state, pts))
        conds.append(values)
        masks.append(np.all(v > 1e-12, axis=1))
    masks = np.array(masks)
    covered = masks.any(axis=0)
    full = [k for k in range(len(branches)) if covered.any() and masks[k][covered].all()]
    if len(full) != 1:
        what = "no solution satisfies them at any sampled state" if not covered.any() else (
            f"{len(full)} solutions satisfy them everywhere" if full else "they pick different solutions in "
            "different regions")
        c.add(("cross_section", "where"), f"the conditions under cross_section.where do not pick one solution of "
              f"({eq_text}): {what}; expected one condition per normalized vector on a component it keeps "
              f"(e.g. u_x > 0 and v_y > 0 for u_y = u_z = v_z = 0)")
        c.raise_if_any()
    k, = full
    return branches[k], [p for p in (radicals.positive_part(e) for e in conds[k]) if p is not None]


def _check_quaternion_linear(system: System, group: GroupModel, eqs, c: Collector):
    """Refuse, at once, a cross-section that does not fix each quaternion by linear equations.

    Equations linear in q and free of the other parameters (a quaternion-valued state moved by
    q * p, normalized) have one closed-form solution, and the rest (translations, ...) follow
    from it. Without at least three of them q is fixed only by quadratic equations (vectors
    moved by the rotation matrix R(q)): two solutions +-q and a Groebner basis that sympy does
    not reach within any reasonable budget (the Gram-Schmidt frame of two vectors ran past
    60 s), so such a spec is refused with a hint rather than left to time out.
    """
    for q in quaternion_groups(system.params):
        linear = _linear_quaternion_equations(group, q, eqs)
        if len(linear) < 3:
            name = system.params[q[0]].name[:-2]
            c.add(("cross_section", "normalize"), f"the cross-section fixes the quaternion {name} by "
                  f"{len(linear)} equation(s) linear in it, not 3 (the action moves vectors by its rotation "
                  f"matrix R({name}): the equations are quadratic in {name}, and cartan solves those in closed "
                  f"form, as the Gram-Schmidt frame of vectors, only when {name} is the group's only "
                  f"parameter); add the body's attitude as a quaternion-valued state p (kind: quaternion, "
                  f"moved by {name} * p) and normalize it to (1, 0, 0, 0), so that gamma is the inverse "
                  f"attitude, or split the group so that the rotation is solved on its own")
    c.raise_if_any()


def _check_section_point(system: System, c: Collector):
    """The normalized values must be able to satisfy the constraints: a constraint on normalized
    components only must hold at their values (else no state lies on the cross-section)."""
    norm = system.normalize
    for i, e in enumerate(system.constraints):
        if e.free_symbols and e.free_symbols <= set(norm) and sp.simplify(e.xreplace(norm)) != 0:
            values = ", ".join(f"{x.name} = {sp.sstr(norm[x])}" for x in system.state if x in e.free_symbols)
            c.add(("cross_section", "normalize"), f"the cross-section point ({values}) does not satisfy constraint "
                  f"{i} ({sp.sstr(e)} = 0); expected normalized values that a valid state can take")
    c.raise_if_any()


def _inverse_coords(group: GroupModel):
    """Coordinates of g^-1 in terms of the parameters of g (cos/sin for angles)."""
    back = {}
    for p, cs in zip(group.params, group.coords):
        if len(cs) == 2:
            back[cs[0]], back[cs[1]] = sp.cos(p.symbol), sp.sin(p.symbol)
        else:
            back[cs[0]] = p.symbol
    inv = group.inverse.apply({s: s for s in group.flat})
    return [sp.expand(inv[s].xreplace(back)) for cs in group.coords for s in cs]


def _pick_branch(system: System, group: GroupModel, branches, c: Collector, eq_text):
    """Keep the branch that satisfies positivity of positive parameters and the where-conditions."""
    conds = []
    for p, cs in zip(system.params, group.coords):
        if p.kind == "positive":
            conds.append(("positive", cs[0], f"{p.name} > 0"))
    for k, w in enumerate(system.where):
        conds.append(("where", w, f"where[{k}]"))
    if not conds:
        if len(branches) > 1:
            c.add(("cross_section",), f"the cross-section equations ({eq_text}) have {len(branches)} solutions; "
                  f"expected one. Add a condition under cross_section.where (e.g. a normalized component > 0) "
                  f"to pick a branch. Solutions: " + " | ".join(_branch_text(group, b) for b in branches))
            c.raise_if_any()
        return branches[0], []
    pts = group.state_sampler(group.rng, 400)
    masks, exprs_per_branch = [], []
    for b in branches:
        moved = group.act(b)
        values = []
        for kind, e, _ in conds:
            values.append(b[e] if kind == "positive" else e.xreplace(dict(zip(system.state, moved))))
        exprs_per_branch.append(values)
        v = real_values(evaluate(values, system.state, pts))
        masks.append(np.all(v > 1e-12, axis=1))
    masks = np.array(masks)
    covered = masks.any(axis=0)
    if not covered.any():
        c.add(("cross_section", "where"), f"no solution of the cross-section equations ({eq_text}) satisfies the "
              f"conditions ({', '.join(t for _, _, t in conds)}) at any sampled state")
        c.raise_if_any()
    full = [k for k in range(len(branches)) if masks[k][covered].all()]
    if len(full) == 1:
        k = full[0]
        return branches[k], [_positivity_form(e) for e in exprs_per_branch[k]]
    if not full:
        c.add(("cross_section", "where"), f"the conditions ({', '.join(t for _, _, t in conds)}) pick different "
              f"solutions of ({eq_text}) in different regions; expected conditions that hold for one branch "
              f"wherever any holds")
    else:
        c.add(("cross_section", "where"), f"{len(full)} solutions of ({eq_text}) satisfy the conditions; expected "
              f"one. Solutions: " + " | ".join(_branch_text(group, branches[k]) for k in full))
    c.raise_if_any()


def _positivity_form(e):
    """A simpler expression with the same sign: 1/a -> a, sqrt(a) -> a, positive factors dropped."""
    e = sp.simplify(e)
    while True:
        if isinstance(e, sp.Pow) and (e.exp == -1 or e.exp == sp.Rational(1, 2)):
            e = e.base
            continue
        coeff, rest = e.as_coeff_Mul()
        if coeff.is_positive and coeff != 1:
            e = rest
            continue
        return e


def _branch_text(group, b):
    return ", ".join(f"{p.name} = {sp.sstr(v)}" for p, v in zip(group.params, group.params_of(b)))


def _singular_set(group: GroupModel, gamma_c: dict, others) -> list[tuple]:
    """Where gamma (or what is derived from it) is undefined: zero denominators, atan2(0, 0).

    Each entry is a tuple of expressions that vanish together there.
    """
    out = []

    def add(conds):
        conds = tuple(_tidy_sign(e) for e in conds)
        if conds not in out:
            out.append(conds)

    for cs in group.coords:
        if len(cs) == 2:
            cn, cd = sp.fraction(sp.cancel(gamma_c[cs[0]]))
            sn, sd = sp.fraction(sp.cancel(gamma_c[cs[1]]))
            parts = [p for p in (cn, sn) if not p.is_number] if cd == sd else []
            if len(parts) == 2:
                add(parts)
    exprs = list(gamma_c.values()) + [e for group_ in others for e in group_]
    for e in exprs:
        _, den = sp.fraction(sp.cancel(sp.together(e)))
        if den.is_number:
            continue
        for base, _mult in sp.factor_list(den)[1]:
            if isinstance(base, sp.Pow) and base.exp.is_Rational and base.exp > 0:
                base = base.base
            if not base.is_number:
                add((base,))
    return out


def _tidy_sign(e):
    # -h_z = 0 reads better as h_z = 0.
    return -e if e.could_extract_minus_sign() else e


def gamma_parts(frame: Frame, inverse: bool = False, fmt=sp.sstr) -> list[str]:
    """gamma(x) (or its inverse) as printed parts, one per parameter, except that a quaternion
    solved as the quaternion of a rotation matrix R(x) is one part showing R(x) (``fmt(R)``
    gets the 3x3 sympy Matrix), not the four branches of Shepperd's formula."""
    exprs = frame.gamma_inv if inverse else frame.gamma
    rotations = dict(frame.rotations)
    parts, k = [], 0
    while k < len(exprs):
        if k in rotations:
            name = frame.system.params[k].name[:-2]
            what = "conjugate of the quaternion" if inverse else "quaternion (w >= 0)"
            parts.append(f"{name} = the {what} of R = {fmt(sp.Matrix(3, 3, list(rotations[k])))}")
            k += 4
        else:
            parts.append(fmt(exprs[k]))
            k += 1
    return parts


def matrix_text(m) -> str:
    """A sympy Matrix as [a, b; c, d] (rows separated by ;), anything else as sympy prints it."""
    if isinstance(m, sp.MatrixBase):
        return "[" + "; ".join(", ".join(sp.sstr(e) for e in m.row(i)) for i in range(m.rows)) + "]"
    return sp.sstr(m)


def singular_text(conds) -> str:
    return " and ".join(f"{sp.sstr(e)} = 0" for e in conds)


# --------------------------------------------------------------------------- float64 constants

FLOAT64_MAX = float(np.finfo(np.float64).max)  # 1.8e308
FLOAT64_TINY = float(np.finfo(np.float64).tiny)  # 2.2e-308, the smallest normal float64
# The frame's expressions that generated code computes, by the name people see them under.
FRAME_EXPRESSIONS = (("gamma", "gamma"), ("gamma_coords", "gamma"), ("gamma_inv", "gamma^-1"),
                     ("gamma_inv_coords", "gamma^-1"), ("rho", "rho"), ("phi", "the action"),
                     ("psi", "the action on controls"), ("law", "the group law"), ("inverse", "the inverse"),
                     ("inverse_coords", "the inverse"), ("canonical_control", "the canonical control"),
                     ("reconstruct", "reconstruct"), ("reduce_delta", "reduce_delta"), ("domain", "the domain"))


def _float64_problem(value) -> str | None:
    """Why the constant ``value`` cannot be computed in float64, or None."""
    if value.is_zero:
        return None
    if value.is_Rational:  # printed as p/q (Python ints, divided in float): each part and the quotient
        parts = [abs(value.p), value.q, sp.Abs(value)]
    else:
        try:
            parts = [abs(value.evalf(15, strict=True, maxn=400))]
        except (sp.core.evalf.PrecisionExhausted, ValueError, TypeError, ArithmeticError):
            return ", which cannot be evaluated to 15 significant digits"
    size = "" if value.is_Rational else f" (of size {sp.sstr(sp.Float(parts[-1], 3))})"
    if any(v > FLOAT64_MAX for v in parts):
        return f"{size}, larger than float64 holds ({FLOAT64_MAX:.3g}): the generated code would compute inf or NaN"
    if parts[-1] < FLOAT64_TINY:
        return (f"{size}, smaller than the smallest normal float64 ({FLOAT64_TINY:.3g}): the generated code would "
                f"round it to 0 or to fewer digits")
    return None


def check_constants(frame: Frame) -> None:
    """Refuse a frame with a constant that float64 cannot hold: every number of every expression
    the generated code computes (each rational, its numerator and denominator, and each other
    constant subexpression) must be of size at most 1.8e308 and, when not 0, at least 2.2e-308.
    The spec's own numbers are bounded (cartan.expressions), but solving can combine them into
    larger ones (x normalized to 10**99 under a scaling a**4 puts 10**396 into rho)."""
    c = frame.system.collector()
    seen = set()
    for attr, what in FRAME_EXPRESSIONS:
        for expr in getattr(frame, attr):
            for node in sp.preorder_traversal(sp.sympify(expr)):
                if not node.is_number or not (node.is_Rational or node.is_Float or node.args) or node in seen:
                    continue
                seen.add(node)
                problem = _float64_problem(node)
                if problem:
                    c.add(("cross_section",), f"the derived frame holds the constant {brief_text(node)}{problem} "
                          f"(in {what}: {brief_text(expr)}); expected a frame computable in float64: rescale the "
                          f"spec's numbers (units in which they are near 1)")
                    c.raise_if_any()


def brief_text(expr, limit: int = 120) -> str:
    """``expr`` for a message: numbers of more than 12 digits in scientific notation, cut to ``limit``."""
    expr = sp.sympify(expr)
    big = {r: sp.Float(r, 3) for r in expr.atoms(sp.Rational) if max(len(str(abs(r.p))), len(str(r.q))) > 12}
    text = sp.sstr(expr.xreplace(big) if big else expr)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_invariance(frame: Frame, group: GroupModel, rng, symbolic: bool = True) -> str:
    """rho(phi_g(x)) = rho(x): symbolically modulo the constraints, else (or if not ``symbolic``:
    rho with square roots of state polynomials, where the normal forms do not apply) numerically."""
    system = frame.system
    if symbolic:
        moved = dict(zip(system.state, group.phi))
        diffs = [r.xreplace(moved) - r for r in frame.rho]  # Ideal.is_zero expands after together
        ideal = Ideal(list(system.constraints) + list(group.circles), tuple(system.state) + group.flat)
        pending = [d for d in diffs if not ideal.is_zero(d)]
        if not pending:
            return "symbolic"
        why = "symbolic simplification was inconclusive"
    else:
        why = "rho has square roots, which the symbolic check does not reduce"
    xs = sample_states(frame, rng, 300)
    params = group.sample_params(rng, len(xs))
    pts = np.concatenate([xs, group.coords_numeric(params)], axis=1)
    ref = real_values(evaluate(list(frame.rho), system.state, xs))
    if symbolic:
        vals = real_values(evaluate(pending, tuple(system.state) + group.flat, pts))
    else:  # rho at the moved points: far cheaper than rho(phi_g(x)) substituted and evaluated
        moved_xs = real_values(evaluate(list(group.phi), tuple(system.state) + group.flat, pts))
        vals = real_values(evaluate(list(frame.rho), system.state, moved_xs)) - ref
    scale = 1 + np.nanmax(np.abs(ref)) if ref.size else 1
    err = float(np.nanmax(np.abs(vals))) if vals.size else 0.0
    if not np.isfinite(vals).all() or err > 1e-8 * scale:
        c = system.collector()
        c.add(("cross_section",), f"rho is not invariant: rho(phi_g(x)) differs from rho(x) by up to {err:.3g} "
              f"at sampled states (internal error or a non-unique frame)")
        c.raise_if_any()
    return f"numerical ({len(xs)} random states and group elements, max |error| {err:.1e}); {why}"


# --------------------------------------------------------------------------- sampling

def sample_states(frame: Frame, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random states on the constraint set, inside the frame's domain, away from the singular set."""
    system = frame.system
    sampler = _state_sampler(frame)
    checks = list(frame.gamma_coords) + list(frame.rho) + list(frame.gamma_inv_coords)
    out = []
    tries = 0
    while sum(len(o) for o in out) < n and tries < 50:
        tries += 1
        xs = sampler(rng, max(2 * n, 64))
        if not len(xs):
            continue
        for x in system.angles:  # the whole circle, seam included
            xs[:, system.state.index(x)] = rng.uniform(-np.pi, np.pi, len(xs))
        ok = np.ones(len(xs), dtype=bool)
        if frame.domain:
            d = real_values(evaluate(list(frame.domain), system.state, xs))
            ok &= np.all(d > 1e-3, axis=1)
        v = real_values(evaluate(checks, system.state, xs))
        ok &= np.all(np.isfinite(v), axis=1) & np.all(np.abs(v) < 1e6, axis=1)
        out.append(xs[ok])
    xs = np.concatenate(out) if out else np.zeros((0, len(system.state)))
    return xs[:n]


def _state_sampler(frame: Frame) -> Sampler:
    """The constraint-set sampler of a frame's system, built once (lambdifying costs ~10 ms)."""
    if getattr(frame, "_sampler", None) is None:
        frame._sampler = Sampler(frame.system.state, frame.system.constraints)
    return frame._sampler


# --------------------------------------------------------------------------- composites

def _solve_composite(system: System, rng) -> Frame:
    """Solve each independently acted-on part on its own and assemble the product frame."""
    cache: dict[str, Frame] = {}
    parts = []
    for lead in system.blocks:
        if lead.leader is not None:
            continue
        members = [lead] + [b for b in system.blocks if b.leader == lead.name]
        with block(lead.name, ("blocks", system.blocks.index(lead))):
            if len(members) == 1:
                key = str(lead.system.file)
                if key not in cache:
                    cache[key] = solve_frame(lead.system, rng)
                parts.append(_rename(cache[key], lead.rename, lead.name))
            else:
                parts.append(solve_frame(_cluster_system(system, members), rng))
    return _assemble(system, parts)


def _cluster_system(system: System, members) -> System:
    states = [s for b in members for s in (b.rename[x] for x in b.system.state)]
    controls = [s for b in members for s in (b.rename[u] for u in b.system.control)]
    params = [p for p in system.params if p.symbol in {members[0].rename.get(q.symbol) for q in members[0].system.params}]
    si = [system.state.index(s) for s in states]
    ui = [system.control.index(u) for u in controls]
    law = None
    if system.law is not None:
        law = tuple(system.law[system.params.index(p)] for p in params)
    sset = set(states)
    return replace(
        system, name="+".join(b.name for b in members), state=tuple(states), control=tuple(controls),
        params=tuple(params), constraints=tuple(e for e in system.constraints if e.free_symbols <= sset),
        action_state=tuple(system.action_state[i] for i in si), action_control=tuple(system.action_control[i] for i in ui),
        law=law, normalize={s: v for s, v in system.normalize.items() if s in sset},
        where=tuple(w for w in system.where if w.free_symbols <= sset), blocks=(),
        angles=tuple(a for a in system.angles if a in sset),
    )


def _rename(frame: Frame, rename: dict, prefix: str) -> Frame:
    """The frame of a block: every symbol renamed <block>_<name> (states, parameters, their
    solver coordinates, law symbols and delta symbols alike)."""
    sys_ = frame.system
    new_params = tuple(Param(rename[p.symbol].name, p.kind, rename[p.symbol]) for p in sys_.params)
    ren = dict(rename)
    ren.update({delta_symbol(x): delta_symbol(rename[x]) for x in sys_.state})
    for old, new in zip(frame.coords, coordinate_symbols(new_params)):
        ren.update(zip(old, new))
    # The law is in law symbols only: renamed on its own, so no law name can meet a state name.
    law_ren = {old: new for g_old, g_new in zip(law_symbols(sys_.params), law_symbols(new_params))
               for old, new in zip(g_old, g_new)}

    def r(exprs, table=ren):
        return tuple(sp.sympify(e).xreplace(table) for e in exprs)

    new_system = replace(sys_, state=r(sys_.state), control=r(sys_.control), params=new_params, blocks=(),
                         angles=r(sys_.angles))
    return replace(
        frame, system=new_system, coords=tuple(r(cs) for cs in frame.coords), phi=r(frame.phi), psi=r(frame.psi),
        law=r(frame.law, law_ren), inverse=r(frame.inverse), inverse_coords=r(frame.inverse_coords),
        equations=r(frame.equations), gamma=r(frame.gamma), gamma_coords=r(frame.gamma_coords),
        gamma_inv=r(frame.gamma_inv), gamma_inv_coords=r(frame.gamma_inv_coords), rho=r(frame.rho),
        reduced=r(frame.reduced), canonical_control=r(frame.canonical_control), reconstruct=r(frame.reconstruct),
        reduce_delta=r(frame.reduce_delta), singular=tuple(r(t) for t in frame.singular),
        domain=r(frame.domain), clusters=(prefix,), rotations=tuple((k, r(m)) for k, m in frame.rotations),
    )


def _assemble(system: System, parts) -> Frame:
    """Concatenate the parts' frames in the composite's state, control and parameter order."""
    def by(key_syms, part_attr, part_keys):
        table = {}
        for f in parts:
            table.update(zip(part_keys(f), getattr(f, part_attr)))
        return tuple(table[k] for k in key_syms)

    state_of = lambda f: f.system.state
    params = [p.symbol for p in system.params]
    param_of = lambda f: [p.symbol for p in f.system.params]
    coord_of = lambda f: [s for cs in f.coords for s in cs]
    coords_order = []
    coords = []
    for p in system.params:
        for f in parts:
            if p.symbol in param_of(f):
                cs = f.coords[param_of(f).index(p.symbol)]
                coords.append(cs)
                coords_order += list(cs)
    reduced = [x for x in system.state if any(x in f.reduced for f in parts)]
    law_out = []
    g1, g2 = law_symbols(system.params)
    for p in system.params:
        for f in parts:
            if p.symbol in param_of(f):
                law_out.append(f.law[param_of(f).index(p.symbol)])
    return Frame(
        system=system, param_kinds=tuple(p.kind for p in system.params), coords=tuple(coords),
        phi=by(system.state, "phi", state_of), psi=by(system.control, "psi", lambda f: f.system.control),
        law=tuple(law_out), inverse=by(params, "inverse", param_of),
        inverse_coords=by(coords_order, "inverse_coords", coord_of),
        equations=tuple(e for f in parts for e in f.equations),
        gamma=by(params, "gamma", param_of), gamma_coords=by(coords_order, "gamma_coords", coord_of),
        gamma_inv=by(params, "gamma_inv", param_of), gamma_inv_coords=by(coords_order, "gamma_inv_coords", coord_of),
        rho=by(reduced, "rho", lambda f: f.reduced), reduced=tuple(reduced),
        canonical_control=by(system.control, "canonical_control", lambda f: f.system.control),
        reconstruct=by(system.state, "reconstruct", state_of), reduce_delta=by(system.state, "reduce_delta", state_of),
        singular=tuple(t for f in parts for t in f.singular), domain=tuple(d for f in parts for d in f.domain),
        invariance=_combined_invariance(parts), law_source=_combined(parts, "law_source"),
        branches=max(f.branches for f in parts), clusters=tuple(n for f in parts for n in f.clusters),
        rotations=tuple((params.index(f.system.params[k].symbol), m) for f in parts for k, m in f.rotations),
    )


def _combined(parts, attr):
    values = sorted({getattr(f, attr) for f in parts})
    return values[0] if len(values) == 1 else "/".join(values)


def _combined_invariance(parts):
    kinds = {f.invariance.split(" ")[0] for f in parts}
    if kinds == {"symbolic"}:
        return "symbolic"
    return "; ".join(f"{f.clusters[0]}: {f.invariance}" for f in parts)
