#!/usr/bin/env python
"""The planner's cost per control step, split into model, frame and the planner's own share.

    .venv/bin/python benchmarks/plan_step.py           # writes benchmarks/results/plan_step.md
    .venv/bin/python benchmarks/plan_step.py --quick   # fewer steps, prints only

For parking and reacher, a baseline (PlainDynamics) and a symmetric (EquivariantDynamics on the
experiment's frame) model at the experiment's width and depth 1 (the data-efficiency models the
planning experiment uses), float32, one torch thread; the planner at its default settings
(``PlannerConfig()``: CEM, horizon 10, population 200, 4 iterations, so 40 model calls per
control step, each on a batch of 200). The weights are untrained (the cost does not depend on
their values). Each control step plans from a state of a real episode (a reset of the
environment) with the warm start of the previous step.

Per control step (median over the measured steps, after warm-up steps): **total** (the whole
``Planner.act``), **model** (inside the model calls without the frame: normalisation and the
network), **frame** (``canonicalize`` + ``reconstruct`` of the symmetric model), **planner**
(total - model - frame: sampling, clipping, rewards, the refits). The arms are measured
interleaved (alternating order per round) in one process, so their ratio is comparable even on
a shared, noisy machine.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cartan.harness.config import ENV_DEFAULTS  # noqa: E402
from cartan.harness.envs import make_env  # noqa: E402
from cartan.harness.experiment import _frame  # noqa: E402
from cartan.harness.plan import Planner, PlannerConfig, PlanTiming, timed_frame  # noqa: E402
from cartan.harness.rewards import make_task  # noqa: E402
from cartan.nn import EquivariantDynamics, PlainDynamics  # noqa: E402

ENVS = ("parking", "reacher")
PARTS = ("total_ms", "model_ms", "frame_ms", "planner_ms")


def models(env: str) -> dict:
    d = ENV_DEFAULTS[env]
    adapter = make_env(env)
    n, m = adapter.state_dim, adapter.control_dim
    adapter.close()
    gen = torch.Generator().manual_seed(0)
    return {"baseline": PlainDynamics(n, m, 1, d.width, generator=gen),
            "symmetric": EquivariantDynamics(_frame(d.frames["symmetric"]), 1, d.width,
                                             generator=gen)}


def measure(env: str, steps: int, warmup: int, rounds: int) -> dict:
    """{arm: {part: median ms per control step}} from ``rounds`` interleaved rounds."""
    task = make_task(env)
    adapter = make_env(env)
    arms = models(env)
    planners = {a: Planner(mdl, task.reward, adapter.action_low, adapter.action_high,
                           PlannerConfig(), seed=0) for a, mdl in arms.items()}
    samples = {a: {p: [] for p in PARTS} for a in arms}
    for r in range(rounds):
        x = adapter.reset(seed=r)
        order = list(arms) if r % 2 == 0 else list(arms)[::-1]
        for a in order:
            planner = planners[a]
            planner.reset()
            with timed_frame(arms[a], planner.timing):
                for _ in range(warmup):
                    planner.act(x)
                t = planner.timing
                before = (t.steps, t.total, t.model, t.frame)
                for _ in range(steps):
                    planner.act(x)
            t = planner.timing
            measured = PlanTiming(t.steps - before[0], t.total - before[1], t.model - before[2],
                                  t.frame - before[3])
            for p, v in measured.per_step().items():
                samples[a][p].append(v)
    adapter.close()
    return {a: {p: statistics.median(v) for p, v in parts.items()} for a, parts in samples.items()}


def table(results: dict) -> str:
    lines = ["| env | arm | total ms/step | model | frame | planner | total / baseline's |",
             "|---|---|---|---|---|---|---|"]
    for env, arms in results.items():
        base = arms["baseline"]["total_ms"]
        for arm, r in arms.items():
            lines.append(f"| {env} | {arm} | {r['total_ms']:.2f} | {r['model_ms']:.2f} | "
                         f"{r['frame_ms']:.2f} | {r['planner_ms']:.2f} | "
                         f"{r['total_ms'] / base:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps; print only")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "plan_step.md"))
    args = ap.parse_args(argv)
    steps, warmup, rounds = (3, 1, 2) if args.quick else (10, 2, 5)
    results = {env: measure(env, steps, warmup, rounds) for env in ENVS}
    cfg = PlannerConfig()
    text = "\n".join([
        "# Planner cost per control step", "",
        "Written by `benchmarks/plan_step.py` (see its docstring for the method). Planner: "
        f"{cfg.method.upper()}, horizon {cfg.horizon}, population {cfg.population}, "
        f"{cfg.iterations} iterations: {cfg.horizon * cfg.iterations} model calls per control "
        f"step on batches of {cfg.population}; float32, one torch thread; models of depth 1 at "
        f"the experiment's widths (parking 128, reacher 64). Median over {rounds} rounds of "
        f"{steps} control steps (after {warmup} warm-up steps), arms interleaved.", "",
        table(results), "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, torch {torch.__version__}. The machine is shared: "
        "absolute times vary by about 2x with its load; the ratios within one run are the "
        "comparable figures.", ""])
    print(text)
    if not args.quick:
        from cartan.files import write_atomic

        write_atomic(args.out, text)
        print(f"wrote {Path(args.out).relative_to(ROOT) if Path(args.out).is_relative_to(ROOT) else args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
