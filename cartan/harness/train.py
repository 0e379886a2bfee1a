"""Training loop and the paper's metric for the harness's dynamics models.

``train`` runs a fixed number of Adam parameter updates on minibatches drawn (epoch-wise
shuffling, without replacement within an epoch) from a passed ``torch.Generator``, and evaluates
the paper's **test observation error** every ``eval_every`` updates (and at update 0 and at the
end):

    observation_error = mean over test transitions of sum over state dims of (x'_pred - x')^2

The loss is the MSE between the network output and the normalized target, in the model's own
output space (raw deltas for the baseline, ``reduce_delta`` deltas for the symmetric model).

Every training hyper-parameter is a field of :class:`~cartan.harness.config.TrainConfig`,
defined there once:
Adam with lr 3e-4 and weight decay 1e-4 (the paper's authors' d3rlpy settings); batch size
256 (their code used 100; 256 halves the Python overhead per sample on CPU at the paper's
network sizes); 20,000 updates; an evaluation every 500 updates. Normalization is fitted on
the training set before the first update. Nothing here touches the global RNG: pass the
generator; the caller sets torch's thread count.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from cartan.harness.config import TrainConfig
from cartan.harness.models import DynamicsModel

__all__ = ["TrainConfig", "History", "train", "observation_error", "as_arrays"]


@dataclass
class History:
    """Evaluation points of one training run."""

    updates: list[int] = field(default_factory=list)
    test_error: list[float] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)  # mean loss since the previous point
    wall_s: list[float] = field(default_factory=list)  # seconds since the start of training

    @property
    def final(self) -> float:
        return self.test_error[-1]

    @property
    def best(self) -> float:
        return float(np.min(self.test_error))

    def as_dict(self) -> dict:
        return {"updates": list(self.updates), "test_error": list(self.test_error),
                "train_loss": list(self.train_loss), "wall_s": list(self.wall_s)}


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
    (predicted delta - true delta) so float32 rounding of x itself does not enter.
    """
    x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    u = torch.as_tensor(np.asarray(u), dtype=torch.float64)
    x_next = torch.as_tensor(np.asarray(x_next), dtype=torch.float64)
    dtype = model.in_mean.dtype
    total = 0.0
    for i in range(0, x.shape[0], batch):
        xb, ub = x[i:i + batch], u[i:i + batch]
        delta = model(xb.to(dtype), ub.to(dtype)).to(torch.float64)
        err = delta - (x_next[i:i + batch] - xb)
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


def train(model: DynamicsModel, train_data, test_data, config: TrainConfig | None = None,
          generator: torch.Generator | None = None, progress=False, fit_normalization=True,
          callback=None, **overrides) -> History:
    """Train ``model`` for ``config.updates`` Adam steps; return the evaluation history.

    train_data / test_data: Dataset-like (x, u, x_next attributes) or (x, u, x_next) tuples.
    config: the hyper-parameters (default ``TrainConfig()``); keyword ``overrides`` replace
    single fields of it (``train(..., updates=400, lr=3e-3)``).
    generator: a seeded ``torch.Generator`` for the minibatch order (required for
    reproducibility; a fresh unseeded one is used when None).
    progress: True for a tqdm bar, or a string used as its description.
    callback(update, test_error): called at every evaluation point (e.g. to report progress).
    """
    config = dataclasses.replace(config or TrainConfig(), **overrides)
    updates, eval_every = config.updates, config.eval_every
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    x, u, x_next = as_arrays(train_data)
    tx, tu, txn = as_arrays(test_data)
    if fit_normalization:
        model.fit_normalization(x, u, x_next)
    z, t = model.prepare(x, u, x_next)  # normalized inputs/targets, computed once
    n = z.shape[0]
    if n == 0:
        raise ValueError("empty training set")
    batch_size = min(config.batch_size, n)
    opt = _adam(model.net.parameters(), config.lr, config.weight_decay)

    hist = History()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=updates, desc=progress if isinstance(progress, str) else "train",
                   leave=False, dynamic_ncols=True)
    start = time.perf_counter()

    def evaluate(step: int, loss_sum: float, loss_count: int) -> None:
        model.eval()
        err = observation_error(model, tx, tu, txn)
        model.train()
        hist.updates.append(step)
        hist.test_error.append(err)
        hist.train_loss.append(loss_sum / loss_count if loss_count else float("nan"))
        hist.wall_s.append(time.perf_counter() - start)
        if bar is not None:
            bar.set_postfix(test_error=f"{err:.3g}")
        if callback is not None:
            callback(step, err)

    evaluate(0, 0.0, 0)
    perm = torch.randperm(n, generator=generator)
    pos = 0
    loss_sum, loss_count = 0.0, 0
    net = model.net
    model.train()
    for step in range(1, updates + 1):
        if pos + batch_size > n:
            perm = torch.randperm(n, generator=generator)
            pos = 0
        idx = perm[pos:pos + batch_size]
        pos += batch_size
        loss = torch.mean((net(z[idx]) - t[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_sum += float(loss.detach())
        loss_count += 1
        if bar is not None:
            bar.update(1)
        if step % eval_every == 0 or step == updates:
            evaluate(step, loss_sum, loss_count)
            loss_sum, loss_count = 0.0, 0
    if bar is not None:
        bar.close()
    model.eval()
    return hist
