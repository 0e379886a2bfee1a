#!/usr/bin/env python
"""How long ``cartan derive`` takes per shipped spec, against the targets of issue 10.

    nice -n 10 .venv/bin/python benchmarks/derive_times.py       # writes benchmarks/results/derive_times.md
    .venv/bin/python benchmarks/derive_times.py specs/car.yaml --repeats 1 --no-write
    git worktree add /tmp/base <commit>    # then: this checkout's cartan against that one's
    nice -n 10 .venv/bin/python benchmarks/derive_times.py specs/affine_points.yaml \
        --baseline /tmp/base --out benchmarks/results/derive_times_side_by_side.md

What is timed: the command line as a user runs it, ``python -m cartan derive SPEC -o TMP -q``
in a fresh interpreter (Python start, importing sympy, parsing, solving, the derive-time checks
and writing both modules), wall clock around the subprocess. Every spec runs ``--repeats``
times (default 3), the specs interleaved round by round so that a change in the machine's load
spreads over all of them; the median is compared with the target: **< 10 s for a planar spec,
< 20 s for a 3D spec**. A spec is 3D when its group has a quaternion parameter or its state holds
a quaternion (four components ``<prefix>w``, ``<prefix>x``, ``<prefix>y``, ``<prefix>z``, as
``p_w ... p_z`` of a ``{kind: quaternion}`` state or Ant's ``qw ... qz``). A run that fails
(non-zero exit) counts as missed and its error line is shown.

The table gives the load average (1, 5, 15 min) at the start and at the end, and beside each
wall time the child's CPU time (user + system): on a shared machine a loaded run's wall time is
longer, its CPU time hardly. Exit status 1 when a wall-time target is missed.

``--baseline DIR`` times a second cartan checkout (another revision, e.g. a ``git worktree``)
side by side: each run of a spec runs both, the same spec file, alternating which goes first,
and the table adds the baseline's medians and the ratios (this checkout / baseline). The
targets are judged on this checkout only.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tqdm import tqdm  # noqa: E402

import cartan  # noqa: E402
from cartan import spec as cartan_spec  # noqa: E402
from cartan.errors import CartanError  # noqa: E402

TARGETS = {"planar": 10.0, "3D": 20.0}  # seconds, CLI wall incl. the interpreter (issue 10)
RESULTS = ROOT / "benchmarks" / "results" / "derive_times.md"


def kind_of(path: Path) -> str:
    """"3D" for a spec with a quaternion parameter or a quaternion in its state, else "planar"."""
    system = cartan_spec.load(path)
    if any(p.kind == "quaternion" for p in system.params):
        return "3D"
    names = set(system.state_names)
    for name in names:
        prefix = name[:-1]
        if name.endswith("w") and prefix and all(prefix + c in names for c in "xyz"):
            return "3D"
    return "planar"


def _child_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def time_derive(path: Path, out: Path, timeout: float, root: Path = ROOT) -> tuple[float, float, str]:
    """(wall seconds, CPU seconds, "" or the error line) of one ``python -m cartan derive``
    subprocess run in ``root`` (whose ``cartan`` it imports); the CPU time (user + system of the
    child) hardly depends on the machine's load."""
    cmd = [sys.executable, "-m", "cartan", "derive", str(path.resolve()), "-o", str(out), "-q"]
    cpu0, start = _child_cpu(), time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return time.perf_counter() - start, _child_cpu() - cpu0, f"killed after {timeout:g} s"
    wall, cpu = time.perf_counter() - start, _child_cpu() - cpu0
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        return wall, cpu, f"exit {proc.returncode}: {lines[-1] if lines else ''}"
    return wall, cpu, ""


def shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return path.name


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def loadavg() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def _describe(root: Path) -> str:
    """The checkout's commit (``git rev-parse --short HEAD``), "+ uncommitted changes" where its
    cartan/ differs from it; no path (results files hold none)."""
    def git(*cmd):
        return subprocess.run(["git", *cmd], cwd=root, capture_output=True, text=True).stdout.strip()
    commit = git("rev-parse", "--short", "HEAD") or "unknown commit"
    dirty = git("status", "--porcelain", "--", "cartan")
    return f"commit {commit}" + (" + uncommitted changes in cartan/" if dirty else "")


def md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("specs", nargs="*", type=Path,
                    help="spec files (default: every specs/*.yaml)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per spec (default: 3; median)")
    ap.add_argument("--timeout", type=float, default=300.0,
                    help="seconds before a run is killed (default: 300)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not write the results file")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"results file (default: {shown(RESULTS)})")
    ap.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                    help="another cartan checkout, timed side by side (see the module docstring)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    if args.baseline is not None and not (args.baseline / "cartan" / "__init__.py").is_file():
        ap.error(f"--baseline {args.baseline}: expected a cartan checkout (no cartan/__init__.py there)")
    paths = args.specs or sorted((ROOT / "specs").glob("*.yaml"))
    try:
        kinds = {p: kind_of(p) for p in paths}
    except CartanError as exc:
        print(str(exc), file=sys.stderr)
        return 2

    load_start = loadavg()
    walls: dict[Path, list[float]] = {p: [] for p in paths}
    cpus: dict[Path, list[float]] = {p: [] for p in paths}
    errors: dict[Path, str] = {}
    base_walls: dict[Path, list[float]] = {p: [] for p in paths}
    base_cpus: dict[Path, list[float]] = {p: [] for p in paths}
    base_errors: dict[Path, str] = {}
    runs_per = 1 if args.baseline is None else 2
    with tempfile.TemporaryDirectory(prefix="cartan-derive-times-") as tmp:
        bar = tqdm(total=len(paths) * args.repeats * runs_per, desc="cartan derive", unit="run",
                   file=sys.stderr)
        for rep in range(args.repeats):
            for k, path in enumerate(paths):
                bar.set_postfix_str(path.stem)
                order = [(ROOT, walls, cpus, errors)]
                if args.baseline is not None:
                    order.append((args.baseline.resolve(), base_walls, base_cpus, base_errors))
                    order = order[::-1] if (rep + k) % 2 else order
                for j, (root, w_of, c_of, e_of) in enumerate(order):
                    wall, cpu, error = time_derive(path, Path(tmp) / f"r{rep}_{k}_{j}", args.timeout, root)
                    w_of[path].append(wall)
                    c_of[path].append(cpu)
                    if error:
                        e_of.setdefault(path, error)
                    bar.update()
        bar.close()
    load_end = loadavg()

    rows, verdicts, cpu_verdicts = [], {"planar": [], "3D": []}, {"planar": [], "3D": []}
    for path in paths:
        kind, target = kinds[path], TARGETS[kinds[path]]
        med, cpu = statistics.median(walls[path]), statistics.median(cpus[path])
        held = path not in errors and med < target
        cpu_held = path not in errors and cpu < target
        verdicts[kind].append((held, med, path.stem))
        cpu_verdicts[kind].append((cpu_held, cpu, path.stem))
        rows.append([path.stem, kind, f"< {target:g} s", " ".join(f"{w:.2f}" for w in walls[path]),
                     f"{med:.2f} s", "held" if held else "MISSED", f"{cpu:.2f} s",
                     "held" if cpu_held else "MISSED", errors.get(path, "").replace("|", "/")])
        if args.baseline is not None:
            b_med, b_cpu = statistics.median(base_walls[path]), statistics.median(base_cpus[path])
            rows[-1][-1:-1] = [" ".join(f"{w:.2f}" for w in base_walls[path]), f"{b_med:.2f} s",
                               f"{b_cpu:.2f} s", f"{med / b_med:.2f}", f"{cpu / b_cpu:.2f}"]
            if path in base_errors:
                rows[-1][-1] = "; ".join(filter(None, [rows[-1][-1], "baseline: " + base_errors[path]]))
    header = ["spec", "kind", "target", "wall runs (s)", "wall median", "verdict (wall)",
              "CPU median", "verdict (CPU)"]
    if args.baseline is not None:
        header += ["baseline wall runs (s)", "baseline wall median", "baseline CPU median",
                   "wall ratio", "CPU ratio"]
    table = md_table(header + ["error"], rows)
    summary = []
    for what, table_of in (("wall", verdicts), ("CPU", cpu_verdicts)):
        for kind in ("planar", "3D"):
            if not table_of[kind]:
                continue
            worst = max(table_of[kind], key=lambda v: v[1])
            missed = [stem for held, _, stem in table_of[kind] if not held]
            summary.append(f"- {what}: every {kind} spec < {TARGETS[kind]:g} s: "
                           + ("**held**" if not missed else f"**missed** by {', '.join(missed)}")
                           + f" (slowest: {worst[2]}, median {worst[1]:.2f} s; "
                           f"{len(table_of[kind])} specs)")
    import sympy
    head = (f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"sympy {sympy.__version__}, cartan {cartan.__version__}; load average (1, 5, 15 min) "
            f"at start {load_start}, at end {load_end}")
    command = " ".join(["python benchmarks/derive_times.py", *(shown(p) for p in args.specs),
                        *([f"--repeats {args.repeats}"] if args.repeats != 3 else []),
                        *(["--baseline BASE"] if args.baseline is not None else [])])
    baseline = []
    if args.baseline is not None:
        baseline = ["", f"Baseline (BASE): {_describe(args.baseline)}; this checkout: {_describe(ROOT)}. Ratios "
                        f"are this checkout's median over the baseline's (< 1: faster), from runs "
                        f"alternating which of the two goes first."]
    text = "\n".join([
        "# Derive times: `cartan derive SPEC` per shipped spec",
        "",
        f"Generated by `{command}` ({head}).",
        f"Wall clock of `python -m cartan derive SPEC -o TMP -q` in a fresh interpreter "
        f"(interpreter start, imports, parse, solve, checks, writing both modules), "
        f"{args.repeats} runs per spec interleaved round by round, median against the target "
        f"of issue 10 (planar < 10 s, 3D < 20 s). The target is on the wall time; the CPU time "
        f"(user + system of the child process) is given beside it because the machine is "
        f"shared: with a load average above its core count, the wall time mostly measures the "
        f"other processes, and the CPU time is what an idle machine's wall time would be, up to "
        f"the waits for the disk.",
        *baseline,
        "",
        *summary,
        "",
        table,
        "",
    ])
    print(text)
    if not args.no_write:
        from cartan.files import write_atomic
        write_atomic(args.out, text)
        print(f"wrote {shown(args.out)}", file=sys.stderr)
    return 0 if all(h for v in verdicts.values() for h, _, _ in v) else 1


if __name__ == "__main__":
    sys.exit(main())
