"""Regression against the closed forms printed in the paper (Sonmez, Junnarkar, Arcak 2024):
Example 1 (the car), the Reacher section, and the two-car Parking scene.

Every expected value here is written out by hand from the paper; test states are built here
(on the constraint sets h_y^2 + h_z^2 = 1, x1^2 + x3^2 = 1, x2^2 + x4^2 = 1) without cartan.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import sympy

from conftest import (
    BACKENDS,
    GEN_DIR,
    Backend,
    assert_close,
    derive,
    load_generated,
    scale_of,
    spec_path,
)

per_backend = pytest.mark.parametrize("backend", BACKENDS)
TOL = 1e-10


def rot(theta):
    """R_theta as (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def matvec(m, v):
    return np.einsum("...ij,...j->...i", m, v)


# ==============================================================================================
# Example 1: the car
# ==============================================================================================
CAR_STATE = ("y", "z", "v_y", "v_z", "h_y", "h_z")
CAR_PARAMS = ("ty", "tz", "theta")


def car_states(rng, n):
    heading = rng.uniform(-np.pi, np.pi, n)
    # include headings where a half-angle formula would be singular or branch (h_z = 0)
    special = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2, 3 * np.pi / 4, -np.pi + 1e-3])
    heading[: len(special)] = special[:n]
    y, z = 5 * rng.standard_normal((2, n))
    vy, vz = 3 * rng.standard_normal((2, n))
    return np.stack([y, z, vy, vz, np.cos(heading), np.sin(heading)], -1)


def car_gamma(x, atan2=np.arctan2):
    y, z, vy, vz, hy, hz = (x[..., i] for i in range(6))
    return [-y * hy - z * hz, y * hz - z * hy, atan2(-hz, hy)]


def car_gamma_inv(x, atan2=np.arctan2):
    y, z, vy, vz, hy, hz = (x[..., i] for i in range(6))
    return [y, z, atan2(hz, hy)]


def car_rho(x):
    y, z, vy, vz, hy, hz = (x[..., i] for i in range(6))
    return [hy * vy + hz * vz, -hz * vy + hy * vz]


def car_phi(g, x):
    """The paper's phi: blockdiag(R, R, R) x + (ty, tz, 0, 0, 0, 0)."""
    r = rot(g[..., 2])
    pos = matvec(r, x[..., 0:2]) + g[..., 0:2]
    return np.concatenate([pos, matvec(r, x[..., 2:4]), matvec(r, x[..., 4:6])], -1)


CAR_ANGLES = np.array([False, False, True])


def test_car_layout():
    for backend in BACKENDS:
        mod = load_generated("car", backend)
        assert tuple(mod.STATE_NAMES) == CAR_STATE
        assert tuple(mod.PARAM_NAMES) == CAR_PARAMS
        assert tuple(mod.PARAM_KINDS) == ("real", "real", "angle")
        assert tuple(mod.REDUCED_NAMES) == ("v_y", "v_z")
        assert len(mod.CONTROL_NAMES) == 2


@per_backend
def test_car_closed_forms(backend):
    rng = np.random.default_rng(2024)
    x = car_states(rng, 200)
    B = Backend("car", backend)
    sc = scale_of(x)
    assert_close(B("gamma", x), np.stack(car_gamma(x), -1), scale=sc, tol=TOL,
                 angle_mask=CAR_ANGLES, what="car gamma vs paper")
    assert_close(B("gamma_inv", x), np.stack(car_gamma_inv(x), -1), scale=sc, tol=TOL,
                 angle_mask=CAR_ANGLES, what="car gamma^-1 vs paper")
    assert_close(B("rho", x), np.stack(car_rho(x), -1), scale=sc, tol=TOL,
                 what="car rho vs paper")
    # the paper's cross-section c = (0, 0, 1, 0) on (y, z, h_y, h_z)
    moved = B("phi", B("gamma", x), x)
    assert_close(moved[:, [0, 1, 4, 5]], np.broadcast_to([0.0, 0, 1, 0], (len(x), 4)),
                 scale=sc, tol=TOL, what="car phi_gamma(x)(x) on the cross-section")


@per_backend
def test_car_action_and_law(backend):
    rng = np.random.default_rng(7)
    x = car_states(rng, 50)
    g1 = np.stack([*(4 * rng.standard_normal((2, 50))), rng.uniform(-np.pi, np.pi, 50)], -1)
    g2 = np.stack([*(4 * rng.standard_normal((2, 50))), rng.uniform(-np.pi, np.pi, 50)], -1)
    B = Backend("car", backend)
    sc = scale_of(x, g1, g2)
    assert_close(B("phi", g1, x), car_phi(g1, x), scale=sc, what="car phi vs paper")
    u = rng.standard_normal((50, 2))
    assert_close(B("psi", g1, u), u, scale=sc, what="car psi is the identity")
    # SE(2): (t1, th1) * (t2, th2) = (t1 + R(th1) t2, th1 + th2)
    want = np.concatenate([g1[:, :2] + matvec(rot(g1[:, 2]), g2[:, :2]),
                           (g1[:, 2] + g2[:, 2])[:, None]], -1)
    assert_close(car_phi(want, x), car_phi(g1, car_phi(g2, x)), scale=sc,
                 what="(test's own SE(2) law)")
    assert_close(B("compose", g1, g2), want, scale=sc, angle_mask=CAR_ANGLES,
                 what="car compose vs SE(2) law")
    inv = np.concatenate([-matvec(rot(-g1[:, 2]), g1[:, :2]), -g1[:, 2:]], -1)
    assert_close(B("inverse", g1), inv, scale=sc, angle_mask=CAR_ANGLES,
                 what="car inverse vs SE(2) inverse")


# ==============================================================================================
# Reacher
# ==============================================================================================
REACHER_STATE = tuple(f"x{i}" for i in range(1, 12))
REACHER_ANGLES = np.array([True, False, False, False])


def reacher_states(rng, n, x11_zero=False):
    q1, q2 = rng.uniform(-np.pi, np.pi, (2, n))
    q1[:4] = [0.0, np.pi, np.pi / 2, -np.pi / 2][: min(4, n)]
    x5, x6 = 0.2 * rng.standard_normal((2, n))
    x7, x8 = 5 * rng.standard_normal((2, n))
    x9, x10 = 0.3 * rng.standard_normal((2, n))
    x11 = np.zeros(n) if x11_zero else rng.standard_normal(n)
    return np.stack([np.cos(q1), np.cos(q2), np.sin(q1), np.sin(q2), x5, x6, x7, x8, x9, x10,
                     x11], -1)


def reacher_cols(x):
    return (None,) + tuple(x[..., i] for i in range(11))  # 1-based: c[1] = x1


def reacher_gamma(x, atan2=np.arctan2):
    c = reacher_cols(x)
    return [atan2(-c[3], c[1]), -c[5], -c[6], -c[11]]


def reacher_gamma_inv(x, atan2=np.arctan2):
    c = reacher_cols(x)
    return [atan2(c[3], c[1]), c[1] * c[5] + c[3] * c[6], -c[3] * c[5] + c[1] * c[6], c[11]]


def reacher_rho(x):
    c = reacher_cols(x)
    return [c[2], c[4], c[7], c[8],
            c[1] * (c[9] + c[5]) + c[3] * (c[10] + c[6]),
            -c[3] * (c[9] + c[5]) + c[1] * (c[10] + c[6])]


def reacher_phi(g, x):
    """The paper's phi_g(x), row by row."""
    th, d1, d2, d3 = (g[..., i] for i in range(4))
    c = reacher_cols(x)
    ct, st = np.cos(th), np.sin(th)
    return np.stack([
        ct * c[1] - st * c[3],
        c[2],
        st * c[1] + ct * c[3],
        c[4],
        ct * (c[5] + d1) - st * (c[6] + d2),
        st * (c[5] + d1) + ct * (c[6] + d2),
        c[7],
        c[8],
        ct * (c[9] - d1) - st * (c[10] - d2),
        st * (c[9] - d1) + ct * (c[10] - d2),
        c[11] + d3,
    ], -1)


def reacher_group(rng, n):
    return np.stack([rng.uniform(-np.pi, np.pi, n), *rng.standard_normal((3, n))], -1)


def test_reacher_layout():
    spec_path("reacher")
    for backend in BACKENDS:
        mod = load_generated("reacher", backend)
        assert tuple(mod.STATE_NAMES) == REACHER_STATE
        assert tuple(mod.PARAM_NAMES) == ("theta", "d1", "d2", "d3")
        assert tuple(mod.PARAM_KINDS) == ("angle", "real", "real", "real")
        assert tuple(mod.REDUCED_NAMES) == ("x2", "x4", "x7", "x8", "x9", "x10")


@per_backend
@pytest.mark.parametrize("x11_zero", [False, True], ids=["x11_random", "x11_zero"])
def test_reacher_closed_forms(backend, x11_zero):
    spec_path("reacher")
    rng = np.random.default_rng(11)
    x = reacher_states(rng, 200, x11_zero)
    B = Backend("reacher", backend)
    sc = scale_of(x)
    assert_close(B("gamma", x), np.stack(reacher_gamma(x), -1), scale=sc, tol=TOL,
                 angle_mask=REACHER_ANGLES, what="reacher gamma vs paper")
    assert_close(B("gamma_inv", x), np.stack(reacher_gamma_inv(x), -1), scale=sc, tol=TOL,
                 angle_mask=REACHER_ANGLES, what="reacher gamma^-1 vs paper")
    assert_close(B("rho", x), np.stack(reacher_rho(x), -1), scale=sc, tol=TOL,
                 what="reacher rho vs paper")
    moved = B("phi", B("gamma", x), x)
    # C: x1 = 1, x3 = 0, x5 = 0, x6 = 0, x11 = 0
    assert_close(moved[:, [0, 2, 4, 5, 10]], np.broadcast_to([1.0, 0, 0, 0, 0], (len(x), 5)),
                 scale=sc, tol=TOL, what="reacher phi_gamma(x)(x) on the cross-section")


@per_backend
def test_reacher_action_and_semidirect_law(backend):
    spec_path("reacher")
    rng = np.random.default_rng(12)
    x = reacher_states(rng, 100)
    g1, g2 = reacher_group(rng, 100), reacher_group(rng, 100)
    B = Backend("reacher", backend)
    sc = scale_of(x, g1, g2)
    assert_close(B("phi", g1, x), reacher_phi(g1, x), scale=sc, what="reacher phi vs paper")
    u = rng.standard_normal((100, 2))
    assert_close(B("psi", g1, u), u, scale=sc, what="reacher psi is the identity")
    # (th1, d1) * (th2, d2) = (th1 + th2, d2 + R(-th2) d1); d3 adds
    want = np.concatenate([
        (g1[:, 0] + g2[:, 0])[:, None],
        g2[:, 1:3] + matvec(rot(-g2[:, 0]), g1[:, 1:3]),
        (g1[:, 3] + g2[:, 3])[:, None],
    ], -1)
    assert_close(reacher_phi(want, x), reacher_phi(g1, reacher_phi(g2, x)), scale=sc,
                 what="(test's own semidirect law)")
    assert_close(B("compose", g1, g2), want, scale=sc, angle_mask=REACHER_ANGLES,
                 what="reacher compose vs semidirect law")
    inv = np.concatenate([-g1[:, :1], -matvec(rot(g1[:, 0]), g1[:, 1:3]), -g1[:, 3:]], -1)
    assert_close(B("inverse", g1), inv, scale=sc, angle_mask=REACHER_ANGLES,
                 what="reacher inverse")


# ==============================================================================================
# Parking: car1, car2 (car spec), goal1, goal2 (goal spec: SE(2) x R^2, the heading rotated,
# the velocity translated to 0)
# ==============================================================================================
def parking_states(rng, n):
    cars = [car_states(rng, n) for _ in range(2)]
    goals = [rng.standard_normal((n, 6)) for _ in range(2)]
    # a goal is a parking spot (x, y, vx, vy, cos_h, sin_h): put the heading on the circle
    for gl in goals:
        h = rng.uniform(-np.pi, np.pi, n)
        gl[:, 4], gl[:, 5] = np.cos(h), np.sin(h)
    return cars, goals


def goal_gamma(x):
    """A goal's frame by hand: the car's (ty, tz, theta), and the velocity translated to 0 after
    the rotation by -heading: (dy, dz) = -R(-heading) v."""
    y, z, vy, vz, hy, hz = (x[..., i] for i in range(6))
    return np.stack(car_gamma(x) + [-(hy * vy + hz * vz), hz * vy - hy * vz], -1)


def block_index(names, block):
    idx = [i for i, s in enumerate(names) if s.startswith(block + "_")]
    assert idx, f"no component of block {block} in {names}"
    return idx


def test_parking_layout():
    spec_path("parking")
    for backend in BACKENDS:
        mod = load_generated("parking", backend)
        names = tuple(mod.STATE_NAMES)
        assert len(names) == 24
        assert names[:6] == tuple(f"car1_{s}" for s in CAR_STATE)
        assert names[6:12] == tuple(f"car2_{s}" for s in CAR_STATE)
        assert all(s.startswith("goal1_") for s in names[12:18])
        assert all(s.startswith("goal2_") for s in names[18:24])
        assert tuple(mod.REDUCED_NAMES) == ("car1_v_y", "car1_v_z", "car2_v_y", "car2_v_z")
        assert len(mod.PARAM_NAMES) == 16
        assert len(mod.CONTROL_NAMES) == 4


@per_backend
def test_parking_closed_forms(backend):
    spec_path("parking")
    rng = np.random.default_rng(24)
    n = 100
    cars, goals = parking_states(rng, n)
    B = Backend("parking", backend)
    mod = B.mod
    names, pnames = list(mod.STATE_NAMES), list(mod.PARAM_NAMES)
    x = np.zeros((n, 24))
    for blk, val in zip(("car1", "car2", "goal1", "goal2"), cars + goals):
        x[:, block_index(names, blk)] = val
    sc = scale_of(x)
    gam = B("gamma", x)
    kinds = np.array([k == "angle" for k in mod.PARAM_KINDS])
    assert gam.shape == (n, 16)
    for blk, car in zip(("car1", "car2"), cars):
        pi = block_index(pnames, blk)
        assert len(pi) == 3
        assert_close(gam[:, pi], np.stack(car_gamma(car), -1), scale=sc, tol=TOL,
                     angle_mask=kinds[pi], what=f"parking gamma of {blk} vs paper")
    for blk, goal in zip(("goal1", "goal2"), goals):
        pi = block_index(pnames, blk)
        assert len(pi) == 5
        assert [mod.PARAM_KINDS[i] for i in pi] == ["real", "real", "angle", "real", "real"]
        assert_close(gam[:, pi], goal_gamma(goal), scale=sc, tol=TOL, angle_mask=kinds[pi],
                     what=f"parking gamma of {blk}")
    rho = B("rho", x)
    assert rho.shape == (n, 4)
    want = np.concatenate([np.stack(car_rho(c), -1) for c in cars], -1)
    assert_close(rho, want, scale=sc, tol=TOL, what="parking rho vs two car rhos")
    # the goal block alone: SE(2) x R^2, 0-dim rho, gamma moves the goal to the cross-section
    spec_path("goal")
    G = Backend("goal", backend)
    assert tuple(G.mod.REDUCED_NAMES) == ()
    assert G("rho", goals[0]).shape == (n, 0)
    gg = G("gamma", goals[0])
    assert_close(gg, goal_gamma(goals[0]), scale=sc, angle_mask=[False, False, True, False, False],
                 what="goal gamma")
    origin = np.broadcast_to([0.0, 0.0, 0.0, 0.0, 1.0, 0.0], (n, 6))
    assert_close(G("phi", gg, goals[0]), origin, scale=sc, what="goal moved to the cross-section")


# ==============================================================================================
# symbolic results through the library: cartan.derive(...).gamma_exprs etc.
# ==============================================================================================
def plain(expr):
    """Replace the library's Symbols (whatever assumptions they carry) by plain Symbols."""
    expr = sympy.sympify(expr)
    return expr.xreplace({s: sympy.Symbol(s.name) for s in expr.free_symbols})


class SymRow:
    """x[..., i] for a tuple of sympy Symbols, so the numpy paper formulas work on symbols."""

    def __init__(self, names):
        self.syms = [sympy.Symbol(n) for n in names]

    def __getitem__(self, key):
        return self.syms[key[-1]]


CASES = {
    "car": dict(
        state=CAR_STATE, kinds=("real", "real", "angle"),
        constraints=lambda s: [s["h_y"] ** 2 + s["h_z"] ** 2 - 1],
        gamma=car_gamma, gamma_inv=car_gamma_inv, rho=car_rho,
        sample=lambda rng: car_states(rng, 40)),
    "reacher": dict(
        state=REACHER_STATE, kinds=("angle", "real", "real", "real"),
        constraints=lambda s: [s["x1"] ** 2 + s["x3"] ** 2 - 1, s["x2"] ** 2 + s["x4"] ** 2 - 1],
        gamma=reacher_gamma, gamma_inv=reacher_gamma_inv, rho=reacher_rho,
        sample=lambda rng: reacher_states(rng, 40)),
}


def _check_exprs(stem, got, want, kinds, syms, basis, rng):
    case = CASES[stem]
    assert len(got) == len(want), f"{stem}: {len(got)} expressions, paper has {len(want)}"
    gens = list(syms.values())
    pts = case["sample"](rng)
    for i, (g, w) in enumerate(zip(got, want)):
        g = plain(g)
        extra = {s.name for s in g.free_symbols} - set(syms)
        assert not extra, f"{stem}[{i}] = {g} uses unknown symbols {extra}"
        f = sympy.lambdify([syms[n] for n in case["state"]], [g, w], modules="numpy")
        vg, vw = (np.broadcast_to(np.asarray(v, float), (len(pts),))
                  for v in f(*[pts[:, j] for j in range(pts.shape[1])]))
        if kinds[i] == "angle":
            assert isinstance(g, sympy.atan2), f"{stem}[{i}] = {g} is not an atan2(s, c)"
            s, c = g.args
            ws, wc = w.args
            # same direction as the paper's (sin, cos): s*wc - c*ws = 0 on the constraint set,
            # and a positive multiple (checked numerically below)
            num = sympy.numer(sympy.together(sympy.expand(s * wc - c * ws)))
            assert basis.reduce(sympy.expand(num))[1] == 0, \
                f"{stem}[{i}]: atan2{g.args} is not atan2{w.args} modulo the constraints"
            assert_close(np.cos(vg), np.cos(vw), what=f"{stem}[{i}] cos")
            assert_close(np.sin(vg), np.sin(vw), what=f"{stem}[{i}] sin")
        else:
            diff = sympy.together(sympy.expand(g - w))
            num = sympy.expand(sympy.numer(diff))
            assert num.is_polynomial(*gens), f"{stem}[{i}] = {g} is not rational"
            assert basis.reduce(num)[1] == 0, \
                f"{stem}[{i}]: {g} differs from the paper's {w} modulo the constraints"
            assert_close(vg, vw, scale=scale_of(pts), what=f"{stem}[{i}] numerically")


@pytest.mark.parametrize("stem", ["car", "reacher"])
def test_symbolic_closed_forms(stem):
    spec_path(stem)
    case = CASES[stem]
    d = derive(stem)
    row = SymRow(case["state"])
    syms = {s.name: s for s in row.syms}
    mine = case["constraints"](syms)
    basis = sympy.groebner(mine, *row.syms, order="grevlex")
    # the library's constraints generate the same ideal as the paper's
    lib = [sympy.expand(plain(c)) for c in d.constraints]
    lib_basis = sympy.groebner(lib, *row.syms, order="grevlex") if lib else None
    for c in lib:
        assert basis.reduce(c)[1] == 0, f"library constraint {c} not implied by the paper's"
    for c in mine:
        assert lib_basis is not None and lib_basis.reduce(sympy.expand(c))[1] == 0, \
            f"paper constraint {c} not implied by the library's {lib}"
    rng = np.random.default_rng(3)
    red_kinds = ("real",) * len(case["rho"](row))
    _check_exprs(stem, d.gamma_exprs, case["gamma"](row, sympy.atan2), case["kinds"], syms,
                 basis, rng)
    _check_exprs(stem, d.gamma_inv_exprs, case["gamma_inv"](row, sympy.atan2), case["kinds"],
                 syms, basis, rng)
    _check_exprs(stem, d.rho_exprs, case["rho"](row), red_kinds, syms, basis, rng)


HALF_ANGLE = re.compile(r"(?<![\w])(atan|arctan)\(")


@pytest.mark.parametrize("stem", ["car", "reacher"])
def test_formulas_have_no_sqrt_or_half_angle(stem):
    spec_path(stem)
    d = derive(stem)
    for label in ("gamma_exprs", "gamma_inv_exprs", "rho_exprs"):
        for e in getattr(d, label):
            text = str(e)
            assert "sqrt" not in text, f"{stem}.{label}: {text} has a sqrt"
            assert not HALF_ANGLE.search(text), f"{stem}.{label}: {text} has a half-angle atan"
    for backend in BACKENDS:
        load_generated(stem, backend)  # fails clearly when missing
        code = (GEN_DIR / f"{stem}_{backend}.py").read_text()
        code = "\n".join(line.split("#", 1)[0] for line in code.splitlines())
        assert "sqrt" not in code, f"generated/{stem}_{backend}.py uses sqrt"
        assert not HALF_ANGLE.search(code), f"generated/{stem}_{backend}.py uses a plain atan"
