"""SO(3) acting on vectors by R(q): the Gram-Schmidt frame (cartan/rotations.py).

Truth is built here without cartan: rotations from an axis and an angle (Rodrigues), the frame
of two vectors by Gram-Schmidt in numpy, and a Kepler orbit with thrust integrated by RK4. The
generic paper-style checks (frame on the cross-section, rho invariant, reconstruct/reduce_delta
inverse, equivariance) run on specs/two_vectors.yaml and specs/orbit.yaml through
tests/test_properties.py and tests/test_paper.py like on every spec; these are the checks
specific to rotations: the quaternion of a matrix at and near its seam, the hand-derived rho and
canonical control, no NaN or warning from the branches not taken, and the symmetry of the orbit
dynamics (with a J2 term, which only has the rotations about z, as the negative control).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from cartan import rotations
from conftest import BACKENDS, Backend, assert_close

ROOT = Path(__file__).resolve().parents[1]

MU, DT, STEPS = 1.0, 0.01, 30


def rodrigues(axis, angle):
    """(..., 3, 3) rotation by ``angle`` about the unit ``axis`` (..., 3)."""
    k = np.zeros(axis.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    a = np.asarray(angle)[..., None, None]
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def matrix_of(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def random_rotations(rng, n):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis, rng.uniform(-np.pi, np.pi, n)


# ---------------------------------------------------------------------------------- the algebra
def test_monomials_are_linear_in_the_matrix():
    """q_a q_b from R's entries (with |q| = 1) equals the product, for random unit quaternions."""
    q = sp.symbols("w x y z", real=True)
    entries = sp.Matrix(3, 3, lambda i, j: sp.Symbol(f"R{i}{j}"))
    table = rotations.monomials_in_matrix(q, entries)
    assert len(table) == 10
    rng = np.random.default_rng(0)
    for qq in rng.normal(size=(5, 4)):
        qq /= np.linalg.norm(qq)
        values = dict(zip(entries, matrix_of(qq).ravel()))
        for mono, form in table.items():
            want = float(mono.subs(dict(zip(q, qq))))
            assert abs(float(form.subs(values)) - want) < 1e-12, mono


def test_matrix_form_refuses_odd_powers():
    """q * p (degree 1 in q) does not go through R(q): matrix_form says so (None)."""
    q = sp.symbols("w x y z", real=True)
    p = sp.Symbol("p", real=True)
    table = rotations.monomials_in_matrix(q, sp.Matrix(3, 3, lambda i, j: sp.Symbol(f"R{i}{j}")))
    assert rotations.matrix_form(q[0] * p, q, table) is None
    assert rotations.matrix_form(q[0] ** 3 * p, q, table) is None
    assert rotations.matrix_form(p, q, table) == p


def _quaternion_function():
    entries = sp.Matrix(3, 3, lambda i, j: sp.Symbol(f"R{i}{j}", real=True))
    exprs = rotations.quaternion_of_matrix(entries)
    fn = sp.lambdify(list(entries), list(exprs), "numpy")

    def q_of(r):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a branch not taken must not warn either
            out = fn(*np.moveaxis(r.reshape(r.shape[:-2] + (9,)), -1, 0))
        return np.stack([np.broadcast_to(o, r.shape[:-2]) for o in out], -1)
    return q_of


@pytest.mark.parametrize("where", ["random", "seam", "near-seam", "identity", "near-identity"])
def test_quaternion_of_matrix(where):
    """R(q(R)) = R, |q| = 1, q_w >= 0, for random rotations, rotations by pi (q_w = 0, the seam:
    axes with several nonzero components, where sign choices are easy to get wrong), just off
    the seam, the identity and near it."""
    rng = np.random.default_rng({"random": 1, "seam": 2, "near-seam": 3, "identity": 4, "near-identity": 5}[where])
    axis, angle = random_rotations(rng, 200)
    extra = np.array([[1, -1, 0], [1, 1, 0], [0, 1, -1], [1, -1, 1], [1, 0, 0], [0, 0, 1]], dtype=float)
    axis = np.concatenate([axis, extra / np.linalg.norm(extra, axis=1, keepdims=True)])
    angle = {"random": np.concatenate([angle, rng.uniform(-np.pi, np.pi, len(extra))]),
             "seam": np.full(len(axis), np.pi),
             "near-seam": np.pi - 10.0 ** rng.uniform(-9, -3, len(axis)),
             "identity": np.zeros(len(axis)),
             "near-identity": 10.0 ** rng.uniform(-9, -3, len(axis))}[where]
    r = rodrigues(axis, angle)
    q = _quaternion_function()(r)
    assert np.all(np.isfinite(q))
    assert np.allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    assert np.abs(matrix_of(q) - r).max() < 1e-12
    if where == "identity":
        assert np.allclose(q, [1, 0, 0, 0])


# ---------------------------------------------------------------------------------- two vectors
def gram_schmidt(u, v):
    """Rows e1 = u/|u|, e2 = (v - (v.e1) e1)/|...|, e3 = e1 x e2 (numpy, by hand)."""
    e1 = u / np.linalg.norm(u, axis=-1, keepdims=True)
    w = v - np.sum(v * e1, -1, keepdims=True) * e1
    e2 = w / np.linalg.norm(w, axis=-1, keepdims=True)
    return np.stack([e1, e2, np.cross(e1, e2)], -2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_vectors_frame_is_gram_schmidt(backend):
    """gamma(x) is the rotation with rows e1, e2, e3; rho = (|u|, u.v/|u|, |u x v|/|u|)."""
    B = Backend("two_vectors", backend)
    rng = np.random.default_rng(7)
    x = rng.normal(size=(300, 6)) * rng.uniform(0.1, 10, size=(300, 1))
    u, v = x[:, :3], x[:, 3:]
    q = B("gamma", x)
    assert np.all(q[:, 0] >= 0)
    assert_close(matrix_of(q), gram_schmidt(u, v), tol=1e-10, what="R(gamma(x)) vs Gram-Schmidt")
    nu = np.linalg.norm(u, axis=1)
    want = np.stack([nu, np.sum(u * v, 1) / nu, np.linalg.norm(np.cross(u, v), axis=1) / nu], 1)
    assert_close(B("rho", x), want, scale=10, tol=1e-10, what="rho vs (|u|, u.v/|u|, |u x v|/|u|)")


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_vectors_at_the_seam(backend):
    """States whose frame is a rotation by pi (u along -x, v along -y; u along -x, v along +z;
    ...) give a finite, correct gamma and rho, with no warning from the branches not taken."""
    B = Backend("two_vectors", backend)
    x = np.array([[-2, 0, 0, 0, -3, 0], [-1, 0, 0, 0, 0, 2], [0, -1, 0, 1, 0, 0], [0, 0, 1, 0, -1, 0],
                  [1, 1, 0, 1, -1, 0], [-1, 0, 0, 1e-9, -1, 0]], dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        q = B("gamma", x)
        rho = B("rho", x)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(rho))
    assert_close(matrix_of(q), gram_schmidt(x[:, :3], x[:, 3:]), tol=1e-9, what="R(gamma(x)) at the seam")


def test_two_vectors_gradients_are_finite():
    """torch: d gamma / d x has no NaN (the branches not taken are finite, so where() is safe)."""
    import torch

    mod = Backend("two_vectors", "torch").mod
    x = torch.tensor(np.random.default_rng(3).normal(size=(200, 6)), requires_grad=True)
    mod.gamma(x).sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_vectors_singular_set(backend):
    """Parallel u and v (no frame: u x v = 0) give NaN, not a made-up rotation."""
    B = Backend("two_vectors", backend)
    x = np.array([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0], [1.0, 2.0, 3.0, 0.5, 1.0, 2.0]])
    q = B("gamma", x)
    assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1]))


# ---------------------------------------------------------------------------------- the orbit
def kepler_step(s, f, j2=0.0):
    """RK4 of r'' = -mu r/|r|^3 + f (+ a J2-like oblateness term about the z axis)."""
    def deriv(s):
        r, v = s[..., :3], s[..., 3:]
        n = np.linalg.norm(r, axis=-1, keepdims=True)
        a = -MU * r / n**3 + f
        if j2:
            z2 = (r[..., 2:3] / n) ** 2
            a = a + j2 * r / n**5 * np.concatenate([5 * z2 - 1, 5 * z2 - 1, 5 * z2 - 3], -1)
        return np.concatenate([v, a], -1)
    for _ in range(STEPS):
        k1 = deriv(s)
        k2 = deriv(s + DT / 2 * k1)
        k3 = deriv(s + DT / 2 * k2)
        k4 = deriv(s + DT * k3)
        s = s + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def orbit_samples(rng, n):
    r = rng.normal(size=(n, 3))
    r *= rng.uniform(1, 3, (n, 1)) / np.linalg.norm(r, axis=1, keepdims=True)
    v = rng.normal(size=(n, 3)) * 0.7
    return np.concatenate([r, v], 1), rng.normal(size=(n, 3)) * 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_orbit_dynamics_commute_with_rotations(backend):
    """step(phi_g x, psi_g u) = phi_g step(x, u) for Kepler + thrust; a J2 term breaks it."""
    B = Backend("orbit", backend)
    rng = np.random.default_rng(11)
    x, f = orbit_samples(rng, 100)
    g = rng.normal(size=(100, 4))
    g /= np.linalg.norm(g, axis=1, keepdims=True)  # uniform on SO(3), either sign
    gx, gf = B("phi", g, x), B("psi", g, f)
    assert_close(kepler_step(gx, gf), B("phi", g, kepler_step(x, f)), tol=1e-10, what="Kepler step")
    broken = np.abs(kepler_step(gx, gf, j2=0.05) - B("phi", g, kepler_step(x, f, j2=0.05))).max()
    assert broken > 1e-4, "the J2 term should break the SO(3) symmetry"


@pytest.mark.parametrize("backend", BACKENDS)
def test_orbit_reduced_coordinates_are_rtn(backend):
    """rho = (|r|, radial speed, transverse speed); the canonical thrust is its RTN components."""
    B = Backend("orbit", backend)
    x, f = orbit_samples(np.random.default_rng(13), 200)
    r, v = x[:, :3], x[:, 3:]
    radial = r / np.linalg.norm(r, axis=1, keepdims=True)
    normal = np.cross(r, v)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    transverse = np.cross(normal, radial)
    want = np.stack([np.linalg.norm(r, axis=1), np.sum(v * radial, 1), np.sum(v * transverse, 1)], 1)
    assert_close(B("rho", x), want, tol=1e-10, what="rho vs (r, v_r, v_t)")
    rtn = np.stack([np.sum(f * e, 1) for e in (radial, transverse, normal)], 1)
    reduced, control = B("canonicalize", x, f)
    assert_close(control, rtn, tol=1e-10, what="canonical thrust vs RTN components")


def test_other_rows_carry_the_equations(tmp_path):
    """The rows that carry the equations are free: u on the z axis and v in the yz plane
    ({u_x: 0, u_y: 0, v_x: 0}, where u_z > 0 and v_y > 0) derives, and its frame lands there."""
    import cartan

    text = (ROOT / "specs" / "two_vectors.yaml").read_text()
    text = text.replace("normalize: {u_y: 0, u_z: 0, v_z: 0}", "normalize: {v_x: 0, u_x: 0, u_y: 0}")
    text = text.replace("where: [u_x > 0, v_y > 0]", "where: [u_z > 0, v_y > 0]")
    (tmp_path / "yz.yaml").write_text(text)
    written = cartan.write([cartan.derive(str(tmp_path / "yz.yaml"))], tmp_path / "gen", backends=("numpy",))
    frame = cartan.load_frame(next(p for p in written if p.name == "yz_numpy.py"), "numpy")
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 6))
    gx = frame.phi(frame.gamma(x), x)
    assert np.abs(gx[:, [0, 1, 3]]).max() < 1e-12
    assert np.all(gx[:, 2] > 0) and np.all(gx[:, 4] > 0)
    assert_close(gx[:, 2], np.linalg.norm(x[:, :3], axis=1), what="u_z' vs |u|")


# ---------------------------------------------------------------------------------- a rotation-matrix state
INERTIA = np.array([1.0, 2.0, 3.5])


def rigid_body_step(m, w, tau, steps=20, dt=0.01):
    """RK4 of M' = M [w]x, J w' = tau - w x J w (M body to world, w and tau in the body)."""
    def hat(w):
        out = np.zeros(w.shape[:-1] + (3, 3))
        out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
        return out - np.swapaxes(out, -1, -2)

    def deriv(m, w):
        return m @ hat(w), (tau - np.cross(w, INERTIA * w)) / INERTIA
    for _ in range(steps):
        k1 = deriv(m, w)
        k2 = deriv(m + dt / 2 * k1[0], w + dt / 2 * k1[1])
        k3 = deriv(m + dt / 2 * k2[0], w + dt / 2 * k2[1])
        k4 = deriv(m + dt * k3[0], w + dt * k3[1])
        m = m + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        w = w + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return m, w


@pytest.mark.parametrize("backend", BACKENDS)
def test_rotation_matrix_state(backend):
    """specs/rigid_body_matrix.yaml: gamma is the inverse attitude M^T, rho the body rate, and the
    rigid-body dynamics commute with R(q) M (an independent RK4 model)."""
    B = Backend("rigid_body_matrix", backend)
    rng = np.random.default_rng(21)
    axis, angle = random_rotations(rng, 100)
    m = rodrigues(axis, angle)
    w, tau = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    x = np.concatenate([m.reshape(100, 9), w], 1)
    q = B("gamma", x)
    assert_close(matrix_of(q), np.swapaxes(m, 1, 2), tol=1e-12, what="R(gamma(x)) vs M^T")
    assert_close(B("rho", x), np.concatenate([np.tile([1, 0, 0, 1, 0, 1], (100, 1)), w], 1), tol=1e-12,
                 what="rho vs (1, 0, 0, 1, 0, 1, omega)")
    g = rng.normal(size=(100, 4))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    step = lambda s: np.concatenate([a.reshape(100, -1) for a in rigid_body_step(s[:, :9].reshape(100, 3, 3), s[:, 9:], tau)], 1)
    assert_close(step(B("phi", g, x)), B("phi", g, step(x)), tol=1e-12, what="rigid-body step vs R M")
    assert np.abs(matrix_of(g) @ m - B("phi", g, x)[:, :9].reshape(100, 3, 3)).max() < 1e-12


# ---------------------------------------------------------------------------------- action.rotate
def test_rotate_shorthand_equals_the_written_out_action(tmp_path):
    """action.rotate ({by: q, vector: [a, b, c]} and {by: q, quaternion: p}) reads as the written
    out R(q) (a, b, c) and q * p: the same action as specs/attitude.yaml and an explicit
    two-vector spec, term for term."""
    from cartan import spec

    explicit = spec.load(ROOT / "specs" / "attitude.yaml")
    text = (ROOT / "specs" / "attitude.yaml").read_text()
    start, end = text.index("action:"), text.index("cross_section:")
    (tmp_path / "short.yaml").write_text(text[:start] + "action:\n  rotate:\n    - {by: q, quaternion: p}\n"
                                         + text[end:])
    short = spec.load(tmp_path / "short.yaml")
    assert [sp.expand(a - b) for a, b in zip(short.action_state, explicit.action_state)] == [0] * 4
    rows = [
        "(1 - 2*(q_y**2 + q_z**2))*{0} + 2*(q_x*q_y - q_w*q_z)*{1} + 2*(q_x*q_z + q_w*q_y)*{2}",
        "2*(q_x*q_y + q_w*q_z)*{0} + (1 - 2*(q_x**2 + q_z**2))*{1} + 2*(q_y*q_z - q_w*q_x)*{2}",
        "2*(q_x*q_z - q_w*q_y)*{0} + 2*(q_y*q_z + q_w*q_x)*{1} + (1 - 2*(q_x**2 + q_y**2))*{2}"]
    written = "".join(f"    {v}_{k}: {r.format(f'{v}_x', f'{v}_y', f'{v}_z')}\n" for v in "uv" for k, r in zip("xyz", rows))
    text = (ROOT / "specs" / "two_vectors.yaml").read_text()
    start, end = text.index("action:"), text.index("cross_section:")
    (tmp_path / "long.yaml").write_text(text[:start] + "action:\n  state:\n" + written + text[end:])
    long, short = spec.load(tmp_path / "long.yaml"), spec.load(ROOT / "specs" / "two_vectors.yaml")
    assert [sp.expand(a - b) for a, b in zip(short.action_state, long.action_state)] == [0] * 6
