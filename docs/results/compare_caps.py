"""The default runs against the long-cap runs of the same arms, from their convergence.csv files.

    python docs/results/compare_caps.py            # prints the Markdown tables of docs/results.md

For each environment, every (arm, depth, fraction) of the main dataset that a long-cap folder
(docs/results/<env>/long_cap*/, made by the commands in docs/results.md) trained: the test error
(mean +- std over initialisation seeds), the update of the selected checkpoint and of the stop
(means), and how many runs were budget-bound, in the default run and in the long one, and the
long run's ratio to the long baseline; then, where a long-cap folder trained on more datasets,
the same per data source at depth 1 (over dataset seeds x initialisation seeds). A run that two
folders share is counted once (and must have the same numbers in both, unless one folder
stopped it at its cap and the other trained it on under a higher one: then the longer
counts). Reads only committed CSVs; writes nothing. docs/results.md holds these tables (tests/test_results_doc.py checks).
"""

from __future__ import annotations

import csv
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARM_ORDER = ("baseline", "symmetric", "augmented", "ensemble", "ensemble_symmetric", "joint")


def _rows(path: Path) -> list[dict]:
    """The rows of a results folder's CSV, each with ``main``: "1" when its dataset is the
    folder's main dataset (summary.json's ``dataset``), else "0". A run on the main dataset
    draws its seeds without the dataset in the key (cartan.harness.config.RunSpec.subseed), so
    the same arm, depth and seed on the same dataset is a different run when that dataset is
    another folder's main one."""
    main = json.loads((path.parent / "summary.json").read_text())["dataset"]
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["main"] = "1" if (r["source"], r["data_seed"]) == (main["source"], str(main["seed"])) else "0"
    return rows


RUN_KEY = ("arm", "depth", "width", "seed", "fraction", "source", "data_seed", "main")


def _continues(longer: dict, shorter: dict) -> bool:
    """Whether `longer` is `shorter` trained on under a higher cap: `shorter` stopped at its
    cap, `longer` went past it (training is deterministic, so up to there they are one run)."""
    return (shorter["stop_reason"] == "cap"
            and int(longer["stopped_update"]) > int(shorter["stopped_update"]))


def _unique(rows: list[dict]) -> list[dict]:
    """One row per run: a run trained in two folders (same configuration and seeds) must have
    the same numbers in both (training is deterministic), and is counted once; or one folder
    trained it under a higher cap after the other stopped it at its cap, and the longer one
    counts."""
    seen: dict = {}
    for r in rows:
        key = tuple(r[k] for k in RUN_KEY)
        if key in seen:
            old = seen[key]
            if _continues(r, old):
                seen[key] = r
            elif old["test_error"] != r["test_error"] and not _continues(old, r):
                raise SystemExit(f"run {key} differs between long-cap folders: "
                                 f"{old['test_error']} != {r['test_error']}")
            continue
        seen[key] = r
    return list(seen.values())


def _main_grid(rows: list[dict], source: str, data_seed: str) -> dict:
    """(arm, depth, fraction) -> the rows of the main dataset's runs."""
    out = defaultdict(list)
    for r in rows:
        if r["source"] == source and r["data_seed"] == data_seed:
            out[(r["arm"], int(r["depth"]), float(r["fraction"]))].append(r)
    return out


def _cell(runs: list[dict]) -> dict:
    err = [float(r["test_error"]) for r in runs]
    return {
        "mean": statistics.fmean(err),
        "std": statistics.stdev(err) if len(err) > 1 else 0.0,
        "best": statistics.fmean(int(r["best_update"]) for r in runs),
        "stop": statistics.fmean(int(r["stopped_update"]) for r in runs),
        "bound": sum(r["budget_bound"] == "True" for r in runs),
        "n": len(runs),
    }


def _long_dirs(env: str, name: str) -> list[Path]:
    """The long-cap folders of ``env`` that hold the CSV ``name``, in name order."""
    return sorted(p for p in (HERE / env).glob("long_cap*") if (p / name).exists())


def _runs(env: str) -> tuple[list[dict], list[dict]]:
    """(the default run's convergence rows, the long-cap folders' rows, each run once);
    ([], []) when the environment has no long-cap folder."""
    long_dirs = _long_dirs(env, "convergence.csv")
    if not long_dirs:
        return [], []
    return (_rows(HERE / env / "convergence.csv"),
            _unique([r for d in long_dirs for r in _rows(d / "convergence.csv")]))


def _curves(folder: Path) -> dict:
    """run key -> {update: (validation error, training loss)} from a folder's runs.csv."""
    out: dict = defaultdict(dict)
    for r in _rows(folder / "runs.csv"):
        out[tuple(r[k] for k in RUN_KEY)][int(r["update"])] = (r["val_error"], r["train_loss"])
    return out


def shared_evaluations(env: str) -> tuple[int, int]:
    """(equal, compared): every evaluation (validation error and training loss at an update)
    that two folders of ``env`` (the default one and the long-cap ones) both recorded for the
    same run. Training is deterministic and does not depend on the cap, so a longer run must
    repeat a shorter one's curve exactly up to where the shorter one stopped."""
    folders = [HERE / env] + _long_dirs(env, "runs.csv")
    curves = [_curves(f) for f in folders]
    equal = compared = 0
    for i, a in enumerate(curves):
        for b in curves[i + 1:]:
            for key in a.keys() & b.keys():
                for update in a[key].keys() & b[key].keys():
                    compared += 1
                    equal += a[key][update] == b[key][update]
    return equal, compared


def counts(env: str) -> str:
    """One line: how many long-cap runs ``env`` has (each once), how many are budget-bound, and
    how many of the evaluations two folders share are equal."""
    _, long_rows = _runs(env)
    if not long_rows:
        return ""
    equal, compared = shared_evaluations(env)
    bound = sum(r["budget_bound"] == "True" for r in long_rows)
    return (f"{env}: {len(long_rows)} long-cap runs, {bound} budget-bound; {equal} of the "
            f"{compared} evaluations that two folders share are equal")


def table(env: str) -> str:
    default, long_rows = _runs(env)
    if not long_rows:
        return ""
    main = (long_rows[0]["source"], long_rows[0]["data_seed"])
    d_grid, l_grid = _main_grid(default, *main), _main_grid(long_rows, *main)
    keys = sorted(l_grid, key=lambda k: (-k[2], k[1], ARM_ORDER.index(k[0])))
    lines = [
        f"| depth | arm | fraction | default: test error | default: best / stop, bound "
        f"| long cap: test error | long cap: best / stop, bound | long: / baseline |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key in keys:
        arm, depth, fraction = key
        lo = _cell(l_grid[key])
        base = l_grid.get(("baseline", depth, fraction))
        ratio = f"{lo['mean'] / _cell(base)['mean']:.2f}" if base else "-"
        if key in d_grid:
            de = _cell(d_grid[key])
            d_err = f"{de['mean']:.2e} ± {de['std']:.1e}"
            d_conv = f"{de['best']:.0f} / {de['stop']:.0f}, {de['bound']}/{de['n']}"
        else:
            d_err = d_conv = "-"
        lines.append(
            f"| {depth} | {arm} | {fraction:g} | {d_err} | {d_conv} | "
            f"{lo['mean']:.2e} ± {lo['std']:.1e} | {lo['best']:.0f} / {lo['stop']:.0f}, "
            f"{lo['bound']}/{lo['n']} | {ratio} |")
    return "\n".join(lines)


def sources_table(env: str) -> str:
    """Depth 1, all the data, every dataset: mean +- std over dataset seeds x initialisation
    seeds per source and arm, default against long cap, for the arms the long cap trained on
    more than the main dataset."""
    default, long_rows = _runs(env)
    if len({(r["source"], r["data_seed"]) for r in long_rows}) < 2:
        return ""

    def grid(rows):
        out = defaultdict(list)
        for r in rows:
            if int(r["depth"]) == 1 and float(r["fraction"]) == 1.0:
                out[(r["source"], r["arm"])].append(r)
        return out

    d_grid, l_grid = grid(default), grid(long_rows)
    arms = [a for a in ARM_ORDER if any(k[1] == a for k in l_grid)]
    sources = sorted({k[0] for k in l_grid if len({r["data_seed"] for r in l_grid[k]}) > 1})
    lines = ["| source | arm | default: test error | default: bound | long cap: test error "
             "| long cap: best / stop, bound | long: / baseline |", "|---|---|---|---|---|---|---|"]
    for source in sources:
        for arm in arms:
            lo = l_grid.get((source, arm))
            if not lo or len({r["data_seed"] for r in lo}) < 2:  # the main dataset's only
                continue
            lo_c, base = _cell(lo), _cell(l_grid[(source, "baseline")])
            de = d_grid.get((source, arm))
            d_err = f"{_cell(de)['mean']:.2e} ± {_cell(de)['std']:.1e}" if de else "-"
            d_bound = f"{_cell(de)['bound']}/{_cell(de)['n']}" if de else "-"
            lines.append(
                f"| {source} | {arm} | {d_err} | {d_bound} | {lo_c['mean']:.2e} ± "
                f"{lo_c['std']:.1e} | {lo_c['best']:.0f} / {lo_c['stop']:.0f}, "
                f"{lo_c['bound']}/{lo_c['n']} | {lo_c['mean'] / base['mean']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    envs = argv or sorted(p.name for p in HERE.iterdir() if p.is_dir())
    for env in envs:
        line = counts(env)
        if line:
            print(line)
        text = table(env)
        if text:
            print(f"## {env}: main dataset\n\n{text}\n")
        text = sources_table(env)
        if text:
            print(f"## {env}: data sources (depth 1, 2 dataset seeds x 2 initialisation "
                  f"seeds)\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
