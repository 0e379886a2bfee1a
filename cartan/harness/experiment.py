"""The paper's experiment grid (Section 4, Figures 4-5): baseline vs symmetric dynamics models.

The runner is built in layers, each knowing only the ones before it:

* **configuration** (:mod:`cartan.harness.config`): :class:`ExperimentConfig` holds every
  hyper-parameter of an experiment (the grid, the widths and depths, the seeds, the training
  settings of ``TrainConfig``, the data-efficiency fractions, the dataset's size, policy and
  seed, the split, the equivariance probe), each defined once;
  ``ExperimentConfig.for_env(env, quick, **overrides)`` builds one and ``config.as_dict()`` is
  recorded in ``summary.json``.
* **model and trainer**: :func:`run_one` trains and measures one run (:class:`RunSpec`) with
  :mod:`cartan.harness.models` and :mod:`cartan.harness.train`, and saves its weights.
* **executor**: :mod:`cartan.harness.executor` runs the :class:`RunTask` list here or in worker
  processes; every task carries all its arguments and seeds its own random streams (model
  init, minibatch order, data subset), so the results are the same for any worker count.
* **reporting**: :mod:`cartan.harness.reporting` writes ``runs.csv``, ``learning_curves.png``,
  ``results.md``, ``data_efficiency.{csv,md,png}`` and ``summary.json``.

``run_experiment(config, options)`` collects (or reuses a cached) dataset, splits it by episode
(the same split for every model), trains every arm at every depth for every seed, plus the
data-efficiency sweep, and writes the reports and ``models/<run>.pt`` (the weights of every
run) under ``options.out_dir``, all or nothing (:class:`cartan.files.Staged`): an error,
SIGINT or SIGTERM leaves no partial output.

Arms: ``baseline`` (MLP on (x, u)), ``symmetric`` (the paper's Delta F on the spec's frame) and,
for parking, ``joint`` (Delta F on ``generated.parking_joint_torch``, one SE(2) for the whole
scene). Widths are the paper's (128 parking, 64 reacher).

Defaults and budget (2-core machine, no GPU): parking 50k goal-policy transitions (collected
in 2 processes, about 4 minutes) and reacher 100k (about 30 s); 20k Adam updates per run, batch
256, lr 3e-4, weight decay 1e-4, evaluation every 500 updates on the whole test split (20% of
the episodes). Grid: 4 seeds x depths 1-3 x arms, plus the data-efficiency sweep at depth 1
(1% and 10% of the training split; 100% is the main grid's run): 60 runs for parking, 40 for
reacher. One run costs about 0.7 ms (depth 1) to 1.5 ms (depth 3) of one core per update.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cartan import files
from cartan.harness import executor, reporting
from cartan.harness.config import GYM_PREFIX, ExperimentConfig, RunOptions, RunSpec, env_defaults

REPO_ROOT = Path(__file__).resolve().parents[2]

__all__ = ["RunTask", "run_one", "run_experiment"]


# ---------------------------------------------------------------------------------------------
# the model/trainer layer: one run, everything it needs in its task
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    """One run with all its arguments: the run, the dataset file, the configuration (split,
    equivariance probe) and where to save the trained weights."""

    run: RunSpec
    data: str
    config: ExperimentConfig
    model_path: str


@functools.lru_cache(maxsize=2)
def _split_dataset(path: str, test_fraction: float, split_seed: int):
    """(x, u, x_next, episode, train_idx, test_idx) of a dataset file, read once per process."""
    from cartan.harness import data as data_mod

    ds = data_mod.load(path)
    train_idx, test_idx = data_mod.split_by_episode(ds, test_fraction, split_seed)
    return ds.x, ds.u, ds.x_next, ds.episode, train_idx, test_idx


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


def _frame(ref: str):
    """The torch frame module of ``ref`` (``cartan.load_frame``); a relative file or spec
    that is not under the working folder is looked up in this checkout (``generated/...``)."""
    from cartan import load_frame

    path = Path(ref)
    if not path.is_absolute() and not path.exists() and (REPO_ROOT / path).exists():
        ref = str(REPO_ROOT / path)
    return load_frame(ref, "torch")


def _build_model(spec: RunSpec, n: int, m: int):
    import torch

    from cartan.nn import EquivariantDynamics, PlainDynamics

    gen = torch.Generator().manual_seed(spec.subseed("init"))
    if spec.frame is None:
        return PlainDynamics(n, m, spec.depth, spec.width, spec.activation, generator=gen)
    return EquivariantDynamics(_frame(spec.frame), spec.depth, spec.width, spec.activation,
                               generator=gen)


def run_one(task: RunTask) -> dict:
    """Train one run, save its weights to ``task.model_path``, and measure it: the evaluation
    history, and for full-data runs the equivariance error under every group of the
    experiment (float64, on test states spread over the test episodes)."""
    import torch

    from cartan.harness.train import train
    from cartan.nn import count_parameters, equivariance_error

    spec, cfg = task.run, task.config
    x, u, xn, episode, train_all, test_idx = _split_dataset(task.data, cfg.test_fraction,
                                                            cfg.split_seed)
    train_idx = _subset(train_all, episode, spec.fraction,
                        seed=zlib.crc32(f"subset|{spec.fraction}|{spec.seed}".encode()))
    model = _build_model(spec, x.shape[1], u.shape[1])
    start = time.perf_counter()
    hist = train(model, (x[train_idx], u[train_idx], xn[train_idx]),
                 (x[test_idx], u[test_idx], xn[test_idx]), spec.train,
                 generator=torch.Generator().manual_seed(spec.subseed("batches")))
    train_s = time.perf_counter() - start
    model.save(task.model_path)

    equiv = {}
    if spec.fraction >= 1.0:
        model = model.double()
        sel = test_idx[np.linspace(0, len(test_idx) - 1, min(cfg.equiv_states, len(test_idx)))
                       .round().astype(int)]
        for arm, frame in cfg.frames.items():
            gen = torch.Generator().manual_seed(cfg.equiv_seed)
            equiv[arm] = equivariance_error(model, _frame(frame), x[sel], u[sel], gen,
                                            n_group=cfg.equiv_groups)
    return {"spec": dataclasses.asdict(spec), "label": spec.label, "n_train": int(len(train_idx)),
            "parameters": count_parameters(model), "history": hist.as_dict(),
            "final": hist.final, "best": hist.best, "train_s": train_s, "equivariance": equiv,
            "model": f"models/{Path(task.model_path).name}"}


def _one_torch_thread() -> None:
    import torch

    torch.set_num_threads(1)


@contextlib.contextmanager
def _torch_threads(n: int):
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _train_all(tasks: list[RunTask], workers: int, progress: bool) -> list[dict]:
    """Run the tasks (longest first, for load balance), with a progress bar; task order back."""
    from tqdm.auto import tqdm

    order = sorted(range(len(tasks)), key=lambda i: (-tasks[i].run.depth, i))
    bar = tqdm(total=len(tasks), desc="runs", unit="run", disable=not progress,
               dynamic_ncols=True, file=sys.stderr)

    def done(_index: int, result: dict) -> None:
        bar.set_postfix_str(f"{result['label']}: {result['final']:.2e}", refresh=False)
        bar.update(1)

    try:
        with _torch_threads(1):  # one thread per run, here as in the workers: same numbers
            ran = executor.run_tasks(run_one, [tasks[i] for i in order], workers, done,
                                     setup=_one_torch_thread)
    finally:
        bar.close()
    results: list[dict] = [None] * len(tasks)  # type: ignore[list-item]
    for i, r in zip(order, ran):
        results[i] = r
    return results


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------


def _portable(path) -> str:
    """A path for the reports: relative to the working folder when under it (no absolute
    paths in committed outputs)."""
    p = Path(path)
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(path)


def _cache_ok(path: Path, cfg: ExperimentConfig, env_config: dict, log) -> bool:
    from cartan.harness import data as data_mod

    if not path.exists():
        return False
    try:
        m = data_mod.load(str(path)).meta
    except Exception as exc:  # a broken cache file is collected again
        log(f"cached {path} unreadable ({exc}); collecting again")
        return False
    return (m["env"], m["transitions"], m["policy"], m["seed"], m["env_config"]) == (
        cfg.env, cfg.transitions, cfg.policy, cfg.data_seed, env_config)


def _dataset(cfg: ExperimentConfig, options: RunOptions, log) -> tuple[str, float, bool]:
    """Path of the dataset (given, cached or collected now), seconds spent collecting, reused?"""
    from cartan.harness import data as data_mod
    from cartan.harness.envs import make_env

    if options.dataset is not None:
        return str(options.dataset), 0.0, True
    adapter = make_env(cfg.env, **cfg.env_options)
    env_config = json.loads(json.dumps(adapter.config))
    adapter.close()
    name = f"{cfg.env.replace(':', '_')}_{cfg.policy}_{cfg.transitions}_seed{cfg.data_seed}.npz"
    path = Path(options.data_dir) / name
    if _cache_ok(path, cfg, env_config, log):
        log(f"reusing {path} ({cfg.transitions} transitions)")
        return str(path), 0.0, True
    log(f"collecting {cfg.transitions} {cfg.env} transitions (policy {cfg.policy}, seed "
        f"{cfg.data_seed}) -> {path}")
    workers = max(1, min(env_defaults(cfg.env).collect_workers, options.workers)) \
        if cfg.transitions > 5000 else 1
    start = time.perf_counter()
    data_mod.collect(cfg.env, cfg.transitions, cfg.policy, cfg.data_seed, str(path),
                     progress=options.progress, workers=workers, env_options=cfg.env_options)
    return str(path), time.perf_counter() - start, False


def _check_frames(cfg: ExperimentConfig, ds, data_path: str) -> dict:
    """Every frame fits the dataset's state and control sizes; returns their identities."""
    out = {}
    n, m = ds.x.shape[1], ds.u.shape[1]
    for arm, ref in cfg.frames.items():
        frame = _frame(ref)
        fn, fm = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES)
        if (fn, fm) != (n, m):
            raise ValueError(f"dataset {data_path} has {n} states and {m} controls, but frame "
                             f"{ref} ({arm}) has {fn} and {fm}")
        if cfg.env.startswith(GYM_PREFIX) and (ds.state_names, ds.control_names) != (
                tuple(frame.STATE_NAMES), tuple(frame.CONTROL_NAMES)):
            raise ValueError(f"dataset {data_path} was collected with other state/control names "
                             f"than {ref} declares (another spec?): {', '.join(ds.state_names)}")
        out[arm] = {"frame": str(ref), "spec": frame.SPEC, "spec_sha256": frame.SPEC_SHA256}
    return out


# ---------------------------------------------------------------------------------------------
# the experiment
# ---------------------------------------------------------------------------------------------


def run_experiment(config: ExperimentConfig, options: RunOptions) -> dict:
    """Run the grid of ``config`` and write the reports and weights under
    ``options.out_dir``, all or nothing (:class:`cartan.files.Staged`: an error, SIGINT or
    SIGTERM leaves no output); returns the summary (with ``results`` and ``out_dir`` added)."""
    with files.Staged() as staged:
        return _run(config, options, staged)


def _run(cfg: ExperimentConfig, options: RunOptions, staged: files.Staged) -> dict:
    from cartan.harness import data as data_mod

    def log(msg: str) -> None:
        if options.progress:
            print(msg, file=sys.stderr, flush=True)

    out = Path(options.out_dir)
    files.check_target(out / "summary.json")  # a bad output folder fails now, not after training
    t0 = time.perf_counter()
    data_path, collect_s, reused = _dataset(cfg, options, log)
    ds = data_mod.load(data_path)
    if ds.meta["env"] != cfg.env:
        raise ValueError(f"dataset {data_path} holds {ds.meta['env']!r} data, not {cfg.env!r}")
    frames = _check_frames(cfg, ds, data_path)
    train_idx, test_idx = data_mod.split_by_episode(ds, cfg.test_fraction, cfg.split_seed)
    log(f"{len(ds)} transitions, {ds.n_episodes} episodes: {len(train_idx)} train / "
        f"{len(test_idx)} test (split by episode, seed {cfg.split_seed})")

    specs = cfg.runs()
    log(f"{len(specs)} runs ({len(cfg.arms)} arms x depths {list(cfg.depths)} x {cfg.seeds} "
        f"seeds" + (f" + data-efficiency at depth {list(cfg.efficiency_depths)}, fractions "
                    f"{list(cfg.fractions)}" if cfg.efficiency_depths else "")
        + f"), {cfg.train.updates} updates each, {options.workers} worker(s)")
    staging = Path(tempfile.mkdtemp(prefix="cartan-experiment-"))  # the runs write here first
    try:
        tasks = [RunTask(s, data_path, cfg, str(staging / "models" / f"{s.file_stem}.pt"))
                 for s in specs]
        t1 = time.perf_counter()
        results = _train_all(tasks, options.workers, options.progress)
        summary = {
            "command": options.command or f"cartan experiment {cfg.env}"
                                          + (" --quick" if cfg.quick else ""),
            "config": cfg.as_dict(),
            "frames": frames,
            "dataset": {"path": _portable(data_path), "transitions": len(ds),
                        "episodes": ds.n_episodes, "train": int(len(train_idx)),
                        "test": int(len(test_idx)), "reused": reused,
                        "policy": ds.meta["policy"], "seed": ds.meta["seed"]},
            "timing": {"collect_s": collect_s, "train_wall_s": time.perf_counter() - t1,
                       "total_s": time.perf_counter() - t0, "workers": options.workers,
                       "cpu_count": os.cpu_count(), "machine": platform.platform()},
        }
        names = reporting.write_reports(staging, cfg, summary, results)
        names += [r["model"] for r in results]
        files.write_all({out / name: (staging / name).read_bytes() for name in names}, staged)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    log(f"writing {out}/ ({len(names)} files: reports and models/) after "
        f"{time.perf_counter() - t0:.0f} s")
    return {**summary, "out_dir": str(out), "results": results}
