"""Angle-valued state components: solved on their (cos, sin) pair, read back with atan2.

A state ``theta`` declared ``{name: theta, kind: angle}`` is the same state as theta + 2 pi. The
solver never sees it: :func:`lift` replaces it by a pair (c, s) = (cos theta, sin theta) on the
circle c^2 + s^2 = 1, its action theta + L(g) by the rotation of the pair by L(g), and cos/sin
of it elsewhere by c and s. :func:`lower` turns the frame of the lifted system back into one of
the spec's own states: every expression in cos(theta), sin(theta); angle outputs (phi, rho) read
off with atan2, so single-valued in (-pi, pi]; angle deltas wrapped to (-pi, pi].
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import sympy as sp

from .spec import System


@dataclass(frozen=True)
class Pair:
    angle: sp.Symbol  # the spec's state
    c: sp.Dummy  # cos(angle) in the lifted system
    s: sp.Dummy  # sin(angle)


def wrap(e):
    """e modulo 2 pi, in (-pi, pi]."""
    return sp.atan2(sp.sin(e), sp.cos(e))


def lift(system: System) -> tuple[System, tuple]:
    """The system with each angle state replaced by its (cos, sin) pair; SpecError on misuse."""
    pairs = tuple(Pair(a, sp.Dummy(f"cos_{a.name}", real=True), sp.Dummy(f"sin_{a.name}", real=True))
                  for a in system.angles)
    trig = {}
    for p in pairs:
        trig.update({sp.cos(p.angle): p.c, sp.sin(p.angle): p.s})
    angles = set(system.angles)
    turns = [p.symbol for p in system.params if p.kind == "angle"]
    c = system.collector()

    def periodic(e, path, what):
        out = sp.expand(sp.expand_trig(e)).xreplace(trig)
        bare = sorted(a.name for a in angles if out.has(a))
        if bare:
            c.add(path, f"the angle state(s) {', '.join(bare)} may appear {what} only inside cos() and sin() "
                        f"(an angle and the angle + 2 pi are the same state), found {sp.sstr(e)}")
        return out

    state, action = [], []
    by_state = dict(zip(system.state, system.action_state))
    for x in system.state:
        pair = next((p for p in pairs if p.angle == x), None)
        image = by_state[x]
        if pair is None:
            state.append(x)
            action.append(periodic(image, ("action", "state", x.name), "in the action"))
            continue
        shift = sp.expand(image - x)
        if not _is_rotation(shift, turns):
            c.add(("action", "state", x.name), f"the action on the angle state {x.name} must be {x.name} plus a sum "
                  f"of angle parameters with integer coefficients ({x.name} + alpha, {x.name} - 2*alpha: a rotation "
                  f"of the circle depending on no state), found {sp.sstr(image)}")
            continue
        state += [pair.c, pair.s]
        action += [pair.c * sp.cos(shift) - pair.s * sp.sin(shift), pair.s * sp.cos(shift) + pair.c * sp.sin(shift)]
    constraints = [periodic(e, ("constraints", i), "in a constraint") for i, e in enumerate(system.constraints)]
    where = [periodic(e, ("cross_section", "where", i), "in a condition") for i, e in enumerate(system.where)]
    c.raise_if_any()
    normalize = {}
    for x, v in system.normalize.items():
        pair = next((p for p in pairs if p.angle == x), None)
        normalize.update({x: v} if pair is None else {pair.c: sp.cos(v), pair.s: sp.sin(v)})
    lifted = replace(system, state=tuple(state), action_state=tuple(action), normalize=normalize, where=tuple(where),
                     constraints=tuple(constraints) + tuple(p.c ** 2 + p.s ** 2 - 1 for p in pairs), angles=())
    return lifted, pairs


def lower(frame, system: System, pairs, delta_symbol):
    """The frame of ``lift(system)`` as a frame of ``system`` (see the module docstring)."""
    to_angles = {}
    for p in pairs:
        to_angles.update({p.c: sp.cos(p.angle), p.s: sp.sin(p.angle)})
    pair_of = {p.angle: p for p in pairs}
    lifted = frame.system
    at = {x: i for i, x in enumerate(lifted.state)}

    def angle_back(e):
        return sp.sympify(e).xreplace(to_angles)

    def per_state(values, names):
        """One expression per spec state found among ``names`` (lifted states): an angle's is
        atan2 of its pair's."""
        table = dict(zip(names, values))
        out = []
        for x in system.state:
            if x in pair_of and pair_of[x].c in table:
                out.append(angle_back(sp.atan2(table[pair_of[x].s], table[pair_of[x].c])))
            elif x in table:
                out.append(angle_back(table[x]))
        return tuple(out)

    reduced = tuple(x for x in system.state if x not in system.normalize)
    canon = {**lifted.normalize, **dict(zip(frame.reduced, frame.rho))}

    def deltas(exprs, base):
        """Spec-state increments from lifted ones: an angle's increment d moves its pair's point
        base by the rotation d; the angle's own increment comes back wrapped."""
        sub = {}
        for p in pairs:
            d, bc, bs = delta_symbol(p.angle), base(p.c), base(p.s)
            sub[delta_symbol(p.c)] = bc * sp.cos(d) - bs * sp.sin(d) - bc
            sub[delta_symbol(p.s)] = bs * sp.cos(d) + bc * sp.sin(d) - bs
        table = dict(zip(lifted.state, exprs))
        return tuple(wrap(delta_symbol(x)) if x in pair_of else angle_back(table[x].xreplace(sub))
                     for x in system.state)

    singular = tuple(conds for conds in (tuple(angle_back(e) for e in t) for t in frame.singular)
                     if not any({sp.cos(a), sp.sin(a)} <= set(conds) for a in pair_of))
    return replace(
        frame, system=system,
        phi=per_state(frame.phi, lifted.state),
        equations=tuple(sp.Eq(system.action_state[system.state.index(x)], v) for x, v in system.normalize.items()),
        gamma=tuple(angle_back(e) for e in frame.gamma), gamma_coords=tuple(angle_back(e) for e in frame.gamma_coords),
        gamma_inv=tuple(angle_back(e) for e in frame.gamma_inv),
        gamma_inv_coords=tuple(angle_back(e) for e in frame.gamma_inv_coords),
        rho=per_state(frame.rho, frame.reduced), reduced=reduced,
        canonical_control=tuple(angle_back(e) for e in frame.canonical_control),
        reconstruct=deltas(frame.reconstruct, lambda s: canon[s]),
        reduce_delta=deltas(frame.reduce_delta, lambda s: s),
        singular=singular, domain=tuple(angle_back(e) for e in frame.domain),
    )



def _is_rotation(shift, turns) -> bool:
    """shift = k_1 alpha_1 + ... + k_n alpha_n with integers k and angle parameters alpha."""
    if not shift.free_symbols <= set(turns) or not shift.is_polynomial(*turns):
        return False
    if not turns:
        return shift == 0
    poly = sp.Poly(shift, *turns)
    return poly.total_degree() <= 1 and poly.coeff_monomial(1) == 0 and all(k.is_Integer for k in poly.coeffs())
