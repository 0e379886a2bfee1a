"""Test metrics for learned dynamics models (any :class:`cartan.nn.Dynamics`).

All errors are formed in float64 (the model predicts in its own dtype; the error is taken as
predicted delta minus true delta, so float32 rounding of x itself does not enter). Angle
components (the model's ``angles``: its frame's angle states, or those a plain model was given)
follow :mod:`cartan.circle`: errors and deltas are differences on the circle, rollout states
are wrapped to (-pi, pi]:

* :func:`one_step_error`: the paper's test **observation error**, mean over transitions of the
  sum over state dims of ``(x'_pred - x')^2``;
* :func:`per_component_error`: the same per state dimension (n,) (its sum is the former);
* :func:`rollout_error`: open-loop error at horizons H: from every step t of an episode with at
  least H recorded steps ahead, the model is iterated H times on the recorded controls
  ``u_t .. u_{t+H-1}`` and compared with the recorded state ``x_{t+H}``; mean over starts of
  the sum over dims of the squared error, per H;
* :func:`gaussian_nll`: mean negative log-likelihood of the true delta under the model's
  ``predict_distribution`` (a full-covariance Gaussian; ensembles only);
* :func:`covariance_equivariance_error`: for an ensemble, how far ``Sigma(phi_g x, psi_g u)`` is
  from ``D Sigma(x, u) D^T`` (D the Jacobian of phi_g at the predicted next state): ~1e-16 for
  :class:`cartan.nn.EquivariantEnsemble` by construction, O(1) for the baseline ensemble;
* :func:`equivariance_errors`: :func:`cartan.nn.equivariance_error` (re-exported here as
  :func:`equivariance_error`) with group elements drawn within the data's range
  (:func:`cartan.nn.group_scale`) and with the wide scale 1.0.
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD

from cartan import circle
from cartan.loader import load_frame
from cartan.nn import equivariance_error, group_scale, sample_group

__all__ = ["one_step_error", "per_component_error", "rollout_error", "gaussian_nll",
           "equivariance_error", "equivariance_errors", "covariance_equivariance_error"]

_BATCH = 16384  # rows per model call


def _f64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def _model_dtype(model) -> torch.dtype:
    return model.in_mean.dtype


def _angles(model) -> tuple:
    """The model's angle components (:mod:`cartan.circle`); none for a model without them."""
    return tuple(getattr(model, "angles", ()))


@torch.no_grad()
def _squared_errors(model, x, u, x_next, batch: int = _BATCH) -> torch.Tensor:
    """(N, n) float64: (predicted delta - true delta)^2 per transition and dim."""
    x, u, x_next = _f64(x), _f64(u), _f64(x_next)
    dtype = _model_dtype(model)
    angles = _angles(model)
    out = torch.empty_like(x)
    for i in range(0, x.shape[0], batch):
        xb, ub = x[i:i + batch], u[i:i + batch]
        delta = model(xb.to(dtype), ub.to(dtype)).to(torch.float64)
        out[i:i + batch] = circle.difference(delta, x_next[i:i + batch] - xb, angles) ** 2
    return out


def one_step_error(model, x, u, x_next) -> float:
    """Mean over transitions of the sum over state dims of (predicted x' - true x')^2."""
    if len(x) == 0:
        raise ValueError("one_step_error: no transitions")
    return float(_squared_errors(model, x, u, x_next).sum(dim=-1).mean())


def per_component_error(model, x, u, x_next) -> np.ndarray:
    """(n,) float64: mean over transitions of (predicted x'_i - true x'_i)^2 per state dim."""
    if len(x) == 0:
        raise ValueError("per_component_error: no transitions")
    return _squared_errors(model, x, u, x_next).mean(dim=0).numpy()


def _segments(x: np.ndarray, x_next: np.ndarray, episode: np.ndarray) -> list[np.ndarray]:
    """Row indices of each run of consecutive recorded steps: rows of one episode, in data
    order, where each row's x is the previous row's x_next (a break there starts a new run)."""
    order = np.argsort(episode, kind="stable")
    ep = episode[order]
    same_ep = ep[1:] == ep[:-1]
    chained = np.all(np.isclose(x[order[1:]], x_next[order[:-1]], rtol=1e-9, atol=1e-12), axis=1)
    cuts = np.flatnonzero(~(same_ep & chained)) + 1
    return np.split(order, cuts)


def _chained_from_states(x: np.ndarray, u, episode: np.ndarray):
    """(x, u, x_next, episode) with x_next[t] = x of the next row of t's episode (rows in data
    order); the last row of each episode is dropped."""
    order = np.argsort(episode, kind="stable")
    keep = order[:-1][episode[order[1:]] == episode[order[:-1]]]
    nxt = order[1:][episode[order[1:]] == episode[order[:-1]]]
    return x[keep], np.asarray(u, dtype=np.float64)[keep], x[nxt], episode[keep]


@torch.no_grad()
def rollout_error(model, x, u, x_next, episode=None, horizons=(5, 10, 25),
                  max_starts: int | None = None) -> dict[int, float]:
    """Open-loop rollout error per horizon: ``{H: mean over starts of sum over dims of
    (x_pred_{t+H} - x_{t+H})^2}``.

    x (N, n), u (N, m), x_next (N, n), episode (N,) (a :class:`~cartan.harness.data.Dataset`'s
    arrays). A start is any row t whose episode has H consecutive recorded steps from t on
    (``x_next`` of row t+H-1 is the target); the model is iterated on the recorded controls,
    all starts at once (one model call per step); an ensemble is iterated on its mean delta
    (``model(x, u)``, no sampling). ``max_starts``: at most this many starts,
    evenly spaced over the valid ones, per horizon (None: all). A horizon no episode reaches
    gives NaN.

    ``rollout_error(model, x, u, episode, horizons=...)`` (x_next left out, the episode ids in
    its place: a 1-D array) takes the target of row t's step from row t + 1 of the same
    episode, so the last transition of each episode is not used.
    """
    if episode is None:
        if np.ndim(x_next) != 1:
            raise ValueError("rollout_error: pass (model, x, u, x_next, episode) or (model, x, u, "
                             "episode); got no 1-D episode array")
        x, u, x_next, episode = _chained_from_states(np.asarray(x, dtype=np.float64), u,
                                                     np.asarray(x_next))
    x, u, x_next = (np.asarray(a, dtype=np.float64) for a in (x, u, x_next))
    episode = np.asarray(episode)
    horizons = tuple(int(h) for h in horizons)
    if not horizons or min(horizons) < 1:
        raise ValueError(f"rollout_error: horizons must be positive integers, got {horizons}")
    segs = _segments(x, x_next, episode) if len(x) else []
    # every start of every run, with the number of recorded steps ahead of it
    flat = np.concatenate(segs) if segs else np.zeros(0, dtype=np.int64)  # rows, run by run
    ahead = (np.concatenate([np.arange(len(s), 0, -1) for s in segs]) if segs
             else np.zeros(0, dtype=np.int64))  # recorded steps from each row to its run's end
    pos = np.arange(len(flat))  # a start's position in flat; pos + k is its k-th step
    dtype = _model_dtype(model)
    angles = _angles(model)
    result: dict[int, float] = {}
    for h in horizons:
        valid = pos[ahead >= h]
        if max_starts is not None and len(valid) > max_starts:
            valid = valid[np.linspace(0, len(valid) - 1, int(max_starts)).round().astype(int)]
        if len(valid) == 0:
            result[h] = math.nan
            continue
        total = 0.0
        for i in range(0, len(valid), _BATCH):
            chunk = valid[i:i + _BATCH]
            state = torch.as_tensor(x[flat[chunk]], dtype=torch.float64)
            for k in range(h):
                uk = torch.as_tensor(u[flat[chunk + k]], dtype=torch.float64)
                state = circle.on_circle(state + model(state.to(dtype), uk.to(dtype)).to(torch.float64), angles)
            target = torch.as_tensor(x_next[flat[chunk + h - 1]], dtype=torch.float64)
            total += float((circle.difference(state, target, angles) ** 2).sum())
        result[h] = total / len(valid)
    return result


@torch.no_grad()
def gaussian_nll(model, x, u, x_next, jitter: float = 1e-10) -> float:
    """Mean over transitions of -log N(x' - x; mean, cov) with (mean, cov) =
    ``model.predict_distribution(x, u)`` (full covariance, float64). ``jitter`` times the mean
    of the diagonal is added to the diagonal (numerical safety only)."""
    if not hasattr(model, "predict_distribution"):
        raise ValueError(f"gaussian_nll: a {type(model).__name__} has no predict_distribution "
                         f"(use a probabilistic ensemble)")
    x, u, x_next = _f64(x), _f64(u), _f64(x_next)
    if x.shape[0] == 0:
        raise ValueError("gaussian_nll: no transitions")
    dtype = _model_dtype(model)
    angles = _angles(model)
    n = x.shape[-1]
    total = 0.0
    batch = max(1, _BATCH // max(n, 1))  # the covariance is n x n per row
    for i in range(0, x.shape[0], batch):
        xb, ub = x[i:i + batch], u[i:i + batch]
        mean, cov = model.predict_distribution(xb.to(dtype), ub.to(dtype))
        mean, cov = mean.to(torch.float64), cov.to(torch.float64)
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        diag = cov.diagonal(dim1=-2, dim2=-1).mean(dim=-1)
        cov = cov + (jitter * diag)[:, None, None] * torch.eye(n, dtype=torch.float64)
        chol = torch.linalg.cholesky(cov)
        r = circle.difference(x_next[i:i + batch] - xb, mean, angles)
        w = torch.linalg.solve_triangular(chol, r.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2 * torch.log(chol.diagonal(dim1=-2, dim2=-1)).sum(dim=-1)
        total += float((0.5 * (w ** 2).sum(dim=-1) + 0.5 * logdet + 0.5 * n * math.log(2 * math.pi)).sum())
    return total / x.shape[0]


def equivariance_errors(model, frame, x, u, generator: torch.Generator, n_group: int = 8,
                        scale=None) -> dict[str, dict]:
    """``{"in_range": ..., "wide": ...}``, each :func:`cartan.nn.equivariance_error`'s
    ``{"mean", "max", "relative"}``: group elements drawn with ``scale`` (default
    ``group_scale(frame, x)``, the spread of gamma over these states) and with scale 1.0 (in
    observation units; far outside the data for parking's translations). The same generator
    draws both, in that order."""
    if scale is None:
        scale = group_scale(frame, x)
    return {"in_range": equivariance_error(model, frame, x, u, generator, n_group, scale=scale),
            "wide": equivariance_error(model, frame, x, u, generator, n_group, scale=1.0)}


def _phi_jacobian(frame, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """D[b] = d phi(g[b], x) / d x at x[b] (B, n, n), forward-mode autograd (n directions in
    one call on n copies of each row)."""
    b, n = x.shape
    xs = x.unsqueeze(1).expand(b, n, n).contiguous()
    gs = g.unsqueeze(1).expand(b, n, g.shape[-1]).contiguous()
    eye = torch.eye(n, dtype=x.dtype).expand(b, n, n).contiguous()
    with torch.no_grad(), fwAD.dual_level():
        tangent = fwAD.unpack_dual(frame.phi(gs, fwAD.make_dual(xs, eye))).tangent
    return tangent.transpose(-1, -2)


@torch.no_grad()
def covariance_equivariance_error(model, frame, x, u, generator: torch.Generator,
                                  n_group: int = 8, scale=1.0) -> dict:
    """For a model with ``predict_distribution``: ``max |Sigma(phi_g x, psi_g u) - D Sigma(x, u)
    D^T|`` per sample, relative to ``max |D Sigma D^T|``, with D the Jacobian of phi_g at the
    predicted next state x + mean(x, u) (the push-forward of the predicted distribution),
    for ``n_group`` random g per sample drawn with ``scale`` (as :func:`cartan.nn.sample_group`).
    Returns ``{"mean", "max"}`` of that relative error over all (g, x), in the model's dtype."""
    if not hasattr(model, "predict_distribution"):
        raise ValueError(f"covariance_equivariance_error: a {type(model).__name__} has no "
                         f"predict_distribution (use a probabilistic ensemble)")
    if not isinstance(frame, ModuleType):
        frame = load_frame(frame, "torch")
    x, u = model._cast(x, u)
    mean, cov = model.predict_distribution(x, u)
    errs = []
    for _ in range(n_group):
        g = sample_group(frame, x.shape[0], generator, scale, dtype=x.dtype)
        _, cov_g = model.predict_distribution(frame.phi(g, x), frame.psi(g, u))
        d = _phi_jacobian(frame, g, x + mean)
        expected = d @ cov @ d.transpose(-1, -2)
        size = expected.abs().amax(dim=(-2, -1)).clamp_min(1e-300)
        errs.append((cov_g - expected).abs().amax(dim=(-2, -1)) / size)
    e = torch.cat(errs)
    return {"mean": float(e.mean()), "max": float(e.max())}
