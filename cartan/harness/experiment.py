"""The experiment grid a reviewer accepts: the paper's baseline vs symmetric dynamics models
(Section 4, Figures 4-5), with augmentation, probabilistic ensembles, several data sources,
validation-based selection and early stopping, rollouts and equivariance in range.

The runner is built in layers, each knowing only the ones before it:

* **configuration** (:mod:`cartan.harness.config`): :class:`ExperimentConfig` holds every
  hyper-parameter of an experiment (the arms, widths, depths, seeds, the training settings of
  ``TrainConfig`` with its early-stopping criterion, the data sources and dataset seeds, the
  data-efficiency fractions, the three-way split, the metrics' settings), each defined once;
  ``ExperimentConfig.for_env(env, quick, **overrides)`` builds one and ``config.as_dict()`` is
  recorded in ``summary.json``.
* **model and trainer**: :func:`run_one` trains one run (:class:`RunSpec`) with
  :mod:`cartan.nn` and :mod:`cartan.harness.train` (selection and early stopping on the
  validation split), saves its selected checkpoint and measures it once on the test split
  with :mod:`cartan.harness.metrics`.
* **executor**: :func:`cartan.harness.executor.run_tasks` runs the :class:`RunTask` list here,
  in worker processes or as Ray tasks; every task carries all its arguments and seeds its own
  random streams (model init, minibatch order, augmentation, data subset), so the results are
  the same for any worker count and either executor.
* **reporting**: :mod:`cartan.harness.reporting` writes the CSVs, plots, ``results.md`` and
  ``summary.json``.

``run_experiment(config, options)`` collects (or reuses cached) datasets, one per (source,
dataset seed), splits each by episode into train / validation / test (the same split for every
model), runs the grid and writes the reports and ``models/<run>.pt`` (the selected checkpoint
of every run) under ``options.out_dir``, all or nothing (:class:`cartan.files.Staged`): an
error, SIGINT or SIGTERM leaves no partial output.

Arms (:data:`cartan.harness.config.ARMS`), each built from the spec's frame alone:
``baseline`` (MLP on (x, u)), ``symmetric`` (the paper's Delta F), ``augmented`` (the baseline
trained on minibatches moved by random group elements drawn within the data's range,
``cartan.nn.group_scale``), ``ensemble`` and ``ensemble_symmetric`` (probabilistic ensembles of
3 Gaussian members in both forms, batch 100, Gaussian NLL, ReLU) and, for parking, ``joint``
(Delta F on one SE(2) for the whole scene).

Metrics per run, on the test split, of the selected checkpoint: the paper's one-step
observation error, the per-component error, the open-loop rollout error at horizons 5, 10, 25,
the Gaussian NLL (ensembles), and the equivariance error under every group of the experiment,
with group elements drawn within the data's range and wide (translations N(0, 1)).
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
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cartan import files
from cartan.harness import executor, machine, reporting
from cartan.harness.config import GYM_PREFIX, ExperimentConfig, RunOptions, RunSpec, env_defaults

REPO_ROOT = Path(__file__).resolve().parents[2]

__all__ = ["RunTask", "run_one", "run_experiment", "split3"]


# ---------------------------------------------------------------------------------------------
# the model/trainer layer: one run, everything it needs in its task
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    """One run with all its arguments: the run, its dataset file, the configuration (split,
    metrics) and where to save the selected checkpoint."""

    run: RunSpec
    data: str
    config: ExperimentConfig
    model_path: str


def split3(episode: np.ndarray, val_fraction: float, test_fraction: float,
           seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(train, validation, test) transition indices, split by whole episodes: the test
    episodes as ``data.split_by_episode(episode, test_fraction, seed)``, then the validation
    episodes drawn from the rest (``val_fraction`` of all episodes, seed ``seed + 1``)."""
    from cartan.harness import data as data_mod

    rest, test = data_mod.split_by_episode(episode, test_fraction, seed)
    inner = val_fraction / (1.0 - test_fraction)
    train_pos, val_pos = data_mod.split_by_episode(episode[rest], inner, seed + 1)
    return rest[train_pos], rest[val_pos], test


@functools.lru_cache(maxsize=8)
def _split_dataset(path: str, val_fraction: float, test_fraction: float, split_seed: int):
    """(x, u, x_next, episode, train_idx, val_idx, test_idx) of a dataset file, read once per
    process."""
    from cartan.harness import data as data_mod

    ds = data_mod.load(path)
    train_idx, val_idx, test_idx = split3(ds.episode, val_fraction, test_fraction, split_seed)
    return ds.x, ds.u, ds.x_next, ds.episode, train_idx, val_idx, test_idx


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


def _frame(ref: str, named_in=None):
    """The torch frame module of ``ref`` (``cartan.load_frame``); a relative file or spec
    that is not under the working folder is looked up in this checkout (``generated/...``).
    ``named_in``: the file that named ``ref`` (``load_frame(..., named_in=)``: data, never code)."""
    from cartan import load_frame

    path = Path(ref)
    if not path.is_absolute() and not path.exists() and (REPO_ROOT / path).exists():
        ref = str(REPO_ROOT / path)
    return load_frame(ref, "torch", named_in=named_in)


def _state_angles(cfg: ExperimentConfig) -> tuple[int, ...]:
    """The environment's angle-valued state components (:mod:`cartan.circle`), read off the
    experiment's frames (they all describe the environment's state); none without frames."""
    from cartan import circle

    for ref in cfg.frames.values():
        return circle.state_angles(_frame(ref))
    return ()


def _build_model(spec: RunSpec, n: int, m: int, angles=()):
    import torch

    from cartan import nn as cnn

    gen = torch.Generator().manual_seed(spec.subseed("init"))
    if spec.model == "plain":
        return cnn.PlainDynamics(n, m, spec.depth, spec.width, spec.activation, generator=gen,
                                 angles=angles)
    if spec.model == "equivariant":
        return cnn.EquivariantDynamics(_frame(spec.frame), spec.depth, spec.width,
                                       spec.activation, generator=gen)
    if spec.model == "ensemble":
        return cnn.ProbabilisticEnsemble(n, m, spec.depth, spec.width, members=spec.members,
                                         activation=spec.activation, generator=gen, angles=angles)
    if spec.model == "equivariant_ensemble":
        return cnn.EquivariantEnsemble(_frame(spec.frame), spec.depth, spec.width,
                                       members=spec.members, activation=spec.activation,
                                       generator=gen)
    raise ValueError(f"unknown model kind {spec.model!r}")


def _measure(model, spec: RunSpec, cfg: ExperimentConfig, x, u, xn, episode, train_idx,
             test_idx) -> dict:
    """The test metrics of the selected checkpoint (float64)."""
    import math

    import torch

    from cartan import nn as cnn
    from cartan.harness import metrics

    model = model.double()
    tx, tu, txn, tep = x[test_idx], u[test_idx], xn[test_idx], episode[test_idx]
    out = {"test_error": float(metrics.one_step_error(model, tx, tu, txn)),
           "per_component": [float(v) for v in metrics.per_component_error(model, tx, tu, txn)]}
    roll = metrics.rollout_error(model, tx, tu, txn, tep, horizons=tuple(cfg.rollout_horizons))
    out["rollout"] = {str(h): (None if math.isnan(roll[h]) else float(roll[h]))
                      for h in cfg.rollout_horizons}  # None: no test episode is that long
    out["nll"] = float(metrics.gaussian_nll(model, tx, tu, txn)) if spec.members > 1 else None

    equiv = {}
    if spec.fraction >= 1.0:
        sel = test_idx[np.linspace(0, len(test_idx) - 1, min(cfg.equiv_states, len(test_idx)))
                       .round().astype(int)]
        for group, ref in cfg.frames.items():
            frame = _frame(ref)
            scale = cnn.group_scale(frame, x[train_idx])  # the spread of gamma over the data
            gen = torch.Generator().manual_seed(cfg.equiv_seed)
            e = metrics.equivariance_errors(model, frame, x[sel], u[sel], gen,
                                            n_group=cfg.equiv_groups, scale=scale)
            equiv[group] = {**e["wide"], "in_range": e["in_range"], "wide": e["wide"],
                            "scale": [float(v) for v in scale]}  # flat keys: the wide one
    out["equivariance"] = equiv
    return out


def run_one(task: RunTask) -> dict:
    """Train one run (selection and early stopping on validation), save its selected
    checkpoint to ``task.model_path`` and measure it on the test split."""
    import torch

    from cartan import nn as cnn
    from cartan.harness import metrics  # noqa: F401
    from cartan.harness.train import train

    spec, cfg = task.run, task.config
    x, u, xn, episode, train_all, val_idx, test_idx = _split_dataset(
        task.data, cfg.val_fraction, cfg.test_fraction, cfg.split_seed)
    train_idx = _subset(train_all, episode, spec.fraction,
                        seed=zlib.crc32(f"subset|{spec.fraction}|{spec.seed}".encode()))
    model = _build_model(spec, x.shape[1], u.shape[1], _state_angles(cfg))
    augment = None
    if spec.augment:
        frame = _frame(spec.frame)
        augment = (frame, [float(v) for v in cnn.group_scale(frame, x[train_idx])])
    start = time.perf_counter()
    progress = Path(progress_path(task))
    hist = train(model, (x[train_idx], u[train_idx], xn[train_idx]),
                 (x[val_idx], u[val_idx], xn[val_idx]), spec.train,
                 generator=torch.Generator().manual_seed(spec.subseed("batches")),
                 augment=augment, callback=lambda update, _error: _note_progress(progress, update))
    train_s = time.perf_counter() - start
    progress.unlink(missing_ok=True)
    model.save(task.model_path)
    measured = _measure(model, spec, cfg, x, u, xn, episode, train_idx, test_idx)
    return {"spec": dataclasses.asdict(spec), "label": spec.label, "n_train": int(len(train_idx)),
            "n_val": int(len(val_idx)), "n_test": int(len(test_idx)),
            "parameters": cnn.count_parameters(model), "history": hist.as_dict(),
            "best_val": hist.best, "best_update": hist.best_update,
            "stopped_update": hist.stopped_update, "stop_reason": hist.stop_reason,
            "budget_bound": hist.budget_bound, "train_s": train_s, **measured,
            "final": measured["test_error"],  # older readers' name: the selected checkpoint's
            "model": f"models/{Path(task.model_path).name}"}


PROGRESS_EVERY_S = 5.0  # how often the progress bar reads the running tasks' notes


def progress_path(task: RunTask) -> str:
    """Where a running task notes its last evaluated update (next to its checkpoint), for the
    parent's progress bar; removed when the run ends."""
    return str(Path(task.model_path).with_suffix(".progress"))


def _note_progress(path: Path, update: int) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(str(int(update)))
    except OSError:  # progress is a courtesy: a worker without the folder trains on
        pass


def _running(tasks: list[RunTask], finished: set[int]) -> str:
    """'label at update/cap' for every unfinished task whose progress note exists."""
    parts = []
    for i, task in enumerate(tasks):
        if i in finished:
            continue
        try:
            update = int(Path(progress_path(task)).read_text() or 0)
        except (OSError, ValueError):
            continue
        parts.append(f"{task.run.label} at {update}/{task.run.train.updates}")
    return "; ".join(parts)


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


def _cost(task: RunTask) -> float:
    """A rough relative cost of a task, to start the longest first (load balance)."""
    s = task.run
    return s.depth * s.width * (1.5 if s.members > 1 else 1.0) * (2.0 if s.augment else 1.0) \
        * s.train.updates * (0.3 + s.fraction)


def _train_all(tasks: list[RunTask], options: RunOptions) -> list[dict]:
    """Run the tasks (longest first), with a progress bar; results in task order."""
    from tqdm.auto import tqdm

    order = sorted(range(len(tasks)), key=lambda i: (-_cost(tasks[i]), i))
    ordered = [tasks[i] for i in order]
    bar = tqdm(total=len(tasks), desc="runs", unit="run", disable=not options.progress,
               dynamic_ncols=True, file=sys.stderr)
    finished: set[int] = set()
    last = {"text": ""}

    def done(index: int, result: dict) -> None:
        finished.add(index)
        last["text"] = (f"{result['label']}: test {result['test_error']:.2e}, best at "
                        f"{result['best_update']}")
        bar.set_postfix_str(last["text"], refresh=False)
        bar.update(1)

    # While runs train, the bar also shows how far each running one is (its progress note,
    # refreshed every few seconds): a run with a long cap can take many minutes.
    stop_watch = threading.Event()

    def watch() -> None:
        while not stop_watch.wait(PROGRESS_EVERY_S):
            running = _running(ordered, finished)
            if running:
                bar.set_postfix_str(f"{last['text']}{' | ' if last['text'] else ''}"
                                    f"running: {running}")

    watcher = threading.Thread(target=watch, daemon=True)
    if options.progress:
        watcher.start()

    kwargs = {}
    if options.executor != "local" or options.address is not None:
        kwargs = {"executor": options.executor, "address": options.address}
    try:
        with _torch_threads(1):  # one thread per run, here as in the workers: same numbers
            ran = executor.run_tasks(run_one, ordered, options.workers, done,
                                     setup=_one_torch_thread, **kwargs)
    finally:
        stop_watch.set()
        if watcher.is_alive():
            watcher.join()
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


def _cache_ok(path: Path, cfg: ExperimentConfig, source: str, seed: int, env_config: dict,
              log) -> bool:
    from cartan.harness import data as data_mod

    if not path.exists():
        return False
    try:
        m = data_mod.load(str(path)).meta
    except Exception as exc:  # a broken cache file is collected again
        log(f"cached {path} unreadable ({exc}); collecting again")
        return False
    return (m["env"], m["transitions"], m["policy"], m["seed"], m["env_config"]) == (
        cfg.env, cfg.transitions_of(source), source, seed, env_config)


def _dataset(cfg: ExperimentConfig, options: RunOptions, source: str, seed: int,
             env_config: dict, log) -> tuple[str, float, bool]:
    """Path of one dataset (given, cached or collected now), seconds spent collecting, reused?"""
    from cartan.harness import data as data_mod

    if options.dataset is not None and (source, seed) == cfg.datasets[0]:
        return str(options.dataset), 0.0, True
    size = cfg.transitions_of(source)
    name = f"{cfg.env.replace(':', '_')}_{source}_{size}_seed{seed}.npz"
    path = Path(options.data_dir) / name
    if _cache_ok(path, cfg, source, seed, env_config, log):
        log(f"reusing {path} ({size} transitions)")
        return str(path), 0.0, True
    log(f"collecting {size} {cfg.env} transitions (source {source}, seed {seed}) -> {path}")
    workers = max(1, min(env_defaults(cfg.env).collect_workers, options.workers)) \
        if size > 5000 else 1
    start = time.perf_counter()
    data_mod.collect(cfg.env, size, source, seed, str(path),
                     progress=options.progress, workers=workers, env_options=cfg.env_options)
    return str(path), time.perf_counter() - start, False


def _check_frames(cfg: ExperimentConfig, ds, data_path: str) -> dict:
    """Every frame fits the dataset's state and control sizes; returns their identities."""
    out = {}
    n, m = ds.x.shape[1], ds.u.shape[1]
    for group, ref in cfg.frames.items():
        frame = _frame(ref)
        fn, fm = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES)
        if (fn, fm) != (n, m):
            raise ValueError(f"dataset {data_path} has {n} states and {m} controls, but frame "
                             f"{ref} ({group}) has {fn} and {fm}")
        if cfg.env.startswith(GYM_PREFIX) and (ds.state_names, ds.control_names) != (
                tuple(frame.STATE_NAMES), tuple(frame.CONTROL_NAMES)):
            raise ValueError(f"dataset {data_path} was collected with other state/control names "
                             f"than {ref} declares (another spec?): {', '.join(ds.state_names)}")
        out[group] = {"frame": str(ref), "spec": frame.SPEC, "spec_sha256": frame.SPEC_SHA256}
    return out


def _arm_table(cfg: ExperimentConfig) -> dict:
    """{arm: {"model", "frame", "augment_frame", "members"}}: ``frame`` is what
    ``cartan.nn.load`` needs for the arm's saved models (None for the models without one),
    ``augment_frame`` the frame whose group moved its minibatches (augmented arm)."""
    from cartan.harness.config import ARMS

    out = {}
    for arm in cfg.arms:
        a = ARMS[arm]
        ref = cfg.frames.get(a.frame) if a.frame else None
        out[arm] = {"model": a.model, "frame": ref if a.model.startswith("equivariant") else None,
                    "augment_frame": ref if a.augment else None,
                    "members": cfg.members if a.ensemble else 1}
    return out


def _describe(ds, path: str, reused: bool, collect_s: float, cfg: ExperimentConfig) -> dict:
    train_idx, val_idx, test_idx = split3(ds.episode, cfg.val_fraction, cfg.test_fraction,
                                          cfg.split_seed)
    _, lengths = np.unique(ds.episode, return_counts=True)
    return {"path": _portable(path), "source": ds.meta["policy"], "seed": ds.meta["seed"],
            "transitions": len(ds), "episodes": ds.n_episodes,
            "median_episode_length": float(np.median(lengths)),
            "train": int(len(train_idx)), "val": int(len(val_idx)), "test": int(len(test_idx)),
            "reused": reused, "collect_s": collect_s}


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
    from cartan.harness.environments import make_env

    def log(msg: str) -> None:
        if options.progress:
            print(msg, file=sys.stderr, flush=True)

    out = Path(options.out_dir)
    files.check_target(out / "summary.json")  # a bad output folder fails now, not after training
    t0 = time.perf_counter()
    adapter = make_env(cfg.env, **cfg.env_options)
    env_config = json.loads(json.dumps(adapter.config))
    adapter.close()
    paths, datasets, frames = {}, [], None
    for source, seed in cfg.datasets:
        path, collect_s, reused = _dataset(cfg, options, source, seed, env_config, log)
        ds = data_mod.load(path)
        if ds.meta["env"] != cfg.env:
            raise ValueError(f"dataset {path} holds {ds.meta['env']!r} data, not {cfg.env!r}")
        if frames is None:
            frames = _check_frames(cfg, ds, path)
        info = _describe(ds, path, reused, collect_s, cfg)
        log(f"{source}/{seed}: {len(ds)} transitions, {ds.n_episodes} episodes: {info['train']} "
            f"train / {info['val']} validation / {info['test']} test (split by episode)")
        paths[(source, seed)] = path
        datasets.append(info)
    collect_total = sum(d["collect_s"] for d in datasets)

    specs = cfg.runs()
    log(f"{len(specs)} runs ({len(cfg.arms)} arms x depths {list(cfg.depths)} x {cfg.seeds} "
        f"seeds on {cfg.datasets[0][0]}/{cfg.datasets[0][1]}"
        + (f" + {len(cfg.sweep_arms)} arms at depth {list(cfg.sweep_depths)} on "
           f"{len(cfg.datasets) - 1} more datasets" if len(cfg.datasets) > 1 else "")
        + (f" + data-efficiency at depth {list(cfg.efficiency_depths)}, fractions "
           f"{list(cfg.fractions)}" if cfg.efficiency_depths else "")
        + f"), at most {cfg.train.updates} updates each (early stopping: patience "
          f"{cfg.train.patience} x {cfg.train.eval_every}), {options.workers} worker(s), "
          f"executor {options.executor}")
    staging = Path(tempfile.mkdtemp(prefix="cartan-experiment-"))  # the runs write here first
    try:
        tasks = [RunTask(s, paths[(s.source, s.data_seed)], cfg,
                         str(staging / "models" / f"{s.file_stem}.pt")) for s in specs]
        t1 = time.perf_counter()
        results = _train_all(tasks, options)
        main = datasets[0]
        summary = {
            "command": options.command or f"cartan experiment {cfg.env}"
                                          + (" --quick" if cfg.quick else ""),
            "config": cfg.as_dict(),
            "frames": frames,
            "arms": _arm_table(cfg),
            "dataset": main,
            "datasets": datasets,
            "state_names": list(data_mod.load(paths[cfg.datasets[0]]).state_names),
            "timing": {"collect_s": collect_total, "train_wall_s": time.perf_counter() - t1,
                       "total_s": time.perf_counter() - t0, "workers": options.workers,
                       "executor": options.executor, "cpu_count": os.cpu_count(),
                       "machine": platform.platform()},
            # what decides the bits (cartan.harness.machine): runs train on one torch thread
            "platform": machine.describe(threads_per_run=1),
        }
        names = reporting.write_reports(staging, cfg, summary, results)
        names += [r["model"] for r in results]
        files.write_all({out / name: (staging / name).read_bytes() for name in names}, staged)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    log(f"writing {out}/ ({len(names)} files: reports and models/) after "
        f"{time.perf_counter() - t0:.0f} s")
    return {**summary, "out_dir": str(out), "results": results}
