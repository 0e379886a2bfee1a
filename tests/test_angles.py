"""Angle-valued state components (issue 10, item 3): behaviour at the seam theta = +-pi.

specs/unicycle_angle.yaml is the unicycle with its heading as an angle theta; specs/trailer.yaml
adds a trailer heading psi, whose hitch angle psi - theta is the reduced coordinate. The truths
here are hand-derived (SE(2) in the plane) or the (cos, sin) unicycle of specs/unicycle.yaml.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import BACKENDS, ROOT, Backend, assert_close, wrap_angle

EPS = 1e-7
per_backend = pytest.mark.parametrize("backend", BACKENDS)


def seam_states(rng, n, columns):
    """n states with x, y ~ N(0, 2^2) and each angle column just below pi or just above -pi."""
    x = rng.normal(scale=2.0, size=(n, columns))
    for k in range(2, columns):
        x[:, k] = np.where(rng.random(n) < 0.5, np.pi, -np.pi) - np.sign(rng.random(n) - 0.5) * rng.uniform(0, 1e-3, n)
    return x


def random_group(rng, n):
    return np.stack([rng.normal(scale=2.0, size=n), rng.normal(scale=2.0, size=n), rng.uniform(-np.pi, np.pi, n)], 1)


@per_backend
def test_unicycle_gamma_is_hand_derived_and_single_valued(backend):
    B = Backend("unicycle_angle", backend)
    rng = np.random.default_rng(0)
    x = seam_states(rng, 64, 3)
    gam = B("gamma", x)
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    want = np.stack([-x[:, 0] * c - x[:, 1] * s, x[:, 0] * s - x[:, 1] * c, wrap_angle(-x[:, 2])], 1)
    assert_close(gam, want, scale=10.0, tol=1e-12, angle_mask=[False, False, True], what="gamma vs hand-derived")
    assert np.all((gam[:, 2] > -np.pi) & (gam[:, 2] <= np.pi)), "gamma's angle must lie in (-pi, pi]"
    # theta and theta + 2 pi k are the same state: the same gamma, exactly (not only modulo 2 pi),
    # except for the representatives +-pi of the same angle, which are equal modulo 2 pi
    for k in (-2, -1, 1, 3):
        shifted = x.copy()
        shifted[:, 2] += 2 * np.pi * k
        other = B("gamma", shifted)
        assert_close(other[:, :2], gam[:, :2], scale=10.0, tol=1e-12, what=f"gamma at theta + {k} * 2 pi")
        assert np.all(np.abs(wrap_angle(other[:, 2] - gam[:, 2])) < 1e-11)


@per_backend
def test_unicycle_gamma_continuous_across_the_seam(backend):
    """States just either side of theta = pi are close: so are their frames (modulo 2 pi)."""
    B = Backend("unicycle_angle", backend)
    rng = np.random.default_rng(1)
    below = rng.normal(scale=2.0, size=(32, 3))
    below[:, 2] = np.pi - EPS
    above = below.copy()
    above[:, 2] = -np.pi + EPS
    g_below, g_above = B("gamma", below), B("gamma", above)
    d = g_below - g_above
    d[:, 2] = wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-5
    # the angle jumps by 2 pi there (single-valued in (-pi, pi]), nothing else does
    assert np.abs(g_below[:, 2] - g_above[:, 2]).min() > 2 * np.pi - 1e-5


@per_backend
def test_unicycle_matches_the_cos_sin_unicycle(backend):
    """The angle unicycle is the (c, s) unicycle of specs/unicycle.yaml read through (cos, sin)."""
    A, C = Backend("unicycle_angle", backend), Backend("unicycle", backend)
    rng = np.random.default_rng(2)
    x = np.concatenate([seam_states(rng, 32, 3), rng.normal(scale=2.0, size=(32, 3))])
    xc = np.stack([x[:, 0], x[:, 1], np.cos(x[:, 2]), np.sin(x[:, 2])], 1)
    g = random_group(rng, len(x))
    assert_close(A("gamma", x), C("gamma", xc), scale=10.0, tol=1e-12, angle_mask=[False, False, True],
                 what="gamma: angle vs (c, s) unicycle")
    moved, moved_c = A("phi", g, x), C("phi", g, xc)
    assert_close(moved[:, :2], moved_c[:, :2], scale=10.0, tol=1e-12, what="phi on (x, y)")
    assert_close(np.stack([np.cos(moved[:, 2]), np.sin(moved[:, 2])], 1), moved_c[:, 2:], tol=1e-12,
                 what="phi on the heading")
    assert np.all((moved[:, 2] > -np.pi) & (moved[:, 2] <= np.pi)), "phi's angle must lie in (-pi, pi]"


@per_backend
def test_trailer_rho_continuous_across_the_seam(backend):
    """The hitch angle psi - theta, when theta and psi sit either side of the seam, is small."""
    B = Backend("trailer", backend)
    rng = np.random.default_rng(3)
    x = rng.normal(scale=2.0, size=(32, 4))
    gap = rng.uniform(-0.5, 0.5, 32)
    x[:, 2] = np.pi - EPS
    x[:, 3] = -np.pi + EPS + gap  # the trailer heading just across the seam
    r = B("rho", x)[:, 0]
    assert_close(r, wrap_angle(x[:, 3] - x[:, 2]), tol=1e-9, what="rho vs the hitch angle")
    assert np.abs(r - (2 * EPS + gap)).max() < 1e-9, "rho must not jump by 2 pi at the seam"
    # rho of the same states written with other representatives of the angles
    y = x + 2 * np.pi * np.array([0, 0, 1, -2])
    assert_close(B("rho", y), B("rho", x), tol=1e-9, what="rho at theta + 2 pi, psi - 4 pi")


@per_backend
@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_deltas_are_wrapped(stem, backend):
    B = Backend(stem, backend)
    rng = np.random.default_rng(4)
    n = len(B.mod.STATE_NAMES)
    angles = np.arange(n) >= 2
    x = seam_states(rng, 64, n)
    d = rng.normal(scale=2.0, size=(64, n))
    d[:, angles] = rng.uniform(-4 * np.pi, 4 * np.pi, (64, int(angles.sum())))  # many turns
    for fname in ("reconstruct", "reduce_delta"):
        out = B(fname, x, d)
        assert np.all((out[:, angles] > -np.pi) & (out[:, angles] <= np.pi)), f"{fname}: angle deltas in (-pi, pi]"
        assert_close(out[:, angles], wrap_angle(d[:, angles]), tol=1e-9, angle_mask=[True] * int(angles.sum()),
                     what=f"{fname} on the angles: d modulo 2 pi")
    # inverse of each other, up to the wrap of the angle deltas
    want = d.copy()
    want[:, angles] = wrap_angle(d[:, angles])
    assert_close(B("reconstruct", x, B("reduce_delta", x, d)), want, scale=10.0, tol=1e-9,
                 what="reconstruct(reduce_delta(d)) vs d wrapped")
    assert_close(B("reduce_delta", x, B("reconstruct", x, d)), want, scale=10.0, tol=1e-9,
                 what="reduce_delta(reconstruct(d)) vs d wrapped")
    # a step across the seam: theta from pi - 0.1 to -pi + 0.1 is a turn of 0.2, not -2 pi + 0.2
    step = np.zeros((64, n))
    step[:, angles] = 0.2
    after = x + B("reconstruct", x, step)
    after[:, angles] = wrap_angle(after[:, angles])  # as a simulator reports it: in (-pi, pi]
    assert np.abs(after - x)[:, angles].max() > 6, "the fixture must cross the seam"
    assert_close(B("reduce_delta", x, after - x), step, scale=10.0, tol=1e-9,
                 what="the step across the seam, its delta not wrapped first")


@per_backend
@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_equivariance_at_the_seam(stem, backend):
    """Under random group elements, at states on the seam: rho invariant, the frame equivariant,
    and the paper's model x + reconstruct(x, fbar(canonicalize(x, u))) equivariant."""
    B = Backend(stem, backend)
    rng = np.random.default_rng(5)
    n = len(B.mod.STATE_NAMES)
    amask = np.arange(n) >= 2
    x = seam_states(rng, 64, n)
    u = rng.normal(size=(64, 2))
    g = random_group(rng, 64)
    gx = B("phi", g, x)
    k = len(B.mod.REDUCED_NAMES)
    assert_close(B("rho", gx), B("rho", x), tol=1e-9, angle_mask=[True] * k, what="rho(phi_g x) vs rho(x)")
    assert_close(B("compose", B("gamma", gx), g), B("gamma", x), scale=10.0, tol=1e-9,
                 angle_mask=[False, False, True], what="gamma(phi_g x) * g vs gamma(x)")

    def fbar(xbar, ubar):
        z = np.concatenate([xbar, ubar], axis=-1)
        return np.tanh(z @ np.linspace(-1, 1, z.shape[1] * n).reshape(z.shape[1], n)) * 2.0

    def F(xs, us):
        xbar, ubar = B("canonicalize", xs, us)
        return xs + B("reconstruct", xs, fbar(xbar, ubar))

    assert_close(F(gx, u), B("phi", g, F(x, u)), scale=10.0, tol=1e-9, angle_mask=amask,
                 what="F(phi_g x, u) vs phi_g F(x, u)")


@pytest.mark.parametrize("stem", ["unicycle_angle", "trailer"])
def test_numpy_equals_torch_at_the_seam(stem):
    N, T = Backend(stem, "numpy"), Backend(stem, "torch")
    rng = np.random.default_rng(6)
    n = len(N.mod.STATE_NAMES)
    x = seam_states(rng, 64, n)
    g = random_group(rng, 64)
    d = rng.uniform(-4 * np.pi, 4 * np.pi, (64, n))
    for fname, args in {"gamma": (x,), "gamma_inv": (x,), "rho": (x,), "phi": (g, x), "phi_inv": (g, x),
                        "reconstruct": (x, d), "reduce_delta": (x, d)}.items():
        a, b = N(fname, *args), T(fname, *args)
        # equal to rounding; an angle at exactly +-pi may come out as either representative
        diff = np.abs(a - b)
        diff = np.minimum(diff, np.abs(np.abs(diff) - 2 * np.pi))
        assert np.all(diff < 1e-12), f"{fname}: torch vs numpy differ by {diff.max(initial=0.0)}"


# --------------------------------------------------------------------------------------------
# angle states inside composite specs (blocks)
# --------------------------------------------------------------------------------------------
COMPOSITES = {
    # two unicycles, each moved by its own SE(2): the product group SE(2) x SE(2)
    "separate": "  - {name: a, spec: unicycle_angle.yaml}\n  - {name: b, spec: unicycle_angle.yaml}\n",
    # two unicycles moved by a's SE(2): b's pose and heading seen from a
    "shared": "  - {name: a, spec: unicycle_angle.yaml}\n  - {name: b, spec: unicycle_angle.yaml, group: a}\n",
}
# both at once: a and b under a's SE(2), c under its own (one cluster solved with two angle
# states, one block solved alone)
THREE = COMPOSITES["shared"] + "  - {name: c, spec: unicycle_angle.yaml}\n"
COMPOSITE_ANGLES = np.array([False, False, True, False, False, True])  # a_x, a_y, a_theta, b_...


@pytest.fixture(scope="module")
def composites(tmp_path_factory):
    """The two composites of specs/unicycle_angle.yaml, derived and written (both backends)."""
    import cartan

    folder = tmp_path_factory.mktemp("composites")
    (folder / "unicycle_angle.yaml").write_text((ROOT / "specs" / "unicycle_angle.yaml").read_text())
    out = {}
    for name, blocks in {**COMPOSITES, "three": THREE}.items():
        spec = folder / f"{name}.yaml"
        spec.write_text(f"name: {name}\ndescription: two unicycles with angle headings\nblocks:\n{blocks}")
        cartan.write(cartan.derive(spec), folder / "out")
        out[name] = {b: cartan.load_frame(folder / "out" / f"{name}_{b}.py", b) for b in BACKENDS}
    return out


class Composite(Backend):
    """conftest's Backend (numpy in, numpy out) on a module derived here."""

    def __init__(self, module, name: str):
        self.stem, self.name, self.mod, self.dtype = module.SPEC, name, module, "float64"


def composite(composites, name, backend):
    return Composite(composites[name][backend], backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_composite_of_a_cluster_and_a_block(composites, backend):
    """a and b under a's group, c under its own: gamma = (a's frame, c's frame), rho = b seen from
    a, phi wraps all three headings, and the frame is equivariant at the seam."""
    B = composite(composites, "three", backend)
    assert B.mod.PARAM_NAMES == ("a_tx", "a_ty", "a_alpha", "c_tx", "c_ty", "c_alpha")
    rng = np.random.default_rng(11)
    x = seam_states(rng, 64, 9)
    x[:, [3, 4, 6, 7]] = rng.normal(scale=2.0, size=(64, 4))
    angles = np.isin(np.arange(9), [2, 5, 8])
    gam = B("gamma", x)
    amask = np.array([False, False, True] * 2)
    assert_close(gam, np.concatenate([hand_gamma(x[:, :3]), hand_gamma(x[:, 6:])], 1), scale=10.0, tol=1e-12,
                 angle_mask=amask, what="gamma vs the unicycles a and c")
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    dx, dy = x[:, 3] - x[:, 0], x[:, 4] - x[:, 1]
    assert_close(B("rho", x), np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(x[:, 5] - x[:, 2])], 1),
                 scale=10.0, tol=1e-12, angle_mask=[False, False, True], what="rho: b seen from a")
    g = np.concatenate([random_group(rng, 64), random_group(rng, 64)], 1)
    gx = B("phi", g, x)
    assert np.all(np.abs(gx[:, angles]) <= np.pi), "phi's angles must lie in (-pi, pi]"
    assert_close(gx, np.concatenate([se2(g[:, :3], x[:, :3]), se2(g[:, :3], x[:, 3:6]), se2(g[:, 3:], x[:, 6:])], 1),
                 scale=10.0, tol=1e-12, angle_mask=angles, what="phi")
    assert_close(B("compose", B("gamma", gx), g), gam, scale=10.0, tol=1e-9, angle_mask=amask,
                 what="gamma(phi_g x) * g vs gamma(x)")
    assert_close(B("rho", gx), B("rho", x), scale=10.0, tol=1e-9, angle_mask=[False, False, True],
                 what="rho(phi_g x) vs rho(x)")
    d = rng.uniform(-4 * np.pi, 4 * np.pi, (64, 9))
    out = B("reduce_delta", x, d)
    assert_close(out[:, angles], wrap_angle(d[:, angles]), tol=1e-9, angle_mask=[True] * 3, what="angle deltas")


def hand_gamma(x):
    """The unicycle's frame (hand-derived): the pose (x, y, theta) moved to (0, 0, 0)."""
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    return np.stack([-x[:, 0] * c - x[:, 1] * s, x[:, 0] * s - x[:, 1] * c, wrap_angle(-x[:, 2])], 1)


def se2(g, x):
    """SE(2) by g = (tx, ty, alpha) on a pose (x, y, theta), hand-written; theta wrapped."""
    c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
    return np.stack([c * x[:, 0] - s * x[:, 1] + g[:, 0], s * x[:, 0] + c * x[:, 1] + g[:, 1],
                     wrap_angle(x[:, 2] + g[:, 2])], 1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_composite_frames_are_the_unicycles(composites, backend):
    """Names, kinds and closed forms: separate = both unicycles' frames side by side; shared =
    a's frame, and b's pose and heading in a's frame as rho (hand-derived)."""
    rng = np.random.default_rng(7)
    x = seam_states(rng, 64, 6)
    x[:, 3:5] = rng.normal(scale=2.0, size=(64, 2))  # b's position; both headings at the seam
    S, J = composite(composites, "separate", backend), composite(composites, "shared", backend)
    names = ("a_x", "a_y", "a_theta", "b_x", "b_y", "b_theta")
    assert S.mod.STATE_NAMES == J.mod.STATE_NAMES == names
    assert S.mod.PARAM_KINDS == ("real", "real", "angle") * 2 and J.mod.PARAM_KINDS == ("real", "real", "angle")
    assert S.mod.REDUCED_NAMES == () and J.mod.REDUCED_NAMES == ("b_x", "b_y", "b_theta")
    assert_close(S("gamma", x), np.concatenate([hand_gamma(x[:, :3]), hand_gamma(x[:, 3:])], 1), scale=10.0,
                 tol=1e-12, angle_mask=COMPOSITE_ANGLES, what="separate: gamma vs two unicycles")
    assert_close(J("gamma", x), hand_gamma(x[:, :3]), scale=10.0, tol=1e-12, angle_mask=[False, False, True],
                 what="shared: gamma vs a's frame")
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    dx, dy = x[:, 3] - x[:, 0], x[:, 4] - x[:, 1]
    want = np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(x[:, 5] - x[:, 2])], 1)
    rho = J("rho", x)
    assert_close(rho, want, scale=10.0, tol=1e-12, angle_mask=[False, False, True], what="shared: rho")
    assert np.all((rho[:, 2] > -np.pi) & (rho[:, 2] <= np.pi)), "rho's relative heading must lie in (-pi, pi]"
    # the same states written with other representatives of both angles: the same frame and rho
    y = x + 2 * np.pi * np.array([0, 0, 1, 0, 0, -3])
    assert_close(J("rho", y), rho, scale=10.0, tol=1e-11, angle_mask=[False, False, True], what="rho(theta + 2 pi k)")
    # phi is SE(2) on each pose, headings wrapped
    g = np.concatenate([random_group(rng, 64), random_group(rng, 64)], 1)
    moved = S("phi", g, x)
    assert_close(moved, np.concatenate([se2(g[:, :3], x[:, :3]), se2(g[:, 3:], x[:, 3:])], 1), scale=10.0,
                 tol=1e-12, angle_mask=COMPOSITE_ANGLES, what="separate: phi")
    assert np.all(np.abs(moved[:, COMPOSITE_ANGLES]) <= np.pi), "phi's angles must lie in (-pi, pi]"
    moved = J("phi", g[:, :3], x)
    assert_close(moved, np.concatenate([se2(g[:, :3], x[:, :3]), se2(g[:, :3], x[:, 3:])], 1), scale=10.0,
                 tol=1e-12, angle_mask=COMPOSITE_ANGLES, what="shared: phi moves both poses alike")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(COMPOSITES))
def test_composite_equivariance_at_the_seam(composites, name, backend):
    """Under random group elements, both headings on the seam: rho invariant, gamma equivariant,
    the paper's model x + reconstruct(x, fbar(canonicalize(x, u))) equivariant."""
    B = composite(composites, name, backend)
    rng = np.random.default_rng(8)
    x = seam_states(rng, 64, 6)
    x[:, 3:5] = rng.normal(scale=2.0, size=(64, 2))
    u = rng.normal(size=(64, 4))
    r = len(B.mod.PARAM_NAMES)
    g = np.concatenate([random_group(rng, 64) for _ in range(r // 3)], 1)
    gx = B("phi", g, x)
    k = len(B.mod.REDUCED_NAMES)
    if k:
        assert_close(B("rho", gx), B("rho", x), scale=10.0, tol=1e-9, angle_mask=[False, False, True],
                     what="rho(phi_g x) vs rho(x)")
    amask = np.array(B.mod.PARAM_KINDS) == "angle"
    assert_close(B("compose", B("gamma", gx), g), B("gamma", x), scale=10.0, tol=1e-9, angle_mask=amask,
                 what="gamma(phi_g x) * g vs gamma(x)")
    weights = np.linspace(-1, 1, 10 * 6).reshape(10, 6)

    def F(xs, us):
        xbar, ubar = B("canonicalize", xs, us)
        z = np.concatenate([xbar, np.zeros((len(xs), 6 - k)), ubar], axis=-1)
        return xs + B("reconstruct", xs, np.tanh(z @ weights) * 2.0)

    assert_close(F(gx, u), B("phi", g, F(x, u)), scale=10.0, tol=1e-9, angle_mask=COMPOSITE_ANGLES,
                 what="F(phi_g x, u) vs phi_g F(x, u)")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(COMPOSITES))
def test_composite_deltas_are_wrapped(composites, name, backend):
    B = composite(composites, name, backend)
    rng = np.random.default_rng(9)
    x = seam_states(rng, 64, 6)
    x[:, 3:5] = rng.normal(scale=2.0, size=(64, 2))
    d = rng.normal(scale=2.0, size=(64, 6))
    d[:, COMPOSITE_ANGLES] = rng.uniform(-4 * np.pi, 4 * np.pi, (64, 2))  # many turns
    for fname in ("reconstruct", "reduce_delta"):
        out = B(fname, x, d)
        assert np.all((out[:, COMPOSITE_ANGLES] > -np.pi) & (out[:, COMPOSITE_ANGLES] <= np.pi)), fname
        assert_close(out[:, COMPOSITE_ANGLES], wrap_angle(d[:, COMPOSITE_ANGLES]), tol=1e-9, angle_mask=[True, True],
                     what=f"{fname} on the angles: d modulo 2 pi")
    want = d.copy()
    want[:, COMPOSITE_ANGLES] = wrap_angle(d[:, COMPOSITE_ANGLES])
    assert_close(B("reconstruct", x, B("reduce_delta", x, d)), want, scale=10.0, tol=1e-9,
                 what="reconstruct(reduce_delta(d)) vs d wrapped")
    # the position deltas: b's in its own frame (separate) or in a's (shared), hand-derived
    theta = x[:, 5] if name == "separate" else x[:, 2]
    c, s = np.cos(theta), np.sin(theta)
    bar = B("reduce_delta", x, d)
    assert_close(bar[:, 3:5], np.stack([c * d[:, 3] + s * d[:, 4], -s * d[:, 3] + c * d[:, 4]], 1), scale=10.0,
                 tol=1e-12, what="reduce_delta of b's position")
    # a step across the seam (both headings turn by 0.2 from near +-pi): its delta needs no wrap first
    step = np.zeros((64, 6))
    step[:, COMPOSITE_ANGLES] = 0.2
    after = x + B("reconstruct", x, step)
    after[:, COMPOSITE_ANGLES] = wrap_angle(after[:, COMPOSITE_ANGLES])
    assert np.abs(after - x)[:, 2].max() > 6, "the fixture must cross the seam"
    assert_close(B("reduce_delta", x, after - x), step, scale=10.0, tol=1e-9, what="the step across the seam")


@pytest.mark.parametrize("name", list(COMPOSITES))
def test_composite_numpy_equals_torch(composites, name):
    N, T = composite(composites, name, "numpy"), composite(composites, name, "torch")
    rng = np.random.default_rng(10)
    x = seam_states(rng, 64, 6)
    r = len(N.mod.PARAM_NAMES)
    g = np.concatenate([random_group(rng, 64) for _ in range(r // 3)], 1)
    d = rng.uniform(-4 * np.pi, 4 * np.pi, (64, 6))
    for fname, args in {"gamma": (x,), "gamma_inv": (x,), "rho": (x,), "phi": (g, x), "phi_inv": (g, x),
                        "reconstruct": (x, d), "reduce_delta": (x, d)}.items():
        diff = np.abs(N(fname, *args) - T(fname, *args))
        diff = np.minimum(diff, np.abs(diff - 2 * np.pi))  # an angle at exactly +-pi: either representative
        assert np.all(diff < 1e-12), f"{fname}: torch vs numpy differ by {diff.max(initial=0.0)}"


@pytest.mark.parametrize("follower", [False, True])
def test_composite_with_a_misused_angle_is_refused(tmp_path, capsys, follower):
    """A block whose angle action is not a rotation of the circle: one line naming the file and
    the component, exit status 2, nothing written; solved alone (its own file) or in a leader's
    cluster (the composite, the component renamed)."""
    from cartan import cli

    text = (ROOT / "specs" / "unicycle_angle.yaml").read_text()
    (tmp_path / "unicycle_angle.yaml").write_text(text)
    (tmp_path / "bad_unicycle.yaml").write_text(text.replace("theta: theta + alpha", "theta: 2*theta + alpha"))
    group = ", group: a" if follower else ""
    (tmp_path / "two.yaml").write_text("name: two\ndescription: d\nblocks:\n  - {name: a, spec: unicycle_angle.yaml}\n"
                                       f"  - {{name: b, spec: bad_unicycle.yaml{group}}}\n")
    assert cli.main(["derive", str(tmp_path / "two.yaml"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    where = "two.yaml:1: action.state.b_theta" if follower else "bad_unicycle.yaml:22: action.state.theta"
    assert where in err and "must be" in err and "integer coefficients" in err, err
    assert "Traceback" not in err and not (tmp_path / "out").exists()
