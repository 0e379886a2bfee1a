"""Hand-written vectorized canonicalize/reconstruct, from the paper's equations, for benchmarks.

These are what a careful engineer would write by hand for the paper's systems, without cartan:

* car (Example 1): rho(x) = (h_y v_y + h_z v_z, -h_z v_y + h_y v_z), psi = identity; and, the
  action being linear in x apart from the translation, Delta F = phi_{gamma(x)}^-1(delta_bar) is
  the rotation back by the heading: each (y, z), (v_y, v_z), (h_y, h_z) pair of delta_bar is
  multiplied by R(heading) = [[h_y, -h_z], [h_z, h_y]].
* parking (Section IV-A): two cars, each as Example 1 in its own frame; the goals are dropped
  from rho (each goal has its own SE(2) and a velocity translation, specs/goal.yaml), and each
  goal's delta is rotated back by its own heading, like a car's: four blocks of three pairs.
* reacher (Section IV-B): the paper's rho
  (x2, x4, x7, x8, x1 (x9 + x5) + x3 (x10 + x6), -x3 (x9 + x5) + x1 (x10 + x6)),
  and Delta F = rotation back by the first joint angle, R = [[x1, -x3], [x3, x1]], of the
  pairs (x1, x3), (x5, x6), (x9, x10) of delta_bar; the other components pass through.

Two variants per backend, both benchmarked, the faster one is used as the reference:

* ``cols``: slicing and column arithmetic on views, rotation pairs grouped so one expression
  covers all pairs that share a rotation (numpy writes into one preallocated output with
  ``out=``; torch uses ``torch.stack``/``torch.cat`` so that autograd works, as training needs).
* ``einsum``: the rotation as a (..., 2, 2) matrix applied with einsum.

All functions take any leading batch shape (state and delta_bar of the same batch shape) and keep
dtype (and, for torch, device and autograd).
"""

from __future__ import annotations

import numpy as np
import torch

# ------------------------------------------------------------------------------- numpy, cols


def _np_rotate_pairs(c, s, a, b, o0, o1, inverse=False):
    """o0, o1 = R(c, s) (a, b) (or R^T with inverse=True), written into the given views."""
    if inverse:
        np.multiply(a, c, out=o0)
        o0 += b * s
        np.multiply(b, c, out=o1)
        o1 -= a * s
    else:
        np.multiply(a, c, out=o0)
        o0 -= b * s
        np.multiply(a, s, out=o1)
        o1 += b * c


def car_canonicalize_np(state, control):
    batch = state.shape[:-1]
    out = np.empty(batch + (2,), dtype=state.dtype)
    _np_rotate_pairs(state[..., 4], state[..., 5], state[..., 2], state[..., 3],
                     out[..., 0], out[..., 1], inverse=True)
    return out, control


def car_reconstruct_np(state, delta_bar):
    batch = delta_bar.shape[:-1]
    out = np.empty(batch + (3, 2), dtype=np.result_type(state, delta_bar))
    d = delta_bar.reshape(batch + (3, 2))  # the (y, z), (v_y, v_z), (h_y, h_z) pairs
    c = state[..., 4, None]
    s = state[..., 5, None]
    _np_rotate_pairs(c, s, d[..., 0], d[..., 1], out[..., 0], out[..., 1])
    return out.reshape(batch + (6,))


def parking_canonicalize_np(state, control):
    batch = state.shape[:-1]
    cars = state[..., :12].reshape(batch + (2, 6))  # car1, car2
    out = np.empty(batch + (2, 2), dtype=state.dtype)
    _np_rotate_pairs(cars[..., 4], cars[..., 5], cars[..., 2], cars[..., 3],
                     out[..., 0], out[..., 1], inverse=True)
    return out.reshape(batch + (4,)), control


def parking_reconstruct_np(state, delta_bar):
    batch = delta_bar.shape[:-1]
    out = np.empty(batch + (24,), dtype=np.result_type(state, delta_bar))
    blocks = state.reshape(batch + (4, 6))  # car1, car2, goal1, goal2
    c = blocks[..., 4, None]  # (..., 4, 1): per block, broadcast over its 3 pairs
    s = blocks[..., 5, None]
    d = delta_bar.reshape(batch + (4, 3, 2))
    o = out.reshape(batch + (4, 3, 2))
    assert np.shares_memory(o, out)
    _np_rotate_pairs(c, s, d[..., 0], d[..., 1], o[..., 0], o[..., 1])
    return out


def reacher_canonicalize_np(state, control):
    batch = state.shape[:-1]
    out = np.empty(batch + (6,), dtype=state.dtype)
    out[..., 0] = state[..., 1]
    out[..., 1] = state[..., 3]
    out[..., 2:4] = state[..., 6:8]
    p = state[..., 8] + state[..., 4]  # x9 + x5
    q = state[..., 9] + state[..., 5]  # x10 + x6
    _np_rotate_pairs(state[..., 0], state[..., 2], p, q, out[..., 4], out[..., 5], inverse=True)
    return out, control


def reacher_reconstruct_np(state, delta_bar):
    batch = delta_bar.shape[:-1]
    out = np.empty(batch + (11,), dtype=np.result_type(state, delta_bar))
    c = state[..., 0, None]
    s = state[..., 2, None]
    # pairs (x1, x3), (x5, x6), (x9, x10): first members at 0, 4, 8; second at 2, 5, 9
    i0, i1 = [0, 4, 8], [2, 5, 9]
    a, b = delta_bar[..., i0], delta_bar[..., i1]  # fancy indexing: small copies
    out[..., i0] = a * c - b * s
    out[..., i1] = a * s + b * c
    out[..., [1, 3, 6, 7, 10]] = delta_bar[..., [1, 3, 6, 7, 10]]
    return out


# ------------------------------------------------------------------------------ numpy, einsum


def _np_rot(c, s):
    """(..., 2, 2) rotation matrices [[c, -s], [s, c]]."""
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def car_canonicalize_np_einsum(state, control):
    R = _np_rot(state[..., 4], state[..., 5])
    return np.einsum("...ji,...j->...i", R, state[..., 2:4]), control


def car_reconstruct_np_einsum(state, delta_bar):
    batch = delta_bar.shape[:-1]
    R = _np_rot(state[..., 4], state[..., 5])
    d = delta_bar.reshape(batch + (3, 2))
    return np.einsum("...ij,...pj->...pi", R, d).reshape(batch + (6,))


def parking_canonicalize_np_einsum(state, control):
    batch = state.shape[:-1]
    cars = state[..., :12].reshape(batch + (2, 6))
    R = _np_rot(cars[..., 4], cars[..., 5])  # (..., 2, 2, 2)
    return np.einsum("...kji,...kj->...ki", R, cars[..., 2:4]).reshape(batch + (4,)), control


def parking_reconstruct_np_einsum(state, delta_bar):
    batch = delta_bar.shape[:-1]
    blocks = state.reshape(batch + (4, 6))
    R = _np_rot(blocks[..., 4], blocks[..., 5])
    d = delta_bar.reshape(batch + (4, 3, 2))
    return np.einsum("...kij,...kpj->...kpi", R, d).reshape(batch + (24,))


def reacher_canonicalize_np_einsum(state, control):
    R = _np_rot(state[..., 0], state[..., 2])
    pq = state[..., 8:10] + state[..., 4:6]
    rot = np.einsum("...ji,...j->...i", R, pq)
    return np.concatenate([state[..., [1, 3, 6, 7]], rot], -1), control


def reacher_reconstruct_np_einsum(state, delta_bar):
    R = _np_rot(state[..., 0], state[..., 2])
    i0, i1 = [0, 4, 8], [2, 5, 9]
    pairs = np.stack([delta_bar[..., i0], delta_bar[..., i1]], -1)  # (..., 3, 2)
    rot = np.einsum("...ij,...pj->...pi", R, pairs)
    out = np.empty(delta_bar.shape, dtype=np.result_type(state, delta_bar))
    out[..., i0] = rot[..., 0]
    out[..., i1] = rot[..., 1]
    out[..., [1, 3, 6, 7, 10]] = delta_bar[..., [1, 3, 6, 7, 10]]
    return out


# ------------------------------------------------------------------------------- torch, cols


def _t_rot(c, s, a, b):
    return torch.stack((a * c - b * s, a * s + b * c), -1)


def _t_rot_inv(c, s, a, b):
    return torch.stack((a * c + b * s, b * c - a * s), -1)


def car_canonicalize_t(state, control):
    return _t_rot_inv(state[..., 4], state[..., 5], state[..., 2], state[..., 3]), control


def car_reconstruct_t(state, delta_bar):
    d = delta_bar.unflatten(-1, (3, 2))
    c, s = state[..., 4:5], state[..., 5:6]
    return _t_rot(c, s, d[..., 0], d[..., 1]).flatten(-2)


def parking_canonicalize_t(state, control):
    cars = state[..., :12].unflatten(-1, (2, 6))
    return _t_rot_inv(cars[..., 4], cars[..., 5], cars[..., 2], cars[..., 3]).flatten(-2), control


def parking_reconstruct_t(state, delta_bar):
    blocks = state.unflatten(-1, (4, 6))  # car1, car2, goal1, goal2
    c, s = blocks[..., 4:5], blocks[..., 5:6]  # (..., 4, 1)
    d = delta_bar.unflatten(-1, (4, 3, 2))
    return _t_rot(c, s, d[..., 0], d[..., 1]).flatten(-3)


def reacher_canonicalize_t(state, control):
    x = state
    p = x[..., 8] + x[..., 4]
    q = x[..., 9] + x[..., 5]
    c, s = x[..., 0], x[..., 2]
    return torch.stack((x[..., 1], x[..., 3], x[..., 6], x[..., 7], c * p + s * q, c * q - s * p), -1), control


def reacher_reconstruct_t(state, delta_bar):
    d = delta_bar
    c, s = state[..., 0], state[..., 2]
    a0, b0, a1, b1, a2, b2 = d[..., 0], d[..., 2], d[..., 4], d[..., 5], d[..., 8], d[..., 9]
    return torch.stack((
        a0 * c - b0 * s, d[..., 1], a0 * s + b0 * c, d[..., 3],
        a1 * c - b1 * s, a1 * s + b1 * c, d[..., 6], d[..., 7],
        a2 * c - b2 * s, a2 * s + b2 * c, d[..., 10],
    ), -1)


# ------------------------------------------------------------------------------ torch, einsum


def _t_R(c, s):
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def car_canonicalize_t_einsum(state, control):
    R = _t_R(state[..., 4], state[..., 5])
    return torch.einsum("...ji,...j->...i", R, state[..., 2:4]), control


def car_reconstruct_t_einsum(state, delta_bar):
    R = _t_R(state[..., 4], state[..., 5])
    return torch.einsum("...ij,...pj->...pi", R, delta_bar.unflatten(-1, (3, 2))).flatten(-2)


def parking_canonicalize_t_einsum(state, control):
    cars = state[..., :12].unflatten(-1, (2, 6))
    R = _t_R(cars[..., 4], cars[..., 5])
    return torch.einsum("...kji,...kj->...ki", R, cars[..., 2:4]).flatten(-2), control


def parking_reconstruct_t_einsum(state, delta_bar):
    blocks = state.unflatten(-1, (4, 6))
    R = _t_R(blocks[..., 4], blocks[..., 5])
    d = delta_bar.unflatten(-1, (4, 3, 2))
    return torch.einsum("...kij,...kpj->...kpi", R, d).flatten(-3)


def reacher_canonicalize_t_einsum(state, control):
    x = state
    R = _t_R(x[..., 0], x[..., 2])
    rot = torch.einsum("...ji,...j->...i", R, x[..., 8:10] + x[..., 4:6])
    return torch.cat((x[..., 1:2], x[..., 3:4], x[..., 6:8], rot), -1), control


def reacher_reconstruct_t_einsum(state, delta_bar):
    d = delta_bar
    R = _t_R(state[..., 0], state[..., 2])
    pairs = torch.stack((d[..., [0, 4, 8]], d[..., [2, 5, 9]]), -1)
    rot = torch.einsum("...ij,...pj->...pi", R, pairs)  # (..., 3, 2)
    return torch.stack((rot[..., 0, 0], d[..., 1], rot[..., 0, 1], d[..., 3], rot[..., 1, 0], rot[..., 1, 1],
                        d[..., 6], d[..., 7], rot[..., 2, 0], rot[..., 2, 1], d[..., 10]), -1)


# --------------------------------------------------------------------------------- registry

REFERENCE = {
    # (spec, backend) -> {variant: (canonicalize(state, control) -> (reduced, control),
    #                               reconstruct(state, delta_bar) -> delta)}
    ("car", "numpy"): {"cols": (car_canonicalize_np, car_reconstruct_np),
                       "einsum": (car_canonicalize_np_einsum, car_reconstruct_np_einsum)},
    ("parking", "numpy"): {"cols": (parking_canonicalize_np, parking_reconstruct_np),
                           "einsum": (parking_canonicalize_np_einsum, parking_reconstruct_np_einsum)},
    ("reacher", "numpy"): {"cols": (reacher_canonicalize_np, reacher_reconstruct_np),
                           "einsum": (reacher_canonicalize_np_einsum, reacher_reconstruct_np_einsum)},
    ("car", "torch"): {"cols": (car_canonicalize_t, car_reconstruct_t),
                       "einsum": (car_canonicalize_t_einsum, car_reconstruct_t_einsum)},
    ("parking", "torch"): {"cols": (parking_canonicalize_t, parking_reconstruct_t),
                           "einsum": (parking_canonicalize_t_einsum, parking_reconstruct_t_einsum)},
    ("reacher", "torch"): {"cols": (reacher_canonicalize_t, reacher_reconstruct_t),
                           "einsum": (reacher_canonicalize_t_einsum, reacher_reconstruct_t_einsum)},
}


def canonicalize(spec, backend, variant="cols"):
    return REFERENCE[(spec, backend)][variant][0]


def reconstruct(spec, backend, variant="cols"):
    return REFERENCE[(spec, backend)][variant][1]
