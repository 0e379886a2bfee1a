#!/usr/bin/env python
"""What the generated modules' input checks and singular-set masks cost.

    .venv/bin/python benchmarks/checks.py            # writes benchmarks/results/checks.md
    .venv/bin/python benchmarks/checks.py --quick    # fewer repeats, prints only

Compares, per spec, backend and batch size (float64, C-contiguous inputs, torch under no_grad):
*before*, the modules of commit BEFORE (default 430ec73, the last one without checks, read with
``git show``), *after*, today's ``generated/``, and the hand-written reference of
``benchmarks/reference.py`` (the faster of its variants). Timing as in ``benchmarks/run.py``
(threads pinned to 1, candidates interleaved, median of repeats; ratios of medians of one run).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import run  # noqa: E402  (pins the threads before numpy/torch are imported)
from run import ROOT, fmt_r, fmt_t, md_table, measure  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import cartan  # noqa: E402
import reference  # noqa: E402

SPECS = ("car", "parking", "reacher")
BATCHES = (1, 256, 4096)
FUNCTIONS = ("gamma", "canonicalize", "reconstruct")
HEADER = ["spec", "backend", "function", "batch", "before", "after", "hand-written", "after / before",
          "after / hand-written", "before / hand-written"]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def before_modules(rev: str, folder: Path) -> dict:
    out = {}
    for stem in SPECS:
        for backend in ("numpy", "torch"):
            text = subprocess.run(["git", "show", f"{rev}:generated/{stem}_{backend}.py"], cwd=ROOT, check=True,
                                  capture_output=True, text=True).stdout
            path = folder / f"before_{stem}_{backend}.py"
            path.write_text(text)
            out[stem, backend] = _load(path, path.stem)
    return out


def _args(d, rng, fname, batch, backend):
    x = d.sample_states(rng, batch)
    other = d.sample_controls(rng, batch) if fname == "canonicalize" else rng.normal(scale=0.1, size=x.shape)
    args = (x,) if fname == "gamma" else (x, np.ascontiguousarray(other))
    return tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in args) if backend == "torch" else args


def summary(ratios) -> str:
    """after / before per backend and batch: median and range over the specs and functions."""
    return md_table(["backend", "batch", "after / before: median", "min", "max"],
                    [[b, f"{n:,}", fmt_r(statistics.median(r)), fmt_r(min(r)), fmt_r(max(r))]
                     for (b, n), r in sorted(ratios.items())])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", default="430ec73", help="git revision of the modules without checks")
    ap.add_argument("--quick", action="store_true", help="3 repeats, print only")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "checks.md"))
    a = ap.parse_args(argv)
    repeats = 3 if a.quick else 15
    info = run.machine_info(argv or sys.argv[1:])
    rng = np.random.default_rng(0)
    rows, ratios = [], {}
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        before = before_modules(a.before, Path(tmp))
        for stem in SPECS:
            d = cartan.derive(ROOT / "specs" / f"{stem}.yaml")
            for backend in ("numpy", "torch"):
                after = _load(ROOT / "generated" / f"{stem}_{backend}.py", f"after_{stem}_{backend}")
                refs = reference.REFERENCE[(stem, backend)]
                for fname in FUNCTIONS:
                    for batch in BATCHES:
                        args = _args(d, rng, fname, batch, backend)
                        cands = [("before", lambda f=getattr(before[stem, backend], fname): f(*args)),
                                 ("after", lambda f=getattr(after, fname): f(*args))]
                        if fname != "gamma":
                            k = 0 if fname == "canonicalize" else 1
                            cands += [(v, lambda f=fs[k]: f(*args)) for v, fs in refs.items()]
                        t = measure(cands, repeats)
                        hand = min((t[v] for v in refs), default=None) if fname != "gamma" else None
                        rows.append([stem, backend, fname, f"{batch:,}", fmt_t(t["before"]), fmt_t(t["after"]),
                                     fmt_t(hand), fmt_r(t["after"] / t["before"]),
                                     fmt_r(hand and t["after"] / hand), fmt_r(hand and t["before"] / hand)])
                        ratios.setdefault((backend, batch), []).append(t["after"] / t["before"])
                        run.log(" | ".join(rows[-1]))
    table = md_table(HEADER, rows) + "\n\n" + summary(ratios)
    print(table)
    if not a.quick:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            "# Cost of the input checks and the singular-set mask\n\n"
            f"Generated by `python benchmarks/checks.py` ({info['cpu']}, {info['cores']} cores, torch "
            f"{info['torch']}, numpy {info['numpy']}; load average at start {info['loadavg_start']}, at end "
            f"{run._loadavg()}). float64, threads pinned to 1, median of {repeats} interleaved repeats; "
            f"*before*: the modules of commit {a.before} (no checks, no mask); *after*: `generated/`; "
            "*hand-written*: the faster variant of `benchmarks/reference.py` (no checks, no mask; none for "
            "gamma).\n\n" + table + "\n")
        print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
