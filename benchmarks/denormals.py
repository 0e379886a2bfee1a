#!/usr/bin/env python
"""Long-run training speed with IEEE subnormals against subnormals flushed to zero.

    .venv/bin/python benchmarks/denormals.py            # writes benchmarks/results/denormals.md
    .venv/bin/python benchmarks/denormals.py --quick    # 4,000 updates, prints only

Why: an input that is constant in the training data (parking's parked car: its velocities)
normalizes to exactly zero, so nothing but weight decay acts on the weights that read it; over
a long run they and their Adam moments sink into the float32 subnormal range, where the CPU
may take a slow path on every operation that touches them (the committed long-cap parking
checkpoints hold such weights). ``TrainConfig(flush_denormals=True)`` (``cartan experiment
--flush-denormals``) has the CPU flush subnormals to zero while ``train`` runs; this measures what
that buys and checks what it changes.

Method: twins. Two copies of parking's probabilistic ensemble (3 members, 2 hidden layers of
128, ReLU: the paper's model), the same initial weights, the same minibatch order, each with
its own fused Adam (lr 3e-4, weight decay 1e-4), trained on parking's goal-controller dataset
(``data/parking_goal_40000_seed0.npz``, collected if absent) in alternating blocks of 500
updates, one twin with IEEE subnormals (torch's default) and one inside ``flush_denormals()``,
the order swapped every block. Reported per window of updates: ms per update of each twin and
their ratio (measured side by side, so the machine's load affects both alike); at the end the
subnormal values each twin holds (weights and Adam moments) and whether the twins' training
losses and weights are identical.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cartan import nn as cnn  # noqa: E402
from cartan.harness import data as hdata  # noqa: E402
from cartan.harness.train import _adam, flush_denormals  # noqa: E402

from _publish import publish  # noqa: E402

torch.set_num_threads(1)
OUT = ROOT / "benchmarks" / "results" / "denormals.md"
DATASET = ROOT / "data" / hdata.dataset_name("parking", "goal", 40000, 0)
BLOCK, MEMBERS, BATCH, DEPTH, WIDTH = 500, 3, 100, 2, 128
TINY = torch.finfo(torch.float32).tiny


def _subnormal(tensors) -> int:
    return sum(int(((t.abs() < TINY) & (t != 0)).sum()) for t in tensors)


class Twin:
    def __init__(self, data, flush: bool):
        self.flush = flush
        n, m = data.x.shape[1], data.u.shape[1]
        self.model = cnn.ProbabilisticEnsemble(n, m, DEPTH, WIDTH, MEMBERS,
                                               generator=torch.Generator().manual_seed(0))
        self.model.fit_normalization(data.x, data.u, data.x_next)
        self.z, self.t = self.model.prepare(data.x, data.u, data.x_next)
        self.opt = _adam(self.model.parameters_to_train(), 3e-4, 1e-4)
        self.gen = torch.Generator().manual_seed(1)
        self.losses: list[float] = []

    def block(self) -> float:
        """BLOCK updates; returns seconds per update."""
        with flush_denormals() if self.flush else contextlib.nullcontext():  # off outside
            start = time.perf_counter()
            for _ in range(BLOCK):
                idx = torch.randint(0, self.z.shape[0], (MEMBERS, BATCH), generator=self.gen)
                loss = self.model.training_loss(self.z[idx], self.t[idx])
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                self.losses.append(float(loss.detach()))
            return (time.perf_counter() - start) / BLOCK

    def subnormal(self) -> tuple[int, int]:
        params = list(self.model.parameters_to_train())
        moments = [v for p in params for k, v in self.opt.state[p].items()
                   if k in ("exp_avg", "exp_avg_sq")]
        return _subnormal(params), _subnormal(moments)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--quick", action="store_true", help="4,000 updates; print, write nothing")
    parser.add_argument("--updates", type=int, default=40000, help="updates per twin (default 40000)")
    args = parser.parse_args(argv)
    updates = 4000 if args.quick else args.updates
    window = max(BLOCK, updates // 8 // BLOCK * BLOCK)
    torch.set_flush_denormal(False)
    if not DATASET.exists():
        hdata.collect("parking", 40000, "goal", 0, DATASET)
    data = hdata.load(DATASET)
    twins = {False: Twin(data, False), True: Twin(data, True)}
    per_block = {False: [], True: []}
    for b in range(updates // BLOCK):
        for flush in ((False, True) if b % 2 == 0 else (True, False)):
            per_block[flush].append(twins[flush].block())
        done = (b + 1) * BLOCK
        if done % window == 0:
            print(f"{done}/{updates} updates: IEEE {1e3 * per_block[False][-1]:.2f} ms, "
                  f"flushed {1e3 * per_block[True][-1]:.2f} ms per update", file=sys.stderr)
    k = window // BLOCK
    rows = []
    for w in range(len(per_block[False]) // k):
        ieee = sum(per_block[False][w * k:(w + 1) * k]) / k
        flushed = sum(per_block[True][w * k:(w + 1) * k]) / k
        rows.append(f"| {w * window}-{(w + 1) * window} | {1e3 * ieee:.2f} | {1e3 * flushed:.2f} "
                    f"| {ieee / flushed:.2f} |")
    table = "\n".join(["| updates | ms per update, IEEE | ms per update, flushed | IEEE / flushed |",
                       "|---|---|---|---|", *rows])
    (w_ieee, m_ieee), (w_fl, m_fl) = twins[False].subnormal(), twins[True].subnormal()
    first_diff = next((i for i, (a, b) in enumerate(zip(twins[False].losses, twins[True].losses))
                       if a != b), None)
    max_w = max(float((a - b).detach().abs().max()) for a, b in
                zip(twins[False].model.parameters_to_train(), twins[True].model.parameters_to_train()))
    same = ("identical at every update" if first_diff is None else
            f"first differ at update {first_diff + 1}")
    text = f"""# Training speed over a long run: IEEE subnormals against flushed to zero

Command: `.venv/bin/python benchmarks/denormals.py --updates {updates}` (method in its
docstring: twin probabilistic ensembles on parking's goal dataset, {MEMBERS} members, {DEPTH}
hidden layers of {WIDTH}, batch {BATCH} per member, alternating blocks of {BLOCK} updates; 1
thread). torch {torch.__version__}, Python {platform.python_version()}, {platform.machine()}, CPU
capability {torch.backends.cpu.get_cpu_capability()}.

{table}

After {updates} updates the IEEE twin holds {w_ieee} subnormal weights and {m_ieee} subnormal
Adam moments, the flushed twin {w_fl} and {m_fl}. Training losses of the twins: {same}; largest
weight difference at the end {max_w:.3g}.
"""
    return publish(text, OUT, args.quick)


if __name__ == "__main__":
    raise SystemExit(main())
