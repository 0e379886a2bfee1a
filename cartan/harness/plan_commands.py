"""``cartan plan parking|reacher``: closed-loop model-predictive control with the saved models
of an experiment, per arm and training-data fraction.

The models come from an experiment output folder (``cartan experiment ENV``: ``summary.json``
and ``models/<arm>_d<depth>_s<seed>[_f<fraction>].pt``). For every arm, every fraction (the
experiment's data-efficiency runs ``_f0.01``, ``_f0.1`` at depth 1 and the main grid's full-data
run) and every model seed, the planner (:mod:`cartan.harness.plan`, CEM by default) drives the
real environment for ``--episodes`` episodes, the same reset seeds for every cell (a paired
comparison). Reported per cell, mean +- std over model seeds: success rate (parking: car 1
parked, the environment's own test; both cars parked at once), return (the environment's own
reward), episode length, and wall time per control step split into model, frame
(canonicalize + reconstruct) and the planner's own share (sampling, rewards, refits).

Outputs (all or nothing, :class:`cartan.files.Staged`) under ``--out`` (default
``docs/results/<env>/planning/``; ``runs/<env>-plan-quick/`` with ``--quick``): ``episodes.csv``
(one row per episode), ``planning.csv`` (one row per arm and fraction), ``planning.md`` (the
table and the headline comparison), ``success_vs_fraction.png`` and ``summary.json``.

``--quick`` trains a quick experiment (:func:`cartan.harness.experiment.run_experiment`) into a
temporary folder and plans a few short episodes with a small planner: a smoke test (< 1 min).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import sys
import tempfile
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

from cartan.errors import CartanError

__all__ = ["add_parser", "cmd_plan", "PlanExperiment", "run_planning", "PLAN_ENVS"]


def _plan_envs() -> tuple[str, ...]:
    from cartan.harness.environments import planning_names

    return planning_names()


PLAN_ENVS = _plan_envs()  # the registry's environments with a planning task
DEFAULT_FRACTIONS = (0.01, 0.1, 1.0)
EPISODE_SEED = 10_000  # reset seed of episode i is EPISODE_SEED + i (away from the data seeds)


@dataclass(frozen=True)
class PlanExperiment:
    """One planning experiment: which models, how many episodes, which planner."""

    env: str
    models: str  # the experiment folder
    arms: tuple[str, ...]
    fractions: tuple[float, ...]
    depth: int
    seeds: tuple[int, ...]  # model seeds
    episodes: int
    max_steps: int
    planner: dict  # PlannerConfig fields
    quick: bool = False


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------

def _fractions(text: str) -> tuple[float, ...]:
    """``1%,10%,100%`` or ``0.01,0.1,1``."""
    import argparse

    values = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        try:
            v = float(item[:-1]) / 100 if item.endswith("%") else float(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated fractions such as "
                                             f"1%,10%,100% or 0.01,0.1,1; got {text!r}") from None
        if not 0.0 < v <= 1.0:
            raise argparse.ArgumentTypeError(f"fractions must lie in (0, 1] (0%..100%], got "
                                             f"{item!r}")
        values.append(v)
    if not values:
        raise argparse.ArgumentTypeError(f"expected at least one fraction, got {text!r}")
    return tuple(values)


def _names(text: str) -> tuple[str, ...]:
    import argparse

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated arm names, got {text!r}")
    return names


def add_parser(subparsers) -> None:
    """Register ``plan`` on an argparse subparsers object."""
    from cartan.harness.commands import _int_list, _positive_int
    from cartan.harness.plan import PlannerConfig as P

    p = subparsers.add_parser(
        "plan", help="closed-loop MPC with an experiment's saved models",
        description="Plan with the saved models of `cartan experiment ENV` (CEM or MPPI over "
                    "the model's predictions, the environment's own reward) in closed loop on "
                    "the real environment, for each arm, training-data fraction and model seed; "
                    "write the success rates, returns, episode lengths and the wall time per "
                    "control step as CSV, Markdown and a plot under docs/results/<env>/planning/ "
                    "(or --out).")
    p.add_argument("env", metavar="ENV", help=f"environment: {', '.join(PLAN_ENVS)}")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="an experiment output folder (summary.json, models/) (default: "
                        "docs/results/<env>/)")
    p.add_argument("--arms", type=_names, default=None, metavar="LIST",
                   help="arms to plan with, comma-separated (default: baseline,symmetric)")
    p.add_argument("--fractions", type=_fractions, default=None, metavar="LIST",
                   help="training-data fractions, e.g. 1%%,10%%,100%% (default: 1%%,10%%,100%%)")
    p.add_argument("--depth", type=_positive_int, default=None, metavar="D",
                   help="hidden layers of the models (default: the experiment's data-efficiency "
                        "depth, 1)")
    p.add_argument("--episodes", type=_positive_int, default=None, metavar="N",
                   help="episodes per arm, fraction and seed (default: 20)")
    p.add_argument("--seeds", type=_int_list, default=None, metavar="LIST",
                   help="model seeds, comma-separated, or a count K for seeds 0..K-1 (default: "
                        "2, the first two the experiment trained)")
    p.add_argument("--max-steps", type=_positive_int, default=None, metavar="N",
                   help="control steps per episode at most (default: parking 100, reacher 50)")
    p.add_argument("--method", choices=("cem", "mppi"), default=None,
                   help=f"planner (default: {P.method})")
    p.add_argument("--horizon", type=_positive_int, default=None, metavar="H",
                   help=f"planning horizon in steps (default: {P.horizon})")
    p.add_argument("--population", type=_positive_int, default=None, metavar="P",
                   help=f"candidate sequences per iteration (default: {P.population})")
    p.add_argument("--iterations", type=_positive_int, default=None, metavar="K",
                   help=f"refits per control step (default: {P.iterations})")
    p.add_argument("--quick", action="store_true",
                   help="train a quick experiment into a temporary folder and plan a few short "
                        "episodes (a smoke test, under a minute)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: docs/results/<env>/planning/; "
                        "runs/<env>-plan-quick/ with --quick)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_plan)


QUICK_PLAN = {"episodes": 2, "max_steps": 8,
              "planner": {"horizon": 5, "population": 48, "iterations": 2, "elites": 8}}


def cmd_plan(args) -> int:
    """``cartan plan``; SIGTERM at any point (cartan.files.Staged) writes nothing, exit 143."""
    from cartan import files

    if args.env not in _plan_envs():
        raise CartanError(f"cartan: plan: unknown environment {args.env!r}; planning supports "
                          f"{', '.join(_plan_envs())}")
    if args.quick and args.models is not None:
        raise CartanError("cartan: plan: --quick trains its own models; leave out --models")
    out = Path(args.out) if args.out else (Path("runs") / f"{args.env}-plan-quick" if args.quick
                                           else Path("docs/results") / args.env / "planning")
    files.check_folder(out)
    with files.Staged() as staged:
        if args.quick:
            with tempfile.TemporaryDirectory(prefix="cartan-plan-") as tmp:
                _quick_models(args, tmp)
                summary = _plan(args, tmp, out, staged)
        else:
            summary = _plan(args, args.models or str(Path("docs/results") / args.env), out,
                            staged)
    if not args.quiet:
        print(summary["table"])
    print(f"wrote {out}/planning.md, planning.csv, episodes.csv, success_vs_fraction.png, "
          f"summary.json")
    return 0


def _quick_models(args, folder: str) -> None:
    from cartan.harness.config import ExperimentConfig, RunOptions, env_defaults
    from cartan.harness.experiment import run_experiment

    cfg = ExperimentConfig.for_env(args.env, quick=True, depths=(1,), seeds=1,
                                   arms=("baseline", "symmetric"),
                                   sources=(env_defaults(args.env).sources[0],))
    run_experiment(cfg, RunOptions(out_dir=folder, progress=not args.quiet,
                                   command=f"cartan experiment {args.env} --quick (for cartan "
                                           f"plan --quick)"))


MAX_SUMMARY_BYTES = 256 * 1024 * 1024  # summary.json of the largest committed experiment: 2 MB


def _read_models_folder(env: str, folder: str) -> dict:
    """The experiment configuration of ``folder/summary.json``, checked, with ``arm_frames``
    ({arm: frame reference or None}) and ``listed`` (the model files its runs list) added.

    summary.json is data: every value used here is checked (one line naming the file, the key and
    what was expected), frames it names are loaded only as ``load_frame(..., named_in=)`` allows,
    and only the models its runs list are planned with."""
    path = Path(folder)
    summary = path / "summary.json"
    models = sorted((path / "models").glob("*.pt")) if (path / "models").is_dir() else []
    if not summary.is_file() or not models:
        raise CartanError(f"cartan: plan: {folder} holds no trained models (summary.json and "
                          f"models/*.pt); run `cartan experiment {env}` first (or pass --models "
                          f"DIR, an experiment's output folder)")
    data = _read_summary(summary)
    bad = _SummaryChecker(summary)
    config = bad.mapping(data, "config")
    if config.get("env") != env:
        got = config.get("env")
        raise CartanError(f"cartan: plan: {folder} holds models of "
                          f"{got if isinstance(got, str) else '?'!r}, not {env!r}")
    bad.names(config, "arms")
    bad.integer(config, "seeds")
    bad.integers(config, "depths")
    bad.integers(config, "efficiency_depths", optional=True)
    bad.fractions(config, "fractions", optional=True)
    frames = bad.mapping(config, "frames", optional=True)
    for group, ref in frames.items():
        bad.frame_ref(ref, f"config.frames.{group}")
    # each arm's model kind and the frame it needs to load (``summary.json``'s arm table;
    # older summaries only list the symmetric arms' frames)
    arms = bad.mapping(data, "arms", optional=True)
    arm_frames = {}
    for arm, entry in arms.items():
        entry = bad.mapping(arms, arm, where="arms")
        arm_frames[arm] = bad.frame_ref(entry.get("frame"), f"arms.{arm}.frame")
    runs = data.get("runs", [])
    if not isinstance(runs, list) or not all(isinstance(r, dict) and isinstance(r.get("model"), str)
                                             for r in runs):
        raise CartanError(f"cartan: plan: {summary}: 'runs' must be a list of runs, each with its "
                          f"'model' file (models/<run>.pt)")
    return {**config, "arm_frames": {**frames, **arm_frames}, "summary": str(summary),
            "listed": {r["model"] for r in runs}}


def _read_summary(summary: Path):
    try:
        size = summary.stat().st_size
        if size > MAX_SUMMARY_BYTES:
            raise CartanError(f"cartan: plan: {summary} is {size} bytes; an experiment summary has at "
                              f"most {MAX_SUMMARY_BYTES}")
        return json.loads(summary.read_bytes())
    except (ValueError, RecursionError) as exc:  # not JSON (UnicodeDecodeError included), or nested without end
        what = "nested too deeply" if isinstance(exc, RecursionError) else str(exc).splitlines()[0][:200]
        raise CartanError(f"cartan: plan: {summary} is not an experiment summary (JSON: {what})") from None


class _SummaryChecker:
    """Checks of summary.json's values, each refusing with one line naming the file and key."""

    NAME = re.compile(r"^[A-Za-z0-9_]{1,64}$")

    def __init__(self, summary: Path):
        self.summary = summary

    def fail(self, key: str, value, expected: str):
        shown = repr(value) if not isinstance(value, (dict, list)) else type(value).__name__
        raise CartanError(f"cartan: plan: {self.summary}: {key} is {shown[:80]}; expected {expected}")

    def mapping(self, data, key: str, optional: bool = False, where: str = "") -> dict:
        name = f"{where}.{key}" if where else key
        value = data.get(key) if isinstance(data, dict) else None
        if value is None and optional:
            return {}
        if not isinstance(value, dict):
            self.fail(name, value, "a JSON object (an experiment summary written by `cartan experiment`)")
        return value

    def names(self, data: dict, key: str) -> None:
        value = data.get(key)
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and self.NAME.match(v)
                                                               for v in value):
            self.fail(f"config.{key}", value, "a list of arm names (letters, digits, _)")

    def integer(self, data: dict, key: str) -> None:
        value = data.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= 10_000:
            self.fail(f"config.{key}", value, "a whole number from 1 to 10000")

    def integers(self, data: dict, key: str, optional: bool = False) -> None:
        value = data.get(key)
        if value is None and optional:
            return
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                  and 1 <= v <= 1000 for v in value) \
                or (not value and not optional):
            self.fail(f"config.{key}", value, "a list of whole numbers from 1 to 1000")

    def fractions(self, data: dict, key: str, optional: bool = False) -> None:
        value = data.get(key)
        if value is None and optional:
            return
        if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  and 0 < v <= 1 for v in value):
            self.fail(f"config.{key}", value, "a list of fractions in (0, 1]")

    def frame_ref(self, value, key: str):
        if value is not None and (not isinstance(value, str) or not value or len(value) > 4096):
            self.fail(key, value, "a spec (.yaml) or generated module (.py) path, or null")
        return value


def _plan_experiment(args, folder: str) -> PlanExperiment:
    from cartan.harness.plan import PlannerConfig
    from cartan.harness.environments import make_task

    config = _read_models_folder(args.env, folder)
    quick = QUICK_PLAN if args.quick else {}
    arms = args.arms or tuple(a for a in ("baseline", "symmetric") if a in config["arms"])
    unknown = [a for a in arms if a not in config["arms"]]
    if unknown:
        raise CartanError(f"cartan: plan: --arms {', '.join(unknown)}: not trained in {folder}; "
                          f"it has {', '.join(config['arms'])}")
    trained = sorted(set(config.get("fractions") or ()) | {1.0})
    if args.fractions is not None:
        fractions = args.fractions
    elif args.quick:
        fractions = tuple(trained)
    else:
        fractions = DEFAULT_FRACTIONS
    eff = config.get("efficiency_depths") or [1]
    depth = args.depth or (eff[0] if eff else min(config["depths"]))
    if args.seeds is None:
        seeds = tuple(range(min(2, int(config["seeds"]))))
    elif len(args.seeds) == 1:
        seeds = tuple(range(args.seeds[0]))
    else:
        seeds = tuple(sorted(set(args.seeds)))
    planner = {**quick.get("planner", {})}
    for name in ("method", "horizon", "population", "iterations"):
        if getattr(args, name) is not None:
            planner[name] = getattr(args, name)
    if "population" in planner and "elites" not in planner:
        planner["elites"] = max(1, min(PlannerConfig.elites, planner["population"] // 10))
    try:
        planner = asdict(PlannerConfig(**planner))
    except ValueError as exc:
        raise CartanError(f"cartan: plan: {exc}") from None
    task = make_task(args.env)
    exp = PlanExperiment(
        env=args.env, models=folder, arms=tuple(arms), fractions=tuple(sorted(set(fractions))),
        depth=int(depth), seeds=seeds, episodes=args.episodes or quick.get("episodes", 20),
        max_steps=args.max_steps or quick.get("max_steps", task.max_steps), planner=planner,
        quick=bool(args.quick))
    wanted = [(_model_path(exp, a, f, s), _model_path(exp, a, f, s).relative_to(Path(folder)).as_posix())
              for a in exp.arms for f in exp.fractions for s in exp.seeds]
    unlisted = [name for _, name in wanted if name not in config["listed"]]
    if unlisted:  # a model file the summary does not list (left by an older run, or copied in)
        raise CartanError(f"cartan: plan: {config['summary']} lists no run with the model "
                          f"{unlisted[0]} ({len(unlisted)} of the {len(wanted)} models these "
                          f"arms/fractions/seeds/depth need are not listed); plan reads only the "
                          f"models an experiment's summary.json lists: the experiment trained "
                          f"fractions {', '.join(f'{f:g}' for f in trained)} at depth(s) "
                          f"{', '.join(str(d) for d in eff)} and seeds 0..{config['seeds'] - 1}")
    for arm in exp.arms:  # frames named in summary.json: refused now, before any episode, unless data
        _arm_frame(config, arm)
    missing = [name for p, name in wanted if not p.is_file()]
    if missing:
        raise CartanError(f"cartan: plan: {folder} lacks {len(missing)} model(s) for these "
                          f"arms/fractions/seeds/depth, e.g. {missing[0]}; the experiment trained "
                          f"fractions {', '.join(f'{f:g}' for f in trained)} at depth(s) "
                          f"{', '.join(str(d) for d in eff)} and seeds 0..{config['seeds'] - 1}")
    return exp


def _model_path(exp: PlanExperiment, arm: str, fraction: float, seed: int) -> Path:
    frac = "" if fraction >= 1.0 else f"_f{fraction:g}"
    return Path(exp.models) / "models" / f"{arm}_d{exp.depth}_s{seed}{frac}.pt"


def _load_model(exp: PlanExperiment, config: dict, arm: str, fraction: float, seed: int):
    from cartan import nn as cnn

    return cnn.load(_model_path(exp, arm, fraction, seed), frame=_arm_frame(config, arm))


def _arm_frame(config: dict, arm: str):
    """The frame the arm's models need (None for a plain arm): named in summary.json, so loaded
    as data (a spec, or a module cartan regenerates byte for byte), never imported as given."""
    from cartan.harness.experiment import _frame

    ref = config["arm_frames"].get(arm)
    return _frame(ref, named_in=config["summary"]) if ref else None


# --------------------------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------------------------

def run_planning(exp: PlanExperiment, progress: bool = True) -> dict:
    """Run every cell (arm, fraction, model seed) for ``exp.episodes`` episodes; returns
    ``{"episodes": [row, ...], "cells": [cell, ...]}`` (rows: one per episode; cells: timing per
    control step)."""
    import torch
    from tqdm.auto import tqdm

    from cartan.harness.environments import make_env, make_task
    from cartan.harness.plan import Planner, PlannerConfig, run_episode, timed_frame

    config = _read_models_folder(exp.env, exp.models)
    task = make_task(exp.env)
    cells = [(a, f, s) for f in exp.fractions for a in exp.arms for s in exp.seeds]
    bar = tqdm(total=len(cells) * exp.episodes, desc="episodes", unit="ep", disable=not progress,
               dynamic_ncols=True, file=sys.stderr)
    rows, cell_rows = [], []
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    adapter = make_env(exp.env)
    try:
        for arm, fraction, seed in cells:
            model = _load_model(exp, config, arm, fraction, seed).float().eval()
            planner = Planner(model, task.reward, adapter.action_low, adapter.action_high,
                              PlannerConfig(**exp.planner),
                              seed=zlib.crc32(f"plan|{arm}|{fraction}|{seed}".encode()))
            env_s, steps, start = 0.0, 0, time.perf_counter()
            with timed_frame(model, planner.timing):
                for i in range(exp.episodes):
                    r = run_episode(adapter, planner, task, seed=EPISODE_SEED + i,
                                    max_steps=exp.max_steps)
                    env_s += r["env_s"]
                    steps += r["steps"]
                    rows.append({"arm": arm, "fraction": fraction, "seed": seed, "episode": i,
                                 "reset_seed": EPISODE_SEED + i, "return": r["return"],
                                 "length": r["length"], "steps": r["steps"],
                                 **{f"success_{k}": int(v) for k, v in r["success"].items()}})
                    bar.set_postfix_str(f"{arm} {fraction:.0%} s{seed}", refresh=False)
                    bar.update(1)
            per = planner.timing.per_step()
            cell_rows.append({"arm": arm, "fraction": fraction, "seed": seed, "steps": steps,
                              **per, "env_ms": 1e3 * env_s / max(steps, 1),
                              "wall_s": time.perf_counter() - start})
    finally:
        adapter.close()
        torch.set_num_threads(previous)
        bar.close()
    return {"episodes": rows, "cells": cell_rows}


def _mean_std(values) -> tuple[float, float]:
    import numpy as np

    a = np.asarray(values, dtype=float)
    return float(a.mean()), (float(a.std(ddof=1)) if len(a) > 1 else 0.0)


def aggregate(exp: PlanExperiment, result: dict, success_names) -> list[dict]:
    """One row per (arm, fraction): per-seed means over episodes, then mean and std over the
    model seeds; timing per control step averaged over seeds."""
    import numpy as np

    out = []
    for f in exp.fractions:
        for arm in exp.arms:
            row = {"arm": arm, "fraction": f, "seeds": len(exp.seeds), "episodes": exp.episodes}
            per_seed = {s: [r for r in result["episodes"] if r["arm"] == arm and r["fraction"] == f
                            and r["seed"] == s] for s in exp.seeds}
            metrics = [f"success_{k}" for k in success_names] + ["return", "length"]
            for m in metrics:
                mean, std = _mean_std([np.mean([r[m] for r in rs]) for rs in per_seed.values()])
                row[m], row[f"{m}_std"] = mean, std
            cells = [c for c in result["cells"] if c["arm"] == arm and c["fraction"] == f]
            for k in ("total_ms", "model_ms", "frame_ms", "planner_ms", "env_ms"):
                row[k] = float(np.mean([c[k] for c in cells]))
            out.append(row)
    return out


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _pm(mean: float, std: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


SUCCESS_LABELS = {"car1": "car 1 parked", "both": "both parked",
                  "reached": "reached (< 2 cm at the end)"}


def _headline(exp: PlanExperiment, rows: list[dict], names) -> list[str]:
    """Does the symmetric model with 10% of the data reach the baseline's success with 100%?"""
    get = {(r["arm"], r["fraction"]): r for r in rows}
    base, sym = get.get(("baseline", 1.0)), get.get(("symmetric", 0.1))
    if base is None or sym is None:
        return ["The headline comparison (symmetric at 10% vs baseline at 100%) needs both cells; "
                "this run lacks one of them."]
    lines = []
    for k in names:
        b, bs = base[f"success_{k}"], base[f"success_{k}_std"]
        s, ss = sym[f"success_{k}"], sym[f"success_{k}_std"]
        if s == b == 0.0:
            verdict = "no evidence (neither succeeds)"
        elif s >= b:
            verdict = "yes"
        elif s + ss >= b - bs and (ss > 0 or bs > 0):
            verdict = "no, but within the spread over seeds"
        else:
            verdict = "no"
        lines.append(f"- {SUCCESS_LABELS.get(k, k)}: **{verdict}**: symmetric at 10% "
                     f"{_pm(s, ss)} vs baseline at 100% {_pm(b, bs)} (success rate, mean ± std "
                     f"over {len(exp.seeds)} model seed(s), {exp.episodes} episodes each).")
    b, s = base["return"], sym["return"]
    lines.append(f"- return: symmetric at 10% {_pm(s, sym['return_std'])} vs baseline at 100% "
                 f"{_pm(b, base['return_std'])} ({'higher' if s > b else 'not higher'}).")
    return lines


def _markdown(exp: PlanExperiment, rows: list[dict], names, wall_s: float, command: str) -> str:
    head = (["arm", "data"] + [SUCCESS_LABELS.get(k, k) for k in names]
            + ["return", "episode length", "ms/step (total)", "model", "frame", "planner",
               "env step"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["arm"], f"{r['fraction']:.0%}"]
        cells += [_pm(r[f"success_{k}"], r[f"success_{k}_std"]) for k in names]
        cells += [_pm(r["return"], r["return_std"]), _pm(r["length"], r["length_std"], 1)]
        cells += [f"{r[k]:.1f}" for k in ("total_ms", "model_ms", "frame_ms", "planner_ms",
                                          "env_ms")]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    p = exp.planner
    text = [f"# Closed-loop planning: {exp.env}", "",
            f"Command: `{command}`", "",
            f"Models: `{_models_label(exp)}`, "
            f"depth {exp.depth}, model seeds {', '.join(map(str, exp.seeds))}; {exp.episodes} "
            f"episodes per arm, fraction and seed (reset seeds {EPISODE_SEED}.."
            f"{EPISODE_SEED + exp.episodes - 1}, the same for every cell), at most "
            f"{exp.max_steps} control steps each.",
            f"Planner: {p['method'].upper()}, horizon {p['horizon']}, population "
            f"{p['population']}, {p['iterations']} iterations, {p['elites']} elites, float32, one "
            f"torch thread.", "",
            "Success rate, return and episode length: mean ± std over the model seeds of each "
            "seed's mean over its episodes. Wall time per control step in milliseconds: the "
            "planner's whole step (total) = model (network and normalisation) + frame "
            "(canonicalize + reconstruct, symmetric arms) + planner (sampling, rewards, refits); "
            "the environment's step is extra.", "",
            table, "",
            "## Headline: does the symmetric model with 10% of the data reach the baseline's "
            "success rate with 100%?", "",
            *_headline(exp, rows, names), "",
            f"Wall time of the planning: {wall_s:.0f} s.", ""]
    return "\n".join(text)


def _plot(exp: PlanExperiment, rows: list[dict], names):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [f"success_{k}" for k in names] + ["return"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.5), squeeze=False)
    for ax, m in zip(axes[0], panels):
        for k, arm in enumerate(exp.arms):
            sel = sorted((r for r in rows if r["arm"] == arm), key=lambda r: r["fraction"])
            ax.errorbar([r["fraction"] for r in sel], [r[m] for r in sel],
                        yerr=[r[f"{m}_std"] for r in sel], marker="o", capsize=3,
                        color=f"C{k}", label=arm)
        ax.set_xscale("log")
        ax.set_xticks(list(exp.fractions))
        ax.set_xticklabels([f"{f:.0%}" for f in exp.fractions])
        ax.minorticks_off()
        ax.set_xlabel("training data (fraction)")
        if m.startswith("success_"):
            ax.set_ylim(-0.05, 1.05)
            ax.set_ylabel("success rate")
            ax.set_title(SUCCESS_LABELS.get(m[8:], m[8:]))
        else:
            ax.set_ylabel("return (environment's reward)")
            ax.set_title("return")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{exp.env}: closed-loop {exp.planner['method'].upper()}, mean ± std over "
                 f"{len(exp.seeds)} model seed(s), {exp.episodes} episodes each", fontsize=9)
    fig.tight_layout()

    def write(fh) -> None:
        fig.savefig(fh, format="png", dpi=110, metadata={"Software": None})
        plt.close(fig)
    return write


def _plan(args, folder: str, out: Path, staged) -> dict:
    from cartan.harness.environments import make_task

    exp = _plan_experiment(args, folder)
    names = make_task(exp.env).success_names
    start = time.perf_counter()
    result = run_planning(exp, progress=not args.quiet)
    wall_s = time.perf_counter() - start
    rows = aggregate(exp, result, names)
    command = _command_line(args, exp.env)
    md = _markdown(exp, rows, names, wall_s, command)
    summary = {"command": command, "experiment": {**asdict(exp), "models": _models_label(exp)},
        "episode_seed": EPISODE_SEED, "wall_s": wall_s, "rows": rows, "cells": result["cells"]}
    staged.add(out / "episodes.csv", _csv_text(result["episodes"]))
    staged.add(out / "planning.csv", _csv_text(rows))
    staged.add(out / "planning.md", md)
    staged.add(out / "success_vs_fraction.png", _plot(exp, rows, names))
    staged.add(out / "summary.json", json.dumps(summary, indent=1, default=_json_default) + "\n")
    table = md.split("## Headline")[0].split("\n\n")[-2]
    return {**summary, "table": table + "\n\n" + "\n".join(_headline(exp, rows, names))}


def _command_line(args, env: str) -> str:
    """The command as typed, absolute paths made relative to the working folder (or cut to
    ``.../<name>`` outside it): committed reports hold no absolute paths."""
    import shlex

    from cartan.harness.experiment import _portable

    argv = list(getattr(args, "argv", None) or ["plan", env])
    for i, a in enumerate(argv):
        if a.startswith("/"):
            rel = _portable(a)
            argv[i] = rel if not rel.startswith("/") else ".../" + Path(a).name
    return "cartan " + shlex.join(argv)


def _models_label(exp: PlanExperiment) -> str:
    """The models folder for the reports: relative to the working folder when under it."""
    from cartan.harness.experiment import _portable

    return "(a quick experiment in a temporary folder)" if exp.quick else _portable(exp.models)


def _json_default(value):
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    raise TypeError(type(value).__name__)
