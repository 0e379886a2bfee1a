"""The quaternion kind (SO(3) as unit quaternions), jaxlie-style: group axioms over batch
shapes, near-identity samples, the double cover, numpy = torch, against independent truth.

Truth is built here from an axis n and an angle a, without cartan: the rotation matrix by
Rodrigues' formula R = I + sin(a) K + (1 - cos(a)) K^2 (K the cross-product matrix of n) and the
quaternion (cos(a/2), sin(a/2) n). The generated modules of specs/pose.yaml (SE(3): q, t acting
on an attitude quaternion and a position) and specs/attitude.yaml are checked against them.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import BACKENDS, Backend, assert_close, samples

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
PROP = settings(max_examples=20, deadline=None, database=None)
per_backend = pytest.mark.parametrize("backend", BACKENDS)
SHAPES = pytest.mark.parametrize("batch", [(1,), (5,), (2, 3)], ids=["one", "five", "2x3"])
Q = slice(0, 4)  # the quaternion's columns in the pose group, and the attitude's in its state
POS = slice(4, 7)  # the translation (group) and the position (state) of the pose


def axis_angle(rng, shape, small=False):
    n = rng.standard_normal(shape + (3,))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    a = 10.0 ** rng.uniform(-9, -3, shape) if small else rng.uniform(-np.pi, np.pi, shape)
    return n, a


def quaternion_of(n, a):
    return np.concatenate([np.cos(a / 2)[..., None], np.sin(a / 2)[..., None] * n], axis=-1)


def rodrigues(n, a):
    k = np.zeros(n.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -n[..., 2], n[..., 1], -n[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + s * k + (1 - c) * k @ k


def pose_group(q, t=None):
    t = np.zeros(q.shape[:-1] + (3,)) if t is None else t
    return np.concatenate([q, t], axis=-1)


def pose_states(rng, shape):
    x, _, _ = samples("pose", rng, int(np.prod(shape)))
    return x.reshape(shape + (x.shape[-1],))


@per_backend
@SHAPES
@given(seed=SEEDS)
@PROP
def test_phi_is_the_rotation_matrix(backend, batch, seed):
    """phi rotates the position by Rodrigues' matrix and moves the attitude to q * p, whose
    rotation matrix is R(q) R(p) (the quaternion product is the rotation product)."""
    rng = np.random.default_rng(seed)
    B = Backend("pose", backend)
    (n, a), (m, b) = axis_angle(rng, batch), axis_angle(rng, batch)
    x = pose_states(rng, batch)
    x[..., Q] = quaternion_of(m, b)
    moved = B("phi", pose_group(quaternion_of(n, a)), x)
    want = np.einsum("...ij,...j->...i", rodrigues(n, a), x[..., POS])
    assert_close(moved[..., POS], want, what="R(q) position vs Rodrigues")
    # the moved attitude is the rotation R(q) R(p): it moves the position as that product does
    again = B("phi", pose_group(moved[..., Q]), x)
    want = np.einsum("...ij,...jk,...k->...i", rodrigues(n, a), rodrigues(m, b), x[..., POS])
    assert_close(again[..., POS], want, what="R(q * p) vs R(q) R(p)")
    assert_close(moved[..., 7:], x[..., 7:], what="body-frame velocities invariant")


@per_backend
@SHAPES
@given(seed=SEEDS, small=st.booleans())
@PROP
def test_group_axioms(backend, batch, seed, small):
    """Identity, inverse, associativity of compose, and phi_{g1 g2} = phi_{g1} phi_{g2}, at
    random and at near-identity elements (angles 1e-9 .. 1e-3)."""
    rng = np.random.default_rng(seed)
    B = Backend("pose", backend)
    g1, g2, g3 = (pose_group(quaternion_of(*axis_angle(rng, batch, small)), rng.standard_normal(batch + (3,)))
                  for _ in range(3))
    x = pose_states(rng, batch)
    e = np.broadcast_to(np.array([1.0, 0, 0, 0, 0, 0, 0]), g1.shape)
    assert_close(B("compose", g1, e), g1, what="g e")
    assert_close(B("compose", e, g1), g1, what="e g")
    assert_close(B("compose", g1, B("inverse", g1)), e, what="g g^-1")
    assert_close(B("compose", B("inverse", g1), g1), e, what="g^-1 g")
    assert_close(B("inverse", g1)[..., Q], g1[..., Q] * np.array([1, -1, -1, -1]), what="inverse is the conjugate")
    assert_close(B("compose", B("compose", g1, g2), g3), B("compose", g1, B("compose", g2, g3)),
                 what="associativity")
    assert_close(B("phi", B("compose", g1, g2), x), B("phi", g1, B("phi", g2, x)), what="phi_{g1 g2}")
    assert_close(B("phi", e, x), x, what="phi_e")
    norm = np.linalg.norm(B("compose", g1, g2)[..., Q], axis=-1)
    assert_close(norm, np.ones(batch), what="|q1 q2| = 1")


@per_backend
def test_compose_broadcasts(backend):
    rng = np.random.default_rng(3)
    B = Backend("pose", backend)
    g1 = pose_group(quaternion_of(*axis_angle(rng, (2, 1))), rng.standard_normal((2, 1, 3)))
    g2 = pose_group(quaternion_of(*axis_angle(rng, (3,))), rng.standard_normal((3, 3)))
    out = B("compose", g1, g2)
    assert out.shape == (2, 3, 7)
    assert_close(out[1, 2], B("compose", g1[1, 0], g2[2]), what="broadcast row")


@per_backend
@given(seed=SEEDS)
@PROP
def test_double_cover(backend, seed):
    """q and -q: the same rotation of vectors, opposite attitude quaternions; gamma(-p) = -gamma(p)
    for the attitude part, and both frames move the state to the same canonical position."""
    rng = np.random.default_rng(seed)
    B = Backend("pose", backend)
    x = pose_states(rng, (6,))
    g = pose_group(quaternion_of(*axis_angle(rng, (6,))), rng.standard_normal((6, 3)))
    flipped = g * np.array([-1, -1, -1, -1, 1, 1, 1])
    a, b = B("phi", g, x), B("phi", flipped, x)
    assert_close(b[..., 4:], a[..., 4:], what="R(-q) v vs R(q) v")
    assert_close(b[..., Q], -a[..., Q], what="(-q) * p vs -(q * p)")
    y = x * np.array([-1, -1, -1, -1] + [1] * 9)  # the same pose, the other sign of its attitude
    gam, gam_y = B("gamma", x), B("gamma", y)
    assert_close(gam_y[..., Q], -gam[..., Q], what="gamma(-p) vs -gamma(p)")
    assert_close(B("phi", gam_y, y)[..., 4:], B("phi", gam, x)[..., 4:], what="canonical position, both signs")
    assert_close(B("rho", y), B("rho", x), what="rho(-p) vs rho(p)")


@per_backend
def test_gamma_continuous_across_the_sign_of_p_w(backend):
    """Along a smooth path of attitudes crossing p_w = 0 (and back to -p), gamma moves by O(step):
    no seam, no jump of sign, unlike a w >= 0 canonicalisation would."""
    B = Backend("attitude", backend)
    t = np.linspace(0.0, 2 * np.pi, 2001)  # p goes to -p: the rotation angle passes pi (p_w = 0)
    n = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    p = quaternion_of(np.broadcast_to(n, (len(t), 3)), t)
    gam = B("gamma", p)
    assert np.all(np.isfinite(gam))
    assert np.abs(np.diff(gam, axis=0)).max() < 2 * (t[1] - t[0])
    assert_close(B("phi", gam, p), np.broadcast_to([1.0, 0, 0, 0], p.shape), what="gamma(p) * p = 1")


@per_backend
def test_sample_group_uniform_on_so3(backend):
    """The sampled rotations move a fixed vector uniformly over the sphere: mean 0, second
    moments I/3; q_w >= 0; the attitude moved by them is uniform as well (q * 1 = q)."""
    import torch

    B = Backend("pose", backend)
    m = B.mod
    n = 20000
    g = (m.sample_group(n, np.random.default_rng(0)) if backend == "numpy"
         else m.sample_group(n, torch.Generator().manual_seed(0), dtype=torch.float64).numpy())
    assert g.shape == (n, 7) and np.all(g[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(g[:, Q], axis=1), 1.0, rtol=1e-12)
    x = np.zeros((n, 13))
    x[:, 0], x[:, 6] = 1.0, 1.0  # identity attitude, position e_z
    v = B("phi", g * np.array([1, 1, 1, 1, 0, 0, 0]), x)[:, POS]
    assert np.abs(v.mean(axis=0)).max() < 0.02
    assert np.abs(v.T @ v / n - np.eye(3) / 3).max() < 0.02


@given(seed=SEEDS, small=st.booleans())
@PROP
def test_numpy_and_torch_agree_near_identity(seed, small):
    rng = np.random.default_rng(seed)
    N, T = Backend("pose", "numpy"), Backend("pose", "torch")
    g = pose_group(quaternion_of(*axis_angle(rng, (6,), small)), 1e-6 * rng.standard_normal((6, 3)))
    x = pose_states(rng, (6,))
    for name, args in {"phi": (g, x), "compose": (g, g[::-1]), "inverse": (g,), "gamma": (x,),
                       "reconstruct": (x, 1e-6 * rng.standard_normal(x.shape))}.items():
        assert_close(T(name, *args), N(name, *args), tol=1e-13, what=f"{name}: torch vs numpy")
