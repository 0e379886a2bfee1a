"""Training loop, model selection and early stopping for the harness's dynamics models.

``train`` runs Adam parameter updates on minibatches drawn (epoch-wise shuffling, without
replacement within an epoch) from a passed ``torch.Generator``; every ``eval_every`` updates
(and at update 0) it evaluates the paper's observation error on the **validation** split:

    observation_error = mean over transitions of sum over state dims of (x'_pred - x')^2

It keeps the checkpoint with the lowest validation error (restored into the model at the end)
and stops early when the validation error has not improved by more than ``min_improvement``
(relative, on the best so far) for ``patience`` consecutive evaluations; ``updates`` caps the
run. A run that reaches the cap without stopping is *budget-bound*: its curve was still
improving by the criterion. The test split is never seen here (the caller measures it once, on
the selected checkpoint).

The loss is the model's own ``training_loss(z, t)`` on normalized inputs and targets from
``model.prepare`` (MSE for the deterministic models; per-member Gaussian NLL for the
probabilistic ensembles, each member on its own minibatch: ``z``, ``t`` then carry a leading
member axis ``(members, B, .)``). With ``augment=(frame, scale)`` every minibatch is moved by
random group elements of ``frame`` (one per transition, real parameters drawn with the
per-parameter ``scale``, i.e. within the data's range) before ``prepare``: the baseline
trained on augmented data; its normalization is fitted on one such augmented copy of the
training set.

Every training hyper-parameter is a field of :class:`~cartan.harness.config.TrainConfig`,
defined there once: Adam with lr 3e-4 and weight decay 1e-4 (the paper's authors' d3rlpy
settings), batch 256 for the deterministic arms (100 per member for the ensembles, set by the
experiment), evaluation every 500 updates, patience 5 evaluations at 1%. Normalization is
fitted on the training set before the first update. Nothing here touches the global RNG: pass
the generator; the caller sets torch's thread count.

Subnormals: an input that is constant in the training data (parking's parked car, for one)
normalizes to exactly zero, so weight decay alone acts on the weights that read it; over a long
run they and their Adam moments sink into the float32 subnormal range, where the CPU computes
slowly. With ``TrainConfig(flush_denormals=True)`` the CPU flushes subnormals to zero while
``train`` runs (:func:`flush_denormals`; off again on return): ``benchmarks/denormals.py``
measured 1.7-2.2x faster updates after 15,000 updates of parking's ensemble. It is off by
default because it is not bit-identical to IEEE arithmetic: the twins there agree to update
24,008 and then follow different trajectories, as a different summation order would make them
(the committed results are IEEE; two long parking runs rerun flushed, 62,000 and 91,000
updates, came out bit-identical).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from cartan import circle
from cartan.harness.config import TrainConfig
from cartan.harness.models import DynamicsModel

__all__ = ["TrainConfig", "History", "train", "observation_error", "as_arrays",
           "flush_denormals"]


@dataclass
class History:
    """Evaluation points of one training run, and where it was selected and stopped."""

    updates: list[int] = field(default_factory=list)
    val_error: list[float] = field(default_factory=list)  # validation observation error
    train_loss: list[float] = field(default_factory=list)  # mean loss since the previous point
    wall_s: list[float] = field(default_factory=list)  # seconds since the start of training
    best_update: int = 0  # the update of the selected (lowest validation error) checkpoint
    stopped_update: int = 0  # the last update made
    stop_reason: str = ""  # "patience" (early stopping) or "cap" (the updates budget)

    @property
    def best(self) -> float:
        """The selected checkpoint's validation error."""
        return float(self.val_error[self.updates.index(self.best_update)])

    @property
    def budget_bound(self) -> bool:
        """True when the run reached the cap still improving by the stopping criterion."""
        return self.stop_reason == "cap"

    def as_dict(self) -> dict:
        return {"updates": list(self.updates), "val_error": list(self.val_error),
                "train_loss": list(self.train_loss), "wall_s": list(self.wall_s),
                "best_update": self.best_update, "stopped_update": self.stopped_update,
                "stop_reason": self.stop_reason}


def as_arrays(data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, u, x_next) from a Dataset-like object (attributes x, u, x_next) or a 3-tuple."""
    if hasattr(data, "x_next"):
        return data.x, data.u, data.x_next
    x, u, x_next = data
    return x, u, x_next


@torch.no_grad()
def observation_error(model: DynamicsModel, x, u, x_next, batch: int = 16384) -> float:
    """Mean over transitions of the sum over state dims of (predicted x' - true x')^2.

    The prediction runs in the model's dtype; the error is formed in float64 as
    (predicted delta - true delta) so float32 rounding of x itself does not enter; angle
    components (the model's ``angles``) on the circle (:mod:`cartan.circle`).
    """
    x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    u = torch.as_tensor(np.asarray(u), dtype=torch.float64)
    x_next = torch.as_tensor(np.asarray(x_next), dtype=torch.float64)
    dtype = model.in_mean.dtype
    angles = tuple(getattr(model, "angles", ()))
    total = 0.0
    for i in range(0, x.shape[0], batch):
        xb, ub = x[i:i + batch], u[i:i + batch]
        delta = model(xb.to(dtype), ub.to(dtype)).to(torch.float64)
        err = circle.difference(delta, x_next[i:i + batch] - xb, angles)
        total += float((err ** 2).sum())
    return total / max(x.shape[0], 1)


def _adam(params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """Adam (L2 weight decay, as torch's and d3rlpy's Adam); the fused kernel where available
    (about 30% faster per update on CPU at these sizes, same arithmetic every run)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


def _trainable(model) -> list:
    """The parameters Adam updates: ``model.parameters_to_train()`` when the model defines it,
    else every parameter that requires a gradient (frames and normalization have none)."""
    own = getattr(model, "parameters_to_train", None)
    return list(own()) if callable(own) else [p for p in model.parameters() if p.requires_grad]


def _loss(model, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    own = getattr(model, "training_loss", None)
    return own(z, t) if callable(own) else torch.mean((model.net(z) - t) ** 2)


class _Augmenter:
    """Moves (x, u, x') by random group elements of ``frame`` drawn with per-parameter
    ``scale``: (phi_g x, psi_g u, phi_g x')."""

    def __init__(self, frame, scale, generator: torch.Generator):
        self.frame, self.generator = frame, generator
        self.scale = [float(s) for s in np.broadcast_to(np.asarray(scale, dtype=float),
                                                        (len(frame.PARAM_NAMES),))]

    def __call__(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor):
        from cartan.nn import transform_batch

        g = self.frame.sample_group(x.shape[0], generator=self.generator, scale=self.scale,
                                    dtype=x.dtype)  # the generated module's own sampler
        return transform_batch(self.frame, g, x, u, x_next)


@contextlib.contextmanager
def flush_denormals():
    """Within the block, this thread's CPU treats float32 subnormals as zero and flushes
    subnormal results to zero (``torch.set_flush_denormal``: x86 with SSE3, ARM; a no-op
    elsewhere); on exit, back to IEEE subnormals (torch's default). Yields whether the CPU
    supports it. The mode is per thread: work torch hands to its other intra-op threads keeps
    IEEE arithmetic (the experiment trains on one thread per process)."""
    supported = torch.set_flush_denormal(True)
    try:
        yield supported
    finally:
        if supported:
            torch.set_flush_denormal(False)


def train(model: DynamicsModel, train_data, val_data, config: TrainConfig | None = None,
          generator: torch.Generator | None = None, progress=False, fit_normalization=True,
          callback=None, augment=None, **overrides) -> History:
    """Train ``model`` (at most ``config.updates`` Adam steps, early stopping on ``val_data``),
    restore its best-on-validation checkpoint and return the evaluation history.

    train_data / val_data: Dataset-like (x, u, x_next attributes) or (x, u, x_next) tuples
    (arrays (N, n), (N, m), (N, n)).
    config: the hyper-parameters (default ``TrainConfig()``); keyword ``overrides`` replace
    single fields of it (``train(..., updates=400, lr=3e-3)``).
    generator: a seeded ``torch.Generator`` for the minibatch order and the augmentation's
    group elements (required for reproducibility; a generator seeded 0 is used when None).
    augment: ``(frame, scale)`` to train on minibatches moved by random group elements of the
    torch frame module ``frame`` (``scale``: a number or one per group parameter).
    progress: True for a tqdm bar, or a string used as its description.
    callback(update, val_error): called at every evaluation point.

    With ``config.flush_denormals`` the CPU flushes float32 subnormals to zero while it runs
    (:func:`flush_denormals`: faster late in long runs, not bit-identical to IEEE).
    """
    config = dataclasses.replace(config or TrainConfig(), **overrides)
    with flush_denormals() if config.flush_denormals else contextlib.nullcontext():
        return _train(model, train_data, val_data, config, generator, progress,
                      fit_normalization, callback, augment)


def _train(model, train_data, val_data, config: TrainConfig, generator, progress,
           fit_normalization, callback, augment) -> History:
    updates, eval_every = config.updates, config.eval_every
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    x, u, x_next = as_arrays(train_data)
    vx, vu, vxn = as_arrays(val_data)
    members = int(getattr(model, "members", 1))
    aug = None
    if augment is not None:
        aug = _Augmenter(augment[0], augment[1], generator)
        raw = [torch.as_tensor(np.asarray(a), dtype=torch.float64) for a in (x, u, x_next)]
        if fit_normalization:
            model.fit_normalization(*aug(*raw))
    elif fit_normalization:
        model.fit_normalization(x, u, x_next)
    if aug is None:
        z, t = model.prepare(x, u, x_next)  # normalized inputs/targets, computed once
        n = z.shape[0]
    else:
        n = raw[0].shape[0]
    if n == 0:
        raise ValueError("empty training set")
    batch_size = min(config.batch_size, n)
    opt = _adam(_trainable(model), config.lr, config.weight_decay)

    hist = History()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=updates, desc=progress if isinstance(progress, str) else "train",
                   leave=False, dynamic_ncols=True)
    start = time.perf_counter()
    best = {"error": float("inf"), "state": None}
    stop = {"reference": float("inf"), "stale": 0}

    def evaluate(step: int, loss_sum: float, loss_count: int) -> bool:
        """Record one evaluation; True when the stopping criterion is met."""
        model.eval()
        err = observation_error(model, vx, vu, vxn)
        model.train()
        hist.updates.append(step)
        hist.val_error.append(err)
        hist.train_loss.append(loss_sum / loss_count if loss_count else float("nan"))
        hist.wall_s.append(time.perf_counter() - start)
        if err < best["error"]:  # the selected checkpoint: the lowest validation error
            best["error"] = err
            best["state"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
            hist.best_update = step
        if err < stop["reference"] * (1.0 - config.min_improvement):
            stop["reference"], stop["stale"] = err, 0
        else:
            stop["stale"] += 1
        if bar is not None:
            bar.set_postfix(val_error=f"{err:.3g}")
        if callback is not None:
            callback(step, err)
        return stop["stale"] >= config.patience

    evaluate(0, 0.0, 0)
    perms = [torch.randperm(n, generator=generator) for _ in range(members)]
    pos = 0
    loss_sum, loss_count = 0.0, 0
    model.train()
    hist.stop_reason = "cap"
    step = 0
    for step in range(1, updates + 1):
        if pos + batch_size > n:
            perms = [torch.randperm(n, generator=generator) for _ in range(members)]
            pos = 0
        idx = [p[pos:pos + batch_size] for p in perms]
        pos += batch_size
        if aug is None:
            if members == 1:
                zb, tb = z[idx[0]], t[idx[0]]
            else:
                zb, tb = torch.stack([z[i] for i in idx]), torch.stack([t[i] for i in idx])
        else:
            flat = torch.cat(idx)
            zb, tb = model.prepare(*aug(*(a[flat] for a in raw)))
            if members > 1:
                zb, tb = zb.reshape(members, batch_size, -1), tb.reshape(members, batch_size, -1)
        loss = _loss(model, zb, tb)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_sum += float(loss.detach())
        loss_count += 1
        if bar is not None:
            bar.update(1)
        if step % eval_every == 0 or step == updates:
            if evaluate(step, loss_sum, loss_count):
                hist.stop_reason = "patience"
                break
            loss_sum, loss_count = 0.0, 0
    hist.stopped_update = step
    if bar is not None:
        bar.close()
    model.load_state_dict(best["state"])
    model.eval()
    return hist
