"""The one angle rule: angle components live on the circle.

A state component declared ``{name: theta, kind: angle}`` is a point of the circle: theta and
theta + 2 pi are the same state. Everywhere cartan handles states numerically (the models'
predictions and training targets, the metrics, augmentation, rollouts, planning and the
symmetry check) it follows one rule:

* predictions of an angle component are wrapped to (-pi, pi] (:func:`wrap`), so ``predict_next``,
  a rollout's states and what a planner's reward sees are single-valued;
* differences of an angle component (a delta, an error, a residual) are taken on the circle:
  ``wrap(a - b)``, the signed shortest turn from b to a (:func:`difference`). A delta of
  2 pi - 0.01 is the turn -0.01; an error of 2 pi is no error.

Which components are angles is read off the frame module itself (:func:`state_angles`): its
``phi`` returns an angle state read back with atan2, so at the identity element it moves
x + 2 pi back into (-pi, pi], and it leaves every other component exactly as it is (the
identity axiom, checked at derivation). So any frame module (derived, generated, hand-written
to the contract) tells its angles, and numpy and torch modules agree; a hand-written module
without ``phi`` (a model needs only canonicalize, reconstruct and reduce_delta) has none.

Everything here takes numpy arrays or torch tensors and returns the same kind; an empty
``angles`` returns its input unchanged (no arithmetic at all), so specs without angle states
(parking, Reacher, Ant) compute exactly what they computed before this rule.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["state_angles", "wrap", "on_circle", "difference"]

TWO_PI = 2 * math.pi


def _is_torch(a) -> bool:
    return type(a).__module__.startswith("torch")


def wrap(d):
    """``d`` modulo 2 pi in (-pi, pi] (numpy array or torch tensor, elementwise): d itself
    when it is there already; pi for -pi."""
    if _is_torch(d):
        import torch

        out = d - TWO_PI * torch.ceil((d - math.pi) / TWO_PI)
        return torch.where((d > -math.pi) & (d <= math.pi), d, out)
    d = np.asarray(d, dtype=np.float64) if not isinstance(d, np.ndarray) else d
    out = d - TWO_PI * np.ceil((d - math.pi) / TWO_PI)
    return np.where((d > -math.pi) & (d <= math.pi), d, out)


def on_circle(values, angles):
    """``values`` (..., n) with its angle components (indices ``angles``) wrapped to
    (-pi, pi]; ``values`` itself when ``angles`` is empty."""
    angles = tuple(angles)
    if not angles:
        return values
    if _is_torch(values):
        out = values.clone()
    else:
        out = np.array(values, copy=True)
        if not np.issubdtype(out.dtype, np.floating):
            out = out.astype(np.float64)
    out[..., list(angles)] = wrap(out[..., list(angles)])
    return out


def difference(a, b, angles):
    """``a - b`` (..., n), angle components (indices ``angles``) on the circle: wrap(a - b)."""
    return on_circle(a - b, angles)


_PROBE = 0.25  # the probe state's components: 0.25 + 2 pi, 0.25 - 2 pi (any value works)


def state_angles(frame) -> tuple[int, ...]:
    """The indices of ``frame``'s angle-valued state components (the spec's ``kind: angle``
    states), numpy or torch frame module.

    Read off ``phi`` at the identity element (0 for real and angle parameters, 1 for positive
    ones, (1, 0, 0, 0) for each quaternion): it returns x unchanged in every component that is
    not an angle, and an angle wrapped into (-pi, pi], so probe states 0.25 +- 2 pi come back
    moved by 2 pi exactly in the angle components. Cached per module."""
    key = id(frame)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is frame:
        return hit[1]
    if not (hasattr(frame, "phi") and hasattr(frame, "PARAM_KINDS")):
        return ()  # a hand-written module with only what a model uses: no angles known
    n = len(frame.STATE_NAMES)
    identity = np.zeros(len(frame.PARAM_KINDS))
    run = 0
    for j, kind in enumerate(frame.PARAM_KINDS):
        run = run + 1 if kind == "quaternion" else 0
        if kind == "positive" or (kind == "quaternion" and run % 4 == 1):
            identity[j] = 1.0
    moved = np.zeros(n, dtype=bool)
    for shift in (TWO_PI, -TWO_PI):
        probe = np.full((1, n), _PROBE + shift)
        moved |= np.abs(_phi(frame, identity[None], probe)[0] - probe[0]) > math.pi
    angles = tuple(int(i) for i in np.flatnonzero(moved))
    _CACHE[key] = (frame, angles)
    return angles


def _phi(frame, g: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``frame.phi(g, x)`` as numpy, called with the module's own array type (``BACKEND``; a
    module without one is tried with tensors, then with arrays)."""
    backend = getattr(frame, "BACKEND", None)
    if backend in (None, "torch"):
        import torch

        try:
            return frame.phi(torch.from_numpy(g), torch.from_numpy(x)).detach().cpu().numpy()
        except TypeError:
            if backend == "torch":
                raise
    return np.asarray(frame.phi(g, x))


_CACHE: dict[int, tuple] = {}
