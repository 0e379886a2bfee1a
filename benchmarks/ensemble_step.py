#!/usr/bin/env python
"""What one training update of a probabilistic ensemble costs next to the deterministic model.

    .venv/bin/python benchmarks/ensemble_step.py            # writes benchmarks/results/ensemble_step.md
    .venv/bin/python benchmarks/ensemble_step.py --quick    # fewer repeats, prints only

One update = ``training_loss`` on a prepared minibatch, ``backward``, one Adam step (lr 3e-4,
weight decay 1e-4, the fused kernel where available, as the harness trains), float32, at the
paper's network (width 128, 2 hidden layers) and batch 100 per member, on parking's sizes
(baseline input 24 + 4, symmetric input 4 + 4, output 24). Candidates:

* ``deterministic``: :class:`cartan.nn.PlainDynamics` / ``EquivariantDynamics`` (MSE);
* ``ensemble-3``: :class:`cartan.nn.ProbabilisticEnsemble` / ``EquivariantEnsemble``, 3 members in
  one batched network, each on its own 100 rows (Gaussian NLL);
* ``3 separate``: three deterministic models with one optimizer each, updated one after the other
  (what a Python loop over members would cost; MSE, so it slightly flatters the loop).

Method (the machine is shared and noisy): threads pinned to 1 before torch is imported;
candidates interleaved in rounds; per candidate the median over rounds of the mean time per
update in a round; ratios are of those medians, from one run.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cartan import load_frame  # noqa: E402
from cartan import nn as cnn  # noqa: E402

from _publish import publish  # noqa: E402

torch.set_num_threads(1)
WIDTH, DEPTH, BATCH, MEMBERS = 128, 2, 100, 3
OUT = ROOT / "benchmarks" / "results" / "ensemble_step.md"


def _adam(params):
    try:
        return torch.optim.Adam(params, lr=3e-4, weight_decay=1e-4, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=3e-4, weight_decay=1e-4)


def _data(frame, n=5000, seed=0):
    gen = torch.Generator().manual_seed(seed)
    nx, nu = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES)
    x = torch.randn(n, nx, generator=gen)
    for c in (4, 10):  # the cars' headings: unit vectors
        a = torch.rand(n, generator=gen) * 6.283
        x[:, c], x[:, c + 1] = torch.cos(a), torch.sin(a)
    u = torch.rand(n, nu, generator=gen) * 2 - 1
    return x, u, x + 0.01 * torch.randn(n, nx, generator=gen)


class Candidate:
    """models (each with its own optimizer) updated in turn on per-member minibatches."""

    def __init__(self, models, data, seed):
        self.models = [m.fit_normalization(*data) for m in models]
        self.prepared = [m.prepare(*data) for m in self.models]
        self.opts = [_adam(m.parameters_to_train()) for m in self.models]
        self.gen = torch.Generator().manual_seed(seed)

    def step(self):
        for model, (z, t), opt in zip(self.models, self.prepared, self.opts):
            shape = (model.members, BATCH) if model.members > 1 else (BATCH,)
            idx = torch.randint(0, z.shape[0], shape, generator=self.gen)
            loss = model.training_loss(z[idx], t[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


def candidates(frame, data):
    n, m = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES)

    def gen(s):
        return torch.Generator().manual_seed(s)

    return {
        ("baseline", "deterministic"): Candidate([cnn.PlainDynamics(n, m, DEPTH, WIDTH, "relu", gen(0))], data, 0),
        ("baseline", "ensemble-3"): Candidate([cnn.ProbabilisticEnsemble(n, m, DEPTH, WIDTH, MEMBERS, generator=gen(0))], data, 0),
        ("baseline", "3 separate"): Candidate([cnn.PlainDynamics(n, m, DEPTH, WIDTH, "relu", gen(s)) for s in range(3)], data, 0),
        ("symmetric", "deterministic"): Candidate([cnn.EquivariantDynamics(frame, DEPTH, WIDTH, "relu", gen(0))], data, 0),
        ("symmetric", "ensemble-3"): Candidate([cnn.EquivariantEnsemble(frame, DEPTH, WIDTH, MEMBERS, generator=gen(0))], data, 0),
        ("symmetric", "3 separate"): Candidate([cnn.EquivariantDynamics(frame, DEPTH, WIDTH, "relu", gen(s)) for s in range(3)], data, 0),
    }


def measure(cands, rounds, per_round, warmup=50):
    for c in cands.values():
        for _ in range(warmup):
            c.step()
    times = {k: [] for k in cands}
    for _ in range(rounds):
        for k, c in cands.items():
            start = time.perf_counter()
            for _ in range(per_round):
                c.step()
            times[k].append((time.perf_counter() - start) / per_round)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--quick", action="store_true", help="fewer repeats; print, write nothing")
    args = parser.parse_args(argv)
    frame = load_frame(ROOT / "generated" / "parking_torch.py")
    data = _data(frame)
    cands = candidates(frame, data)
    rounds, per_round = (3, 100) if args.quick else (9, 300)
    med = measure(cands, rounds, per_round)
    rows = []
    for form in ("baseline", "symmetric"):
        base = med[(form, "deterministic")]
        for kind in ("deterministic", "ensemble-3", "3 separate"):
            t = med[(form, kind)]
            rows.append(f"| {form} | {kind} | {t * 1e6:.0f} | {t / base:.2f} |")
    table = "\n".join(["| form | model | us per update | / deterministic |", "|---|---|---|---|", *rows])
    ratio = {f: med[(f, "ensemble-3")] / med[(f, "deterministic")] for f in ("baseline", "symmetric")}
    loop = {f: med[(f, "3 separate")] / med[(f, "ensemble-3")] for f in ("baseline", "symmetric")}
    text = f"""# Training-update cost: probabilistic ensemble vs deterministic model

Command: `.venv/bin/python benchmarks/ensemble_step.py` (method in its docstring: one update =
loss, backward, fused Adam step; float32, 1 thread, width {WIDTH}, {DEPTH} hidden layers, batch
{BATCH} per member, parking's sizes; median over {rounds} interleaved rounds of {per_round}
updates). torch {torch.__version__}, Python {platform.python_version()}, {platform.machine()}.

{table}

One update of the 3-member ensemble costs {ratio['baseline']:.2f}x the deterministic model's
(baseline form) and {ratio['symmetric']:.2f}x (symmetric form), against
{med[('baseline', '3 separate')] / med[('baseline', 'deterministic')]:.2f}x and
{med[('symmetric', '3 separate')] / med[('symmetric', 'deterministic')]:.2f}x for three separate
models updated in turn (a loop over members), which costs {loop['baseline']:.2f}x (baseline)
and {loop['symmetric']:.2f}x (symmetric) the batched ensemble's update. The update
cost does not depend on the form beyond the input width (8 vs 28): the frame's functions run
once, in ``prepare``, before training.
"""
    return publish(text, OUT, args.quick)


if __name__ == "__main__":
    raise SystemExit(main())
