#!/usr/bin/env python
"""How far training results move when the math libraries take another code path, and what
pinning the code path costs.

    .venv/bin/python benchmarks/code_paths.py          # writes benchmarks/results/code_paths.md
    .venv/bin/python benchmarks/code_paths.py --quick  # 1,000 updates, 1 timing pair, prints only

Why: the same torch 2.13.0+cpu and numpy wheels pick kernels by the CPU they run on, so a
committed run is reproduced bit for bit only on the same kind of CPU. On one machine the
libraries can be made to take other code paths, each process started with one setting:
``ATEN_CPU_CAPABILITY`` (ATen's vectorized kernels: avx512, avx2, default = scalar),
``MKL_CBWR`` (MKL's conditional numerical reproducibility), ``MKL_ENABLE_INSTRUCTIONS``,
``ONEDNN_MAX_CPU_ISA`` and ``NPY_DISABLE_CPU_FEATURES`` (numpy's SIMD targets; the dataset is
then collected under it too). For each setting this script

1. probes what the libraries did with it: torch's reported capability, the CNR mode MKL's
   verbose line reports for one SGEMM, the ISA oneDNN reports, and how many oneDNN primitives
   one training step of the experiment's MLP executes;
2. collects the committed Reacher main dataset (goal policy, 50,000 transitions, seed 0;
   ``data/reacher_goal_50000_seed0.npz``, once, unless the setting changes numpy's path) and
   trains the two committed runs that tests/test_experiment.py checks (baseline and symmetric,
   depth 1, seed 0) with the committed configuration (evaluation every 500, patience 5)
   through ``cartan experiment`` for ``--updates`` updates (default 1,000: the test compares
   update 500);
3. compares their validation curves with docs/results/reacher/ (made on another CPU) and with
   this machine's default path.

The default path also trains the two runs to the committed cap (``--long-updates``, 20,000):
how the difference from the other CPU grows with the updates, and whether the selected
checkpoints, stopping points and test errors agree.

The cost of pinning: the default path and the pinned ones train the same two runs for
``--timing-updates`` updates each, in interleaved pairs (the order swapped every pair, so the
machine's load affects both alike); reported are the training seconds per update of each and
their ratio per pair.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _publish import publish  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "code_paths.md"
RAW = OUT.with_suffix(".json")
DATASET = ROOT / "data" / "reacher_goal_50000_seed0.npz"
COMMITTED = ROOT / "docs" / "results" / "reacher"
NUMPY_AVX2 = "X86_V4 AVX512_ICL AVX512_SPR"  # numpy's targets above AVX2 (X86_V3)

SETTINGS = [  # (name, environment)
    ("default", {}),
    ("aten-avx2", {"ATEN_CPU_CAPABILITY": "avx2"}),
    ("aten-scalar", {"ATEN_CPU_CAPABILITY": "default"}),
    ("mkl-cnr-compatible", {"MKL_CBWR": "COMPATIBLE"}),
    ("mkl-cnr-avx2", {"MKL_CBWR": "AVX2"}),
    ("mkl-cnr-avx512", {"MKL_CBWR": "AVX512"}),
    ("mkl-instructions-avx2", {"MKL_ENABLE_INSTRUCTIONS": "AVX2"}),
    ("onednn-avx2", {"ONEDNN_MAX_CPU_ISA": "AVX2"}),
    ("numpy-avx2", {"NPY_DISABLE_CPU_FEATURES": NUMPY_AVX2}),
    ("as-avx2-cpu", {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2",
                     "MKL_ENABLE_INSTRUCTIONS": "AVX2", "NPY_DISABLE_CPU_FEATURES": NUMPY_AVX2}),
    ("pinned", {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "avx2",
                "ONEDNN_MAX_CPU_ISA": "AVX2", "NPY_DISABLE_CPU_FEATURES": NUMPY_AVX2}),
    ("pinned-scalar", {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default",
                       "ONEDNN_MAX_CPU_ISA": "AVX2", "NPY_DISABLE_CPU_FEATURES": NUMPY_AVX2}),
]
TIMED = ("default", "pinned", "pinned-scalar")
RUNS = ("baseline", "symmetric")

PROBE = r"""
import json, os, subprocess, sys
import torch
from cartan import nn as cnn
torch.set_num_threads(1)
x, u = torch.randn(256, 11), torch.randn(256, 2)
model = cnn.PlainDynamics(11, 2, 1, 64)
model.fit_normalization(x, u, x)
opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)
loss = model.loss(x, u, x); loss.backward(); opt.step()
print(json.dumps({"capability": torch.backends.cpu.get_cpu_capability()}))
"""


def _env(setting: dict, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in
           ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA",
            "DNNL_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES")}
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                "PYTHONPATH": str(ROOT)}, **setting, **extra)
    return env


def probe(setting: dict) -> dict:
    """What the libraries report under ``setting``."""
    out = subprocess.run([sys.executable, "-c", PROBE], env=_env(setting, MKL_VERBOSE="1",
                                                                 ONEDNN_VERBOSE="1"),
                         capture_output=True, text=True, check=True).stdout
    info = json.loads(next(ln for ln in out.splitlines() if ln.startswith("{")))
    cnr = sorted({part.split(":", 1)[1] for ln in out.splitlines() if "MKL_VERBOSE SGEMM" in ln
                  for part in ln.split() if part.startswith("CNR:")})
    info["mkl_cnr"] = ",".join(cnr) or "(no SGEMM)"
    info["onednn_exec"] = sum(",exec," in ln for ln in out.splitlines())
    isa = subprocess.run(
        [sys.executable, "-c", "import torch; torch.nn.functional.conv2d(torch.randn(1, 64, 28, 28),"
                               " torch.randn(64, 64, 3, 3))"],  # a convolution: oneDNN's
        env=_env(setting, ONEDNN_VERBOSE="1"), capture_output=True, text=True).stdout
    info["onednn_isa"] = next((ln.split("isa:", 1)[1] for ln in isa.splitlines() if "isa:" in ln),
                              "(not initialised)")
    np_simd = subprocess.run(
        [sys.executable, "-c", "from cartan.harness import machine; "
                               "print(' '.join(machine._numpy_simd()))"],
        env=_env(setting), capture_output=True, text=True, check=True).stdout.strip()
    info["numpy_simd"] = np_simd or "(baseline only)"
    return info


def collect(setting: dict, path: Path) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, str(ROOT / "cli.py"), "collect", "reacher", "-n", "50000",
                    "--policy", "goal", "--seed", "0", "-o", str(path), "-q"], env=_env(setting),
                   check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def train(setting: dict, dataset: Path, updates: int, patience: int = 5) -> dict:
    """The two runs through ``cartan experiment``; returns summary.json's runs by arm."""
    with tempfile.TemporaryDirectory(prefix="code-paths-") as tmp:
        out = Path(tmp) / "out"
        subprocess.run([sys.executable, str(ROOT / "cli.py"), "experiment", "reacher",
                        "--dataset", str(dataset), "--seeds", "1", "--depths", "1", "--arms",
                        ",".join(RUNS), "--updates", str(updates), "--eval-every", "500",
                        "--patience", str(patience), "--fractions", "none", "--workers", "1",
                        "--out", str(out), "-q"], env=_env(setting), check=True,
                       stdout=subprocess.DEVNULL)
        summary = json.loads((out / "summary.json").read_text())
        curves: dict = {}
        with open(out / "runs.csv", newline="") as fh:
            for r in csv.DictReader(fh):
                curves.setdefault(r["arm"], {})[int(r["update"])] = float(r["val_error"])
    return {r["spec"]["arm"]: {**r, "curve": curves[r["spec"]["arm"]]} for r in summary["runs"]}


def committed_runs() -> dict:
    summary = json.loads((COMMITTED / "summary.json").read_text())
    out = {}
    for r in summary["runs"]:
        s = r["spec"]
        if (s["arm"] in RUNS and s["depth"] == 1 and s["seed"] == 0 and s["fraction"] == 1.0
                and s["main_data"]):
            out[s["arm"]] = dict(r)
    with open(COMMITTED / "runs.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if (r["arm"] in RUNS and r["depth"] == "1" and r["seed"] == "0"
                    and r["fraction"] == "1.0" and r["source"] == "goal" and r["data_seed"] == "0"):
                out[r["arm"]].setdefault("curve", {})[int(r["update"])] = float(r["val_error"])
    return out


def dataset_difference(a: Path, b: Path) -> str:
    import numpy as np

    da, db = np.load(a), np.load(b)
    parts = []
    for key in ("x", "u", "x_next"):
        diff = np.abs(da[key] - db[key])
        parts.append(f"{key}: {int((diff > 0).sum())} of {diff.size} entries differ, "
                     f"at most {float(diff.max()):.2g}")
    return "; ".join(parts)


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def _fmt_rel(v: float) -> str:
    return "0" if v == 0 else f"{v:.1e}"


def drift_table(results: dict, reference: dict, points: list[int], selection: bool) -> list[str]:
    """Per setting: the largest relative difference of the two runs' validation errors from
    ``reference`` at each update in ``points`` (blank where a run has no evaluation); with
    ``selection``, then the selected update, the stopping update and the test errors' relative
    difference."""
    head = ("| setting | " + " | ".join(f"update {p:,}" for p in points)
            + (" | selected / stopped (baseline, symmetric) | test error |" if selection else " |"))
    rows = [head, "|---" * (len(points) + (3 if selection else 1)) + "|"]
    for name, runs in results.items():
        cells = []
        for p in points:
            diffs = [_rel(runs[a]["curve"][p], reference[a]["curve"][p]) for a in RUNS
                     if p in runs[a]["curve"] and p in reference[a]["curve"]]
            cells.append(_fmt_rel(max(diffs)) if diffs else "")
        if not selection:
            rows.append(f"| {name} | " + " | ".join(cells) + " |")
            continue
        sel = ", ".join(f"{runs[a]['best_update']}/{runs[a]['stopped_update']}" for a in RUNS)
        same = all((runs[a]["best_update"], runs[a]["stopped_update"]) ==
                   (reference[a]["best_update"], reference[a]["stopped_update"]) for a in RUNS)
        test = max(_rel(runs[a]["test_error"], reference[a]["test_error"]) for a in RUNS)
        rows.append(f"| {name} | " + " | ".join(cells)
                    + f" | {sel}{' (equal)' if same else ' (differs)'} | {_fmt_rel(test)} |")
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--quick", action="store_true",
                        help="500 updates, 1,000 long, one timing pair, three settings; print, "
                             "write nothing")
    parser.add_argument("--updates", type=int, default=1000,
                        help="updates of each setting's runs (default 1000)")
    parser.add_argument("--long-updates", type=int, default=20000,
                        help="updates of the default path's long runs (default 20000)")
    parser.add_argument("--timing-updates", type=int, default=2000,
                        help="updates per run of each timing pair (default 2000)")
    parser.add_argument("--pairs", type=int, default=3, help="timing pairs (default 3)")
    parser.add_argument("--render", metavar="JSON", default=None,
                        help="write the page from saved measurements (code_paths.json) only")
    args = parser.parse_args(argv)
    if args.render:
        return publish(render(json.loads(Path(args.render).read_text())), OUT, False)
    updates = 500 if args.quick else args.updates
    long_updates = 1000 if args.quick else args.long_updates
    pairs = 1 if args.quick else args.pairs
    timing_updates = 500 if args.quick else args.timing_updates
    settings = SETTINGS[:1] + SETTINGS[3:4] + SETTINGS[-2:-1] if args.quick else SETTINGS
    from cartan.harness import machine

    started = time.perf_counter()
    here = machine.describe(threads_per_run=1)
    if not DATASET.exists():
        print(f"collecting {DATASET.relative_to(ROOT)}", file=sys.stderr)
        DATASET.parent.mkdir(parents=True, exist_ok=True)
        collect({}, DATASET)
    probes, results, datasets = {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="code-paths-data-") as tmp:
        for name, setting in settings:
            probes[name] = probe(setting)
            dataset = DATASET
            if "NPY_DISABLE_CPU_FEATURES" in setting:  # numpy's path: the dataset too
                dataset = Path(tmp) / f"{name}.npz"
                collect(setting, dataset)
                datasets[name] = dataset_difference(dataset, DATASET)
            t0 = time.perf_counter()
            results[name] = train(setting, dataset, updates)
            print(f"{name}: {probes[name]}; trained in {time.perf_counter() - t0:.0f} s; "
                  + ", ".join(f"{a} at 500: {results[name][a]['curve'].get(500)!r}" for a in RUNS),
                  file=sys.stderr)
        t0 = time.perf_counter()
        long = train({}, DATASET, long_updates)
        print(f"default, {long_updates} updates: trained in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
        timing: dict = {name: [] for name in TIMED}
        pinned_sets = dict(SETTINGS)
        for k in range(pairs):
            order = TIMED if k % 2 == 0 else TIMED[::-1]
            for name in order:
                dataset = DATASET
                if "NPY_DISABLE_CPU_FEATURES" in pinned_sets[name]:
                    dataset = Path(tmp) / f"{name}.npz"  # collected above (or now)
                if not dataset.exists():
                    collect(pinned_sets[name], dataset)
                runs = train(pinned_sets[name], dataset, timing_updates, patience=10**6)
                timing[name].append(sum(r["train_s"] for r in runs.values())
                                    / sum(r["stopped_update"] for r in runs.values()))
            print(f"timing pair {k + 1}/{pairs}: " + ", ".join(
                f"{n} {1e3 * timing[n][-1]:.3f} ms/update" for n in TIMED), file=sys.stderr)

    measured = {"settings": [[n, dict(st)] for n, st in settings], "probes": probes,
                "results": results, "long": long, "timing": timing, "datasets": datasets,
                "here": here, "wall_s": time.perf_counter() - started,
                "args": {"quick": args.quick, "updates": updates, "long_updates": long_updates,
                         "pairs": pairs, "timing_updates": timing_updates}}
    raw = json.dumps(measured, indent=1)
    Path(tempfile.gettempdir(), "code_paths.json").write_text(raw)  # re-render: --render FILE
    if not args.quick:
        from cartan.files import write_atomic

        write_atomic(RAW, raw)
    return publish(render(measured), OUT, args.quick)


def _curves(runs: dict) -> dict:
    """JSON turned the curves' update keys into strings: back to integers."""
    return {a: {**r, "curve": {int(k): v for k, v in r["curve"].items()}} for a, r in runs.items()}


def render(m: dict) -> str:
    settings = [(n, st) for n, st in m["settings"]]
    probes, timing, datasets, here = m["probes"], m["timing"], m["datasets"], m["here"]
    results = {n: _curves(r) for n, r in m["results"].items()}
    long = _curves(m["long"])
    a_ = m["args"]
    updates, long_updates, pairs = a_["updates"], a_["long_updates"], a_["pairs"]
    timing_updates = a_["timing_updates"]
    committed = committed_runs()
    points = [p for p in (0, 500, 1000, 1500, 2000) if p <= updates]
    long_points = [p for p in (0, 500, 1000, 2000, 5000, 10000, 15000, 20000) if p <= long_updates]
    probe_rows = ["| setting | environment | torch capability | MKL CNR (SGEMM verbose) | "
                  "oneDNN ISA | oneDNN primitives in a training step | numpy SIMD targets |",
                  "|---|---|---|---|---|---|---|"]
    for name, setting in settings:
        p = probes[name]
        env = " ".join(f"`{k}={v}`" for k, v in setting.items()) or "(none)"
        probe_rows.append(f"| {name} | {env} | {p['capability']} | {p['mkl_cnr']} | "
                          f"{p['onednn_isa']} | {p['onednn_exec']} | {p['numpy_simd']} |")
    at500 = ["| setting | " + " | ".join(f"{a} at update 500" for a in RUNS) + " |",
             "|---" * (len(RUNS) + 1) + "|"]
    at500.append("| committed (docs/results/reacher) | "
                 + " | ".join(repr(committed[a]["curve"][500]) for a in RUNS) + " |")
    for name, runs in results.items():
        at500.append(f"| {name} | " + " | ".join(repr(runs[a]["curve"].get(500)) for a in RUNS)
                     + " |")
    vs_committed = drift_table(results, committed, points, selection=False)
    vs_default = drift_table({k: v for k, v in results.items() if k != "default"},
                             results["default"], points, selection=False)
    vs_committed_long = drift_table({"default": long}, committed, long_points, selection=True)
    largest500 = max(_rel(runs[a]["curve"][500], ref[a]["curve"][500])
                     for ref in (committed, results["default"]) for runs in results.values()
                     for a in RUNS if 500 in runs[a]["curve"])
    time_rows = ["| pair | " + " | ".join(f"{n} ms/update" for n in TIMED)
                 + " | " + " | ".join(f"{n} / default" for n in TIMED[1:]) + " |",
                 "|---" * (2 * len(TIMED)) + "|"]
    for k in range(pairs):
        time_rows.append(f"| {k + 1} | " + " | ".join(f"{1e3 * timing[n][k]:.3f}" for n in TIMED)
                         + " | " + " | ".join(f"{timing[n][k] / timing['default'][k]:.2f}"
                                              for n in TIMED[1:]) + " |")
    ds_lines = "\n".join(f"- {name}: {text}" for name, text in datasets.items()) or "- (none)"
    cpu = here["cpu"]
    text = f"""# Code paths: how far results move, and what pinning costs

Command: `nice -n 10 .venv/bin/python benchmarks/code_paths.py{' --quick' if a_['quick'] else ''}`
(method in its docstring; {m['wall_s']:,.0f} s wall under the shared machine's load; raw
measurements in `code_paths.json`, `--render` rewrites this page from them). This machine: {cpu['model']}
({cpu['vendor']}, family/model/stepping {cpu['family_model_stepping']}, flags
{' '.join(cpu['isa'])}), torch {here['versions']['torch']} (capability
{here['torch_cpu_capability']}, MKL {here['mkl']}, oneDNN {here['onednn']}), numpy
{here['versions']['numpy']} ({' '.join(here['numpy_simd'])}), mujoco {here['versions']['mujoco']},
gymnasium {here['versions']['gymnasium']}, Python {here['python']}, {here['glibc']}; one thread
per run. The committed Reacher results were made on another CPU (an Intel one with AVX-512).

## What each setting does

{chr(10).join(probe_rows)}

Datasets collected under a setting that changes numpy's path, against the default one:

{ds_lines}

## Validation error at update 500 (what tests/test_experiment.py compares)

{chr(10).join(at500)}

## Relative difference from the committed runs (another CPU), largest of the two runs

{chr(10).join(vs_committed)}

The default path trained to the committed cap ({long_updates:,} updates), against the
committed runs (selected / stopped there: {', '.join(f"{committed[a]['best_update']}/{committed[a]['stopped_update']}" for a in RUNS)}):

{chr(10).join(vs_committed_long)}

## Relative difference from this machine's default path

{chr(10).join(vs_default)}

Largest relative difference at update 500, over every setting against the committed runs
and against this machine's default: {largest500:.2e}.

## Cost of pinning ({timing_updates:,} updates per run, both runs, interleaved pairs)

{chr(10).join(time_rows)}
"""
    return text


if __name__ == "__main__":
    raise SystemExit(main())
