"""The naive sympy route to a moving frame, for comparison with ``cartan derive``.

Run as a subprocess (``python benchmarks/naive.py SPEC [--blocks]``) so that the caller can kill
it at a timeout. It prints one JSON object per line as it goes, so a timeout still tells how far
it got:

    {"stage": "solve", "seconds": ..., "branches": k}
    {"stage": "simplify", "seconds": ...}                  # solve + simplify, cumulative
    {"stage": "check", ...}                                # numerical comparison with cartan

What "naive" means here (what a user without cartan would type):

* the unknowns are the group parameters as declared, angles included: ``theta`` is a real
  unknown appearing through ``cos(theta)`` and ``sin(theta)`` (not a (c, s) pair);
* ``sympy.solve(phi^a_g(x) - c, params, dict=True)`` on the cross-section equations, with no
  knowledge of the state's constraints (``h_y**2 + h_z**2 = 1``) -- sympy has no way to be told
  them for a solve in the parameters;
* then ``sympy.simplify`` of every gamma component of every branch, and of
  rho = phi^b_{gamma(x)}(x) (the non-normalized components of the action at gamma), simplified.

``--blocks`` solves a composite spec block by block (each distinct sub-spec once, as cartan
does) and sums the times; without it the composite's full equations go to one ``solve`` call.

The check (not timed) derives the spec with cartan, samples valid states from it (on the
constraint set, away from the singular set) and compares each naive branch's gamma (angles
modulo 2 pi) and rho with cartan's, and also evaluates the cross-section residual
phi^a_{gamma(x)}(x) - c of each branch.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import sympy as sp

from cartan import spec as cspec


def emit(**kw):
    print(json.dumps(kw), flush=True)


def naive_frame(system):
    """sympy.solve + simplify on one (atomic or composite) system; returns branches as dicts."""
    eqs = [system.action_state[system.state.index(x)] - v for x, v in system.normalize.items()]
    unknowns = [p.symbol for p in system.params]
    sols = sp.solve(eqs, unknowns, dict=True)
    return eqs, unknowns, sols


def simplify_branches(system, sols):
    params = [p.symbol for p in system.params]
    reduced_idx = [i for i, x in enumerate(system.state) if x not in system.normalize]
    out = []
    for b in sols:
        gamma = [sp.simplify(b.get(p, p)) for p in params]
        sub = dict(zip(params, gamma))
        rho = [sp.simplify(system.action_state[i].xreplace(sub)) for i in reduced_idx]
        out.append((gamma, rho))
    return out


def _features(exprs):
    atans = [a for e in exprs for a in e.atoms(sp.atan)]
    sqrts = [a for e in exprs for a in e.atoms(sp.Pow) if a.exp == sp.Rational(1, 2)]
    dens = set()
    for a in atans:
        d = sp.denom(sp.together(a.args[0]))
        if d != 1:
            dens.add(sp.sstr(d))
    return {"atan_half_angle": bool(atans), "sqrt": bool(sqrts), "atan_denominators": sorted(dens)}


def check(path, system, branches, n=2000, seed=0):
    """Compare naive branches with cartan's frame at random valid states."""
    import cartan

    d = cartan.derive(path, seed=seed)
    f = d.frame
    rng = np.random.default_rng(seed + 1)
    pts = d.sample_states(rng, n)
    state = system.state
    kinds = [p.kind for p in system.params]
    # cartan's symbols are the same objects (same names and assumptions) as the naive system's.
    ref_g = np.stack([np.broadcast_to(np.asarray(sp.lambdify(state, e, "numpy")(*pts.T), float), (n,))
                      for e in f.gamma], axis=1)
    ref_r = (np.stack([np.broadcast_to(np.asarray(sp.lambdify(state, e, "numpy")(*pts.T), float), (n,))
                       for e in f.rho], axis=1) if f.rho else np.zeros((n, 0)))
    norm = list(system.normalize.items())
    params = [p.symbol for p in system.params]
    results = []
    with np.errstate(all="ignore"):
        for gamma, rho in branches:
            g = np.stack([np.broadcast_to(np.asarray(sp.lambdify(state, e, "numpy")(*pts.T), dtype=complex), (n,))
                          for e in gamma], axis=1)
            finite = np.all(np.isfinite(g), axis=1) & np.all(np.abs(g.imag) < 1e-9, axis=1)
            g = g.real
            diff = np.abs(g - ref_g)
            for k, kind in enumerate(kinds):
                if kind == "angle":
                    diff[:, k] = np.abs(np.angle(np.exp(1j * (g[:, k] - ref_g[:, k]))))
            gamma_ok = finite & np.all(diff < 1e-6 * (1 + np.abs(ref_g)), axis=1)
            # cross-section residual phi^a_{gamma(x)}(x) - c, evaluated numerically
            res = np.zeros(n)
            for x, v in norm:
                e = system.action_state[state.index(x)]
                fn = sp.lambdify(list(params) + list(state), e - v, "numpy")
                val = np.asarray(fn(*g.T, *pts.T), float)
                res = np.maximum(res, np.abs(np.broadcast_to(val, (n,))))
            valid = finite & (res < 1e-8)
            if rho:
                r = np.stack([np.broadcast_to(np.asarray(sp.lambdify(state, e, "numpy")(*pts.T), dtype=complex),
                                              (n,)) for e in rho], axis=1)
                rho_ok = np.all(np.isfinite(r), axis=1) & np.all(np.abs(r - ref_r) < 1e-6 * (1 + np.abs(ref_r)), axis=1)
            else:
                rho_ok = np.ones(n, bool)
            results.append({
                "valid_frac": float(valid.mean()),       # solves the cross-section equations
                "gamma_match_frac": float(gamma_ok.mean()),  # equals cartan's gamma
                "rho_match_frac": float(rho_ok.mean()),
                **_features(gamma),
            })
    matching = [k for k, r in enumerate(results) if r["gamma_match_frac"] > 0.999 and r["rho_match_frac"] > 0.999]
    emit(stage="check", branches=len(branches), cartan_branches=f.branches, per_branch=results,
         matching_branches=matching,
         right_single_branch=(len(branches) == 1 and len(matching) == 1),
         gamma_text=[[sp.sstr(e) for e in gm] for gm, _ in branches][:4])


def main(argv):
    path = argv[0]
    blocks = "--blocks" in argv
    system = cspec.load(path)
    t0 = time.perf_counter()
    if blocks and system.blocks:
        # one naive solve per distinct sub-spec (cartan also solves a reused spec once)
        seen, parts = {}, []
        for b in system.blocks:
            key = b.system.file
            if key in seen:
                continue
            seen[key] = b
            parts.append(b.system)
        n_br, solved = 1, []
        for sub in parts:
            _, _, sols = naive_frame(sub)
            n_br *= max(len(sols), 1)
            solved.append((sub, sols))
        emit(stage="solve", seconds=time.perf_counter() - t0, branches=n_br,
             per_block={s.name: len(sols) for s, sols in solved})
        for sub, sols in solved:
            simplify_branches(sub, sols)
        emit(stage="simplify", seconds=time.perf_counter() - t0)
        return  # the per-block route's branches are the atomic specs' branches (checked there)
    _, _, sols = naive_frame(system)
    emit(stage="solve", seconds=time.perf_counter() - t0, branches=len(sols))
    branches = simplify_branches(system, sols)
    emit(stage="simplify", seconds=time.perf_counter() - t0)
    check(path, system, branches)


if __name__ == "__main__":
    main(sys.argv[1:])
