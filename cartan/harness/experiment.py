"""The paper's experiment grid (Section 4, Figures 4-5): baseline vs symmetric dynamics models.

``run_experiment(env)`` collects (or reuses a cached) transition dataset with the data layer,
splits it by episode with a fixed seed (the same split for every model), trains every arm at
every depth for every seed, and writes under ``out_dir`` (default ``docs/results/<env>/``):

* ``runs.csv``: test observation error vs parameter updates for every run (all sweeps);
* ``learning_curves.png``: one panel per depth, mean +- std over seeds, log-scale y (Figs 4-5);
* ``results.md``: final errors (mean +- std over seeds), ratios to the baseline, parameter
  counts, the equivariance error of every arm under every group, the data-efficiency table,
  the dataset and the timings;
* ``data_efficiency.csv`` / ``.png`` / ``.md``: final error vs training-set fraction (subsets of
  whole training episodes; the 100% point is the main grid's run);
* ``summary.json``: everything above in machine-readable form.

Arms: ``baseline`` (MLP on (x, u)), ``symmetric`` (the paper's Delta F on the spec's per-object
frame) and, for parking, ``joint`` (Delta F on ``generated.parking_joint_torch``, one SE(2) for
the whole scene). Widths are the paper's (128 parking, 64 reacher).

Defaults and budget (2-core machine, no GPU): parking 50k goal-policy transitions (collected
in 2 processes, about 4 minutes) and reacher 100k (about 30 s); 20k Adam updates per run, batch
256, lr 3e-4, weight decay 1e-4, evaluation every 500 updates on the whole test split (20% of
the episodes). Grid: 4 seeds x depths 1-3 x arms, plus the data-efficiency sweep at depth 1
(1% and 10% of the training split; 100% is the main grid's run): 60 runs for parking, 40 for
reacher. One run costs about 0.7 ms (depth 1) to 1.5 ms (depth 3) of one core per update.

Runs execute in ``workers`` processes (spawned, 1 torch thread each); each run is seeded on its
own (model init, minibatch order, data subset), so results do not depend on the worker count.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import queue as queue_mod
import sys
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["EnvConfig", "ENV_CONFIGS", "RunSpec", "run_experiment", "QUICK", "env_names"]

REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class EnvConfig:
    """Per-environment defaults (the paper's sizes; data/update counts fitted to the budget)."""

    name: str
    frames: dict  # arm -> generated torch module (name); the baseline has none
    width: int
    policy: str = "goal"
    transitions: int = 60_000
    updates: int = 20_000
    eval_every: int = 500
    collect_workers: int = 1  # processes for data collection (parking's simulator is slow)


ENV_CONFIGS: dict[str, EnvConfig] = {
    "parking": EnvConfig("parking", {"symmetric": "generated.parking_torch",
                                     "joint": "generated.parking_joint_torch"},
                         width=128, transitions=50_000, updates=20_000, collect_workers=2),
    "reacher": EnvConfig("reacher", {"symmetric": "generated.reacher_torch"}, width=64,
                         transitions=100_000, updates=20_000),
    "reacher_v5": EnvConfig("reacher_v5", {"symmetric": "generated.reacher_v5_torch"}, width=64,
                            transitions=100_000, updates=20_000),
}

# --quick: a tiny version of the whole pipeline (for tests), well under a minute.
QUICK = {"transitions": 2_000, "updates": 200, "eval_every": 50, "seeds": 2,
         "depths": (1, 2), "fractions": (0.1, 1.0), "workers": 1}

DEFAULT_FRACTIONS = (0.01, 0.1, 1.0)
TEST_FRACTION = 0.2
SPLIT_SEED = 0
EQUIV_STATES = 256
EQUIV_GROUPS = 4


def env_names() -> tuple[str, ...]:
    return tuple(ENV_CONFIGS)


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid."""

    arm: str
    frame: str | None  # generated module name or file path; None for the baseline
    depth: int
    width: int
    seed: int
    fraction: float = 1.0
    updates: int = 20_000
    eval_every: int = 500
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    activation: str = "silu"

    @property
    def label(self) -> str:
        frac = "" if self.fraction >= 1.0 else f" {self.fraction:.0%}"
        return f"{self.arm} d{self.depth} s{self.seed}{frac}"

    def subseed(self, what: str) -> int:
        """A stable 32-bit seed for one random stream of this run (crc32, not hash())."""
        key = f"{what}|{self.arm}|{self.depth}|{self.width}|{self.fraction}|{self.seed}"
        return zlib.crc32(key.encode())


# ---------------------------------------------------------------------------------------------
# running one run (in this process or in a worker)
# ---------------------------------------------------------------------------------------------
_CTX: dict = {}


def _init_context(data_path: str, train_idx, test_idx, frames: dict, threads: int,
                  reporter=None) -> None:
    import torch

    from cartan.harness import data as data_mod

    torch.set_num_threads(threads)
    ds = data_mod.load(data_path)
    _CTX.clear()
    _CTX.update(dataset=ds, train_idx=np.asarray(train_idx), test_idx=np.asarray(test_idx),
                frames=frames, reporter=reporter)


def _subset(train_idx: np.ndarray, episodes: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Whole training episodes, in a seeded random order, until ``fraction`` of the transitions."""
    if fraction >= 1.0:
        return train_idx
    eps = np.unique(episodes[train_idx])
    rng = np.random.default_rng(seed)
    order = rng.permutation(eps)
    target = max(1, int(round(fraction * len(train_idx))))
    counts = {e: c for e, c in zip(*np.unique(episodes[train_idx], return_counts=True))}
    chosen, total = [], 0
    for e in order:
        chosen.append(e)
        total += counts[e]
        if total >= target:
            break
    mask = np.isin(episodes[train_idx], np.asarray(chosen))
    return train_idx[mask]


def _build_model(spec: RunSpec, n: int, m: int):
    import torch

    from cartan.harness.models import BaselineModel, SymmetricModel

    gen = torch.Generator().manual_seed(spec.subseed("init"))
    if spec.frame is None:
        return BaselineModel(n, m, spec.depth, spec.width, spec.activation, generator=gen)
    return SymmetricModel(spec.frame, spec.depth, spec.width, spec.activation, generator=gen)


def _run(spec: RunSpec) -> dict:
    import torch

    from cartan.harness.models import count_parameters, equivariance_error
    from cartan.harness.train import train

    ds = _CTX["dataset"]
    train_idx = _subset(_CTX["train_idx"], np.asarray(ds.episode), spec.fraction,
                        seed=zlib.crc32(f"subset|{spec.fraction}|{spec.seed}".encode()))
    test_idx = _CTX["test_idx"]
    x, u, xn = np.asarray(ds.x), np.asarray(ds.u), np.asarray(ds.x_next)
    model = _build_model(spec, x.shape[1], u.shape[1])
    reporter = _CTX.get("reporter")

    def callback(step, err):
        if reporter is not None:
            reporter(spec.label, step, err)

    start = time.perf_counter()
    hist = train(model, (x[train_idx], u[train_idx], xn[train_idx]),
                 (x[test_idx], u[test_idx], xn[test_idx]), updates=spec.updates,
                 batch_size=spec.batch_size, lr=spec.lr, weight_decay=spec.weight_decay,
                 eval_every=spec.eval_every,
                 generator=torch.Generator().manual_seed(spec.subseed("batches")),
                 progress=False, callback=callback)
    train_s = time.perf_counter() - start

    # equivariance of the trained model, in float64, under every group of this environment
    equiv = {}
    if spec.fraction >= 1.0:
        model = model.double()
        sel = test_idx[np.linspace(0, len(test_idx) - 1, min(EQUIV_STATES, len(test_idx)))
                       .round().astype(int)]  # spread over the test episodes
        for arm, frame in _CTX["frames"].items():
            gen = torch.Generator().manual_seed(12345)
            equiv[arm] = equivariance_error(model, frame, x[sel], u[sel], gen,
                                            n_group=EQUIV_GROUPS)
    return {"spec": asdict(spec), "label": spec.label, "n_train": int(len(train_idx)),
            "parameters": count_parameters(model), "history": hist.as_dict(),
            "final": hist.final, "best": hist.best, "train_s": train_s, "equivariance": equiv}


def _worker_init(data_path, train_idx, test_idx, frames, q):
    def reporter(label, step, err):
        q.put((label, step, err))

    _init_context(data_path, train_idx, test_idx, frames, threads=1, reporter=reporter)


def _execute(specs: list[RunSpec], data_path: str, train_idx, test_idx, frames: dict,
             workers: int, progress: bool) -> list[dict]:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(specs), desc="runs", unit="run", disable=not progress,
               dynamic_ncols=True, file=sys.stderr)
    latest: dict[str, str] = {}
    last_refresh = [0.0]

    def show(label, step, err):
        # the latest test error of each run in flight: "symmetric d2 s0 4000:1.2e-04"
        latest[label] = f"{step}:{err:.2e}"
        while len(latest) > max(workers, 1) + 1:
            latest.pop(next(iter(latest)))
        bar.set_postfix_str(" | ".join(f"{k} {v}" for k, v in latest.items()), refresh=False)
        now = time.perf_counter()
        if now - last_refresh[0] > 1.0:  # at most one redraw a second
            bar.refresh()
            last_refresh[0] = now

    results: list[dict | None] = [None] * len(specs)
    try:
        if workers <= 1:
            import torch

            prev_threads = torch.get_num_threads()
            _init_context(data_path, train_idx, test_idx, frames, threads=1, reporter=show)
            try:
                for i, spec in enumerate(specs):
                    results[i] = _run(spec)
                    latest.pop(spec.label, None)
                    bar.update(1)
            finally:
                torch.set_num_threads(prev_threads)
                _CTX.clear()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(data_path, list(map(int, train_idx)),
                                    list(map(int, test_idx)), frames, q)) as pool:
                pending = {i: pool.apply_async(_run, (spec,)) for i, spec in enumerate(specs)}
                while pending:
                    try:  # wait a little for news, then take what is queued
                        show(*q.get(timeout=0.25))
                        while True:
                            show(*q.get_nowait())
                    except queue_mod.Empty:
                        pass
                    for i in [i for i, r in pending.items() if r.ready()]:
                        results[i] = pending.pop(i).get()
                        latest.pop(specs[i].label, None)
                        bar.update(1)
    finally:
        bar.close()
    return results  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------


def _frame_ref(name: str) -> str:
    """The file of a frame, which the workers load with :func:`cartan.load_frame`: a generated
    module of this checkout by name (``generated.parking_torch``), else anything ``load_frame``
    accepts (a file, an importable module, a spec)."""
    from cartan import load_frame

    in_checkout = REPO_ROOT / Path(*name.split(".")).with_suffix(".py")
    return load_frame(in_checkout if in_checkout.is_file() else name).__file__


def _dataset(cfg: EnvConfig, transitions: int, seed: int, data_dir: Path, dataset: str | None,
             progress: bool, log, workers: int = 1) -> tuple[str, float, bool]:
    """Path of the dataset (collected now or reused), seconds spent collecting, reused?"""
    from cartan.harness import data as data_mod

    if dataset is not None:
        return str(dataset), 0.0, True
    path = data_dir / f"{cfg.name}_{cfg.policy}_{transitions}_seed{seed}.npz"
    if path.exists():
        try:
            ds = data_mod.load(str(path))
            if ds.meta.get("env") == cfg.name and len(ds.x) == transitions:
                log(f"reusing {path} ({len(ds.x)} transitions)")
                return str(path), 0.0, True
        except Exception as exc:  # a broken cache file is recollected
            log(f"cached {path} unreadable ({exc}); collecting again")
    data_dir.mkdir(parents=True, exist_ok=True)
    log(f"collecting {transitions} {cfg.name} transitions (policy {cfg.policy}, seed {seed}) -> {path}")
    start = time.perf_counter()
    data_mod.collect(cfg.name, transitions, cfg.policy, seed, str(path), progress=progress,
                     workers=workers)
    return str(path), time.perf_counter() - start, False


# ---------------------------------------------------------------------------------------------
# the experiment
# ---------------------------------------------------------------------------------------------


def run_experiment(env: str, quick: bool = False, out_dir: str | Path | None = None,
                   seeds: int | None = None, depths=None, updates: int | None = None,
                   transitions: int | None = None, workers: int | None = None,
                   eval_every: int | None = None, batch_size: int = 256,
                   fractions=None, efficiency_depths=(1,), data_dir: str | Path = "data",
                   dataset: str | None = None, data_seed: int = 0, arms=None,
                   activation: str = "silu", progress: bool = True, log=None,
                   command: str | None = None) -> dict:
    """Run the grid for ``env`` and write the CSVs, plots and tables; returns the summary.

    quick: tiny sizes (QUICK) for a smoke test; explicit arguments still override them.
    fractions: training-set fractions of the data-efficiency sweep (at ``efficiency_depths``);
    ``()`` skips it. dataset: use this .npz instead of collecting/caching under ``data_dir``.
    """
    if env not in ENV_CONFIGS:
        raise ValueError(f"unknown environment {env!r}; valid: {', '.join(ENV_CONFIGS)}")
    cfg = ENV_CONFIGS[env]
    if log is None:
        def log(msg):
            if progress:
                print(msg, file=sys.stderr, flush=True)
    q = QUICK if quick else {}
    seeds = seeds if seeds is not None else q.get("seeds", 4)
    depths = tuple(depths) if depths is not None else q.get("depths", (1, 2, 3))
    updates = updates if updates is not None else q.get("updates", cfg.updates)
    transitions = transitions if transitions is not None else q.get("transitions", cfg.transitions)
    eval_every = eval_every if eval_every is not None else q.get(
        "eval_every", min(cfg.eval_every, max(1, updates // 20)))
    fractions = tuple(fractions) if fractions is not None else q.get("fractions", DEFAULT_FRACTIONS)
    if workers is None:
        workers = q.get("workers", min(2, os.cpu_count() or 1))
    if out_dir is None:
        out_dir = Path("docs/results") / env / ("quick" if quick else "")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arms = tuple(arms) if arms is not None else ("baseline",) + tuple(cfg.frames)
    frames = {a: _frame_ref(cfg.frames[a]) for a in cfg.frames}

    t0 = time.perf_counter()
    collect_workers = max(1, min(cfg.collect_workers, workers)) if transitions > 5000 else 1
    data_path, collect_s, reused = _dataset(cfg, transitions, data_seed, Path(data_dir), dataset,
                                            progress, log, collect_workers)
    from cartan.harness import data as data_mod

    ds = data_mod.load(data_path)
    if ds.meta.get("env", env) != env:
        raise ValueError(f"dataset {data_path} holds {ds.meta.get('env')!r} data, not {env!r}")
    train_idx, test_idx = data_mod.split_by_episode(ds, TEST_FRACTION, SPLIT_SEED)
    train_idx, test_idx = np.asarray(train_idx), np.asarray(test_idx)
    log(f"{len(ds.x)} transitions, {len(np.unique(ds.episode))} episodes: "
        f"{len(train_idx)} train / {len(test_idx)} test (split by episode, seed {SPLIT_SEED})")

    base = dict(width=cfg.width, updates=updates, eval_every=eval_every, batch_size=batch_size,
                activation=activation)
    specs = [RunSpec(arm, frames.get(arm), d, seed=s, **base)
             for d in depths for arm in arms for s in range(seeds)]
    eff_depths = tuple(d for d in efficiency_depths if d in depths) if fractions else ()
    specs += [RunSpec(arm, frames.get(arm), d, seed=s, fraction=f, **base)
              for f in fractions if f < 1.0 for d in eff_depths for arm in arms
              for s in range(seeds)]
    # longest runs first, for load balance across workers
    order = sorted(range(len(specs)), key=lambda i: (-specs[i].depth, i))
    log(f"{len(specs)} runs ({len(arms)} arms x depths {list(depths)} x {seeds} seeds"
        + (f" + data-efficiency at depth {list(eff_depths)}, fractions {list(fractions)}"
           if eff_depths else "") + f"), {updates} updates each, {workers} worker(s)")
    t1 = time.perf_counter()
    ran = _execute([specs[i] for i in order], data_path, train_idx, test_idx, frames, workers,
                   progress)
    results: list[dict] = [None] * len(specs)  # type: ignore[list-item]
    for i, r in zip(order, ran):
        results[i] = r
    train_wall = time.perf_counter() - t1

    summary = {
        "command": command or f"cartan experiment {env}" + (" --quick" if quick else ""),
        "env": env, "quick": quick, "arms": list(arms), "depths": list(depths), "seeds": seeds,
        "width": cfg.width, "updates": updates, "eval_every": eval_every,
        "batch_size": batch_size, "lr": 3e-4, "weight_decay": 1e-4, "activation": activation,
        "fractions": list(fractions), "efficiency_depths": list(eff_depths), "frames": frames,
        "dataset": {"path": data_path, "transitions": int(len(ds.x)),
                    "episodes": int(len(np.unique(ds.episode))), "train": int(len(train_idx)),
                    "test": int(len(test_idx)), "reused": reused,
                    "policy": ds.meta.get("policy", cfg.policy), "seed": ds.meta.get("seed")},
        "timing": {"collect_s": collect_s, "train_wall_s": train_wall,
                   "total_s": time.perf_counter() - t0, "workers": workers,
                   "cpu_count": os.cpu_count(), "machine": platform.platform()},
    }
    _write_outputs(out, summary, results)
    summary["timing"]["total_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(_summary_json(summary, results), indent=2) + "\n")
    log(f"wrote {out}/ (runs.csv, learning_curves.png, results.md, data_efficiency.*, "
        f"summary.json) in {summary['timing']['total_s']:.0f} s")
    summary["out_dir"] = str(out)
    summary["results"] = results
    return summary


# ---------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------


def _frame_label(ref) -> str:
    """``generated.parking_torch`` or ``/path/to/parking_torch.py`` -> ``parking_torch``."""
    ref = str(ref)
    return Path(ref).stem if ref.endswith(".py") else ref.rsplit(".", 1)[-1]


def _mean_std(values) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def _fmt(v: float) -> str:
    """Errors and spreads in one format: 3 significant digits, scientific."""
    return "0" if v == 0 else f"{v:.3e}"


def _group(results, fraction=1.0):
    """{(arm, depth): [results]} for runs at ``fraction``."""
    out: dict[tuple[str, int], list[dict]] = {}
    for r in results:
        s = r["spec"]
        if abs(s["fraction"] - fraction) < 1e-12:
            out.setdefault((s["arm"], s["depth"]), []).append(r)
    return out


def _write_outputs(out: Path, summary: dict, results: list[dict]) -> None:
    # runs.csv: every evaluation point of every run
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["env", "arm", "depth", "width", "seed", "fraction", "n_train", "parameters",
                    "update", "test_error", "train_loss", "wall_s"])
        for r in results:
            s, h = r["spec"], r["history"]
            for k in range(len(h["updates"])):
                w.writerow([summary["env"], s["arm"], s["depth"], s["width"], s["seed"],
                            s["fraction"], r["n_train"], r["parameters"], h["updates"][k],
                            repr(h["test_error"][k]), repr(h["train_loss"][k]),
                            f"{h['wall_s'][k]:.3f}"])

    main = _group(results, 1.0)
    _plot_curves(out / "learning_curves.png", summary, main)

    # data efficiency
    eff_rows = []
    eff_depths = summary["efficiency_depths"]
    for f in sorted(summary["fractions"]):
        grp = _group(results, f)
        for (arm, d), rs in sorted(grp.items()):
            if d not in eff_depths:
                continue
            for r in rs:
                eff_rows.append({"arm": arm, "depth": d, "fraction": f, "n_train": r["n_train"],
                                 "seed": r["spec"]["seed"], "final_error": r["final"],
                                 "best_error": r["best"]})
    with open(out / "data_efficiency.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["arm", "depth", "fraction", "n_train", "seed",
                                           "final_error", "best_error"])
        w.writeheader()
        for row in eff_rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    eff_md = _efficiency_table(summary, eff_rows)
    (out / "data_efficiency.md").write_text(
        f"# {summary['env']}: data efficiency\n\n" + eff_md + "\n")
    if eff_rows:
        _plot_efficiency(out / "data_efficiency.png", summary, eff_rows)

    (out / "results.md").write_text(_results_md(summary, results, main, eff_md))


def _thousands(value, _pos=None) -> str:
    """Tick label: 12000 -> 12k."""
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _plot_curves(path: Path, summary: dict, main: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depths, arms = summary["depths"], summary["arms"]
    fig, axes = plt.subplots(1, len(depths), figsize=(4.6 * len(depths), 3.6), squeeze=False)
    for ax, d in zip(axes[0], depths):
        for k, arm in enumerate(arms):
            rs = main.get((arm, d), [])
            if not rs:
                continue
            steps = np.asarray(rs[0]["history"]["updates"])
            errs = np.asarray([r["history"]["test_error"] for r in rs])
            mean, std = errs.mean(axis=0), errs.std(axis=0, ddof=1) if len(rs) > 1 else 0 * errs[0]
            ax.plot(steps, mean, color=f"C{k}", label=f"{arm}")
            lo = np.maximum(mean - std, mean * 1e-3)
            ax.fill_between(steps, lo, mean + std, color=f"C{k}", alpha=0.25, linewidth=0)
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(_thousands)
        ax.set_title(f"{summary['env']}: {d} hidden layer{'s' if d > 1 else ''} x {summary['width']}")
        ax.set_xlabel("parameter updates")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("test observation error")
    axes[0][0].legend()
    fig.suptitle(f"mean $\\pm$ std over {summary['seeds']} seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_efficiency(path: Path, summary: dict, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    styles = ["-", "--", ":"]
    for k, arm in enumerate(summary["arms"]):
        for j, d in enumerate(summary["efficiency_depths"]):
            sel = [r for r in rows if r["arm"] == arm and r["depth"] == d]
            fr = sorted({r["fraction"] for r in sel})
            if not fr:
                continue
            stats = [_mean_std([r["final_error"] for r in sel if r["fraction"] == f]) for f in fr]
            n = [np.mean([r["n_train"] for r in sel if r["fraction"] == f]) for f in fr]
            mean = np.array([s[0] for s in stats])
            std = np.array([s[1] for s in stats])
            ax.errorbar(n, mean, yerr=std, color=f"C{k}", linestyle=styles[j % 3], marker="o",
                        capsize=3, label=f"{arm} (depth {d})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import NullFormatter

    ticks = sorted({(r["fraction"], int(round(np.mean([q["n_train"] for q in rows
                                                       if q["fraction"] == r["fraction"]]))))
                    for r in rows})
    ax.set_xticks([n for _, n in ticks])
    ax.set_xticklabels([f"{n}\n({f:.0%})" for f, n in ticks])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("training transitions (fraction of the training split)")
    ax.set_ylabel(f"final test observation error ({summary['updates']} updates)")
    ax.set_title(f"{summary['env']}: data efficiency")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _efficiency_table(summary: dict, rows: list[dict]) -> str:
    if not rows:
        return "(no data-efficiency sweep)\n"
    arms = summary["arms"]
    head = "| depth | fraction | train transitions | " + " | ".join(arms)
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    head += "".join(f" | {a} / baseline" for a in ratios) + " |\n"
    head += "|" + "---|" * (3 + len(arms) + len(ratios)) + "\n"
    lines = []
    for d in summary["efficiency_depths"]:
        for f in sorted({r["fraction"] for r in rows}):
            sel = [r for r in rows if r["depth"] == d and r["fraction"] == f]
            if not sel:
                continue
            stats = {a: _mean_std([r["final_error"] for r in sel if r["arm"] == a]) for a in arms
                     if any(r["arm"] == a for r in sel)}
            n = int(np.mean([r["n_train"] for r in sel]))
            cells = [f"{_fmt(stats[a][0])} ± {_fmt(stats[a][1])}" if a in stats else "-"
                     for a in arms]
            rcells = [f"{stats[a][0] / stats['baseline'][0]:.3f}"
                      if a in stats and "baseline" in stats else "-" for a in ratios]
            lines.append(f"| {d} | {f:.0%} | {n} | " + " | ".join(cells + rcells) + " |")
    note = (f"\nFinal test observation error after {summary['updates']} updates, mean ± std "
            f"over {summary['seeds']} seeds; each seed trains on its own random subset of whole "
            f"training episodes (the same subset for every arm); the test set is always the "
            f"full held-out split.\n")
    return head + "\n".join(lines) + "\n" + note


def _results_md(summary: dict, results: list[dict], main: dict, eff_md: str) -> str:
    env, arms, depths = summary["env"], summary["arms"], summary["depths"]
    ratios = [a for a in arms if a != "baseline"] if "baseline" in arms else []
    ds, tm = summary["dataset"], summary["timing"]
    L = [f"# {env}: baseline vs symmetric dynamics models" + (" (quick)" if summary["quick"] else ""),
         "",
         f"Test observation error (mean over test transitions of the sum over state dimensions "
         f"of the squared next-state error) after {summary['updates']} parameter updates, mean ± "
         f"std over {summary['seeds']} seeds. Width {summary['width']}, Adam lr "
         f"{summary['lr']:g}, weight decay {summary['weight_decay']:g}, batch "
         f"{summary['batch_size']}, {summary['activation']} activations, normalization fitted "
         f"on the training set (reduced coordinates for the symmetric arms).",
         "",
         "## Final test error", "",
         "| hidden layers | " + " | ".join(arms) + "".join(f" | {a} / baseline" for a in ratios)
         + " | parameters (" + ", ".join(arms) + ") |",
         "|" + "---|" * (2 + len(arms) + len(ratios))]
    for d in depths:
        stats = {a: _mean_std([r["final"] for r in main.get((a, d), [])]) for a in arms
                 if main.get((a, d))}
        cells = [f"{_fmt(stats[a][0])} ± {_fmt(stats[a][1])}" if a in stats else "-" for a in arms]
        rcells = [f"{stats[a][0] / stats['baseline'][0]:.3f}" if a in stats and "baseline" in stats
                  else "-" for a in ratios]
        params = [str(main[(a, d)][0]["parameters"]) if main.get((a, d)) else "-" for a in arms]
        L.append(f"| {d} | " + " | ".join(cells + rcells) + f" | {', '.join(params)} |")
    L += ["", "Best (minimum over evaluations) test error, mean over seeds: " + "; ".join(
        f"depth {d}: " + ", ".join(
            f"{a} {_fmt(float(np.mean([r['best'] for r in main[(a, d)]])))}"
            for a in arms if main.get((a, d))) for d in depths) + "."]

    # equivariance
    groups = list(summary["frames"])
    L += ["", "## Equivariance error", "",
          "max over state dims of |F(phi_g x, psi_g u) - phi_g F(x, u)|, F the trained model's "
          f"next-state prediction evaluated in float64, on {EQUIV_STATES} test states x "
          f"{EQUIV_GROUPS} random group elements each (angles U(-pi, pi), translations N(0, 1)); "
          "mean and max over those and over all depths and seeds. Each column is one group "
          "(the generated module that defines it).", "",
          "| arm | " + " | ".join(f"{g} group ({_frame_label(summary['frames'][g])}): mean, max"
                                  for g in groups) + " |",
          "|" + "---|" * (1 + len(groups))]
    for a in arms:
        cells = []
        for g in groups:
            vals = [r["equivariance"][g] for d in depths for r in main.get((a, d), [])
                    if g in r["equivariance"]]
            if vals:
                cells.append(f"{_fmt(float(np.mean([v['mean'] for v in vals])))}, "
                             f"{_fmt(float(np.max([v['max'] for v in vals])))}")
            else:
                cells.append("-")
        L.append(f"| {a} | " + " | ".join(cells) + " |")

    L += ["", "## Data efficiency", "", eff_md.rstrip(), "",
          "## Setup", "",
          f"- command: `{summary['command']}`",
          f"- dataset: `{ds['path']}`, {ds['transitions']} transitions in {ds['episodes']} "
          f"episodes (policy `{ds['policy']}`, seed {ds['seed']}), split by episode "
          f"({TEST_FRACTION:.0%} test, split seed {SPLIT_SEED}): {ds['train']} train, "
          f"{ds['test']} test" + (" (reused)" if ds["reused"] else ""),
          f"- evaluation every {summary['eval_every']} updates on the whole test split",
          "- frames: " + ", ".join(f"{a} = `{_frame_label(f)}`" for a, f in summary['frames'].items()),
          f"- timing: collection {tm['collect_s']:.0f} s, training {tm['train_wall_s']:.0f} s "
          f"wall with {tm['workers']} worker(s) on {tm['cpu_count']} CPU(s), total "
          f"{tm['total_s']:.0f} s",
          "", "Files: `runs.csv` (every evaluation of every run), `learning_curves.png`, "
          "`data_efficiency.csv`/`.png`/`.md`, `summary.json`.", ""]
    return "\n".join(L)


def _summary_json(summary: dict, results: list[dict]) -> dict:
    s = dict(summary)
    s["runs"] = [{k: r[k] for k in ("label", "spec", "n_train", "parameters", "final", "best",
                                    "train_s", "equivariance")} for r in results]
    return s
