"""Real parameters that act through exp(), cosh() and sinh(): solved on P = exp(s) > 0.

A scaling written exp(s) (x -> exp(s) x) or a boost written with cosh(b), sinh(b) is not
rational in its parameter, but it is in P = exp(s): exp(k s) = P**k, cosh(s) = (P + 1/P)/2,
sinh(s) = (P - 1/P)/2. P is the rational coordinate of the branch c > 0 of the hyperbola
c**2 - s**2 = 1 (P = c + s, as (c, s) = (cos, sin) is the coordinate of an angle), and a
positive parameter of the existing kind. :func:`lift` replaces every real parameter that the
action (and a stated law) uses only this way by such a P; :func:`lower` reads the solved frame
back with s = log(P), which is single-valued. A real parameter used both inside exp() and
outside is left alone (and refused by the group layer as not rational).
"""

from __future__ import annotations

from dataclasses import replace

import sympy as sp

from .spec import Param, System, law_symbols

HYPERBOLIC = (sp.cosh, sp.sinh)


def _as_exp(e):
    """cosh and sinh written with exp()."""
    return e.replace(lambda n: isinstance(n, HYPERBOLIC), lambda n: n.rewrite(sp.exp))


def _in_p(e, table):
    """e with each lifted s replaced by log(P): exp(k s + a) becomes P**k exp(a)."""
    return sp.expand(sp.powsimp(_as_exp(e).xreplace(table)), power_exp=True, power_base=False, mul=False,
                     multinomial=False, log=False)


def exponential_params(system: System) -> tuple:
    """The real parameters used, in the action and a stated law, only inside exp/cosh/sinh."""
    out = []
    exprs = system.action_state + system.action_control
    for p in system.params:
        if p.kind != "real" or not any(_inside_exp(e, p.symbol) for e in exprs):
            continue
        big_p = sp.Dummy(p.name, positive=True)
        if all(_in_p(e, {p.symbol: sp.log(big_p)}).is_rational_function(big_p) for e in exprs):
            out.append(p)
    return tuple(out)


def _inside_exp(e, s) -> bool:
    return any(isinstance(n, (sp.exp,) + HYPERBOLIC) and n.has(s) for n in sp.preorder_traversal(e))


def lift(system: System, lifted_params) -> System:
    """The system with each parameter s of ``lifted_params`` replaced by a positive P = exp(s)."""
    # Named exp(s) in the lifted system, so that its messages read right ("exp(s)=1" at the identity).
    new = {p: Param(f"exp({p.name})", "positive", sp.Symbol(f"exp({p.name})", positive=True)) for p in lifted_params}
    table = {p.symbol: sp.log(q.symbol) for p, q in new.items()}
    params = tuple(new.get(p, p) for p in system.params)
    law = None
    if system.law is not None:
        (a1, a2), (b1, b2) = law_symbols(system.params), law_symbols(params)
        law_table = {}
        for p, x1, x2, y1, y2 in zip(system.params, a1, a2, b1, b2):
            law_table.update({x1: sp.log(y1), x2: sp.log(y2)} if p in new else {x1: y1, x2: y2})
        law = tuple(_in_p(sp.exp(e) if p in new else e, law_table) for p, e in zip(system.params, system.law))
    return replace(system, params=params, law=law,
                   action_state=tuple(_in_p(e, table) for e in system.action_state),
                   action_control=tuple(_in_p(e, table) for e in system.action_control))


def lower(frame, system: System):
    """The frame of ``lift(system, ...)`` in the spec's own parameters (s = log P)."""
    lifted = frame.system
    k1, k2 = law_symbols(lifted.params)
    s1, s2 = law_symbols(system.params)
    back = {}  # lifted symbol -> its value in the spec's parameters
    logs = []  # positions whose values are log P
    for i, (p, q) in enumerate(zip(system.params, lifted.params)):
        if q.kind == "positive" and p.kind == "real":
            back.update({q.symbol: sp.exp(p.symbol), k1[i]: sp.exp(s1[i]), k2[i]: sp.exp(s2[i])})
            logs.append(i)
        else:
            back.update({q.symbol: p.symbol, k1[i]: s1[i], k2[i]: s2[i]})

    def params_form(values):
        return tuple(sp.log(sp.powsimp(sp.together(sp.expand(v.xreplace(back)), deep=True))) if i in logs else sp.sympify(v).xreplace(back)
                     for i, v in enumerate(values))

    coords = tuple((p.symbol,) if i in logs else cs for i, (p, cs) in enumerate(zip(system.params, frame.coords)))
    coord_back = {frame.coords[i][0]: sp.exp(system.params[i].symbol) for i in logs}
    flat_coords = [c for cs in frame.coords for c in cs]
    logs_flat = {flat_coords.index(frame.coords[i][0]) for i in logs}

    def coords_form(values):
        return tuple(sp.log(sp.expand(v.xreplace(coord_back))) if k in logs_flat else v.xreplace(coord_back)
                     for k, v in enumerate(values))

    gamma, gamma_inv = params_form(frame.gamma), params_form(frame.gamma_inv)
    return replace(
        frame, system=system, param_kinds=tuple(p.kind for p in system.params), coords=coords,
        phi=tuple(_readable(e.xreplace(coord_back)) for e in frame.phi),
        psi=tuple(_readable(e.xreplace(coord_back)) for e in frame.psi),
        law=params_form(frame.law), inverse=params_form(frame.inverse),
        inverse_coords=coords_form(frame.inverse_coords),
        equations=tuple(sp.Eq(system.action_state[system.state.index(x)], v) for x, v in system.normalize.items()),
        gamma=gamma, gamma_coords=coords_form(frame.gamma_coords),
        gamma_inv=gamma_inv, gamma_inv_coords=coords_form(frame.gamma_inv_coords),
    )


def _readable(e):
    """e, or e with exp() written as cosh + sinh where that is shorter (a boost reads as one)."""
    hyperbolic = sp.expand(e.replace(lambda n: isinstance(n, sp.exp), lambda n: sp.cosh(n.args[0]) + sp.sinh(n.args[0])))
    return hyperbolic if sp.count_ops(hyperbolic) < sp.count_ops(e) else e
