#!/usr/bin/env python
"""cartan benchmarks: derivation, generated code, training step. Writes docs/benchmarks.md.

    .venv/bin/python benchmarks/run.py            # full run (under 10 minutes on 2 cores)
    .venv/bin/python benchmarks/run.py --quick    # smoke run (about a minute)

Method (the machine is shared and noisy): threads pinned to 1 (OMP/MKL/OPENBLAS env before
numpy is imported, torch.set_num_threads(1)); every comparison is measured side by side in one
process, candidates interleaved (order alternating per repeat), after warm-up, with gc off while
timing; a sample is ``loops`` calls with ``loops`` calibrated to >= 5 ms (>= 1 call), and the
figure quoted is the median per-call time over the repeats. Ratios are ratios of medians from
the same interleaved run. See docs/benchmarks.md for what each column means.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS",
           "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shlex  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import sympy as sp  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
try:
    torch.set_num_interop_threads(1)
except RuntimeError:
    pass

ROOT = Path(__file__).resolve().parent.parent

import cartan  # noqa: E402
from cartan.solver import delta_symbol  # noqa: E402

import reference  # noqa: E402  (benchmarks/, the script's own folder)

T_START = time.perf_counter()


def log(msg):
    print(f"[{time.perf_counter() - T_START:6.1f}s] {msg}", flush=True)


# =============================================================================== timing

def _time_once(fn, loops):
    t = time.perf_counter()
    for _ in range(loops):
        fn()
    return time.perf_counter() - t


def measure(cands, repeats, target=5e-3, warmup=2):
    """Median seconds per call of each zero-argument callable, interleaved; {name: seconds}.

    Per candidate: ``warmup`` untimed calls, then calibration (one timed call; if under
    ``target``, ``loops`` grows until a sample takes >= target), then ``repeats`` samples of
    ``loops`` calls, candidates interleaved and their order reversed every other repeat.
    """
    gc_was = gc.isenabled()
    loops = {}
    for name, fn in cands:
        for _ in range(warmup):
            fn()
        n = 1
        t = _time_once(fn, n)
        while t < target and n < 1 << 16:
            n = min(1 << 16, max(2 * n, int(n * target / max(t, 1e-9) * 1.1)))
            t = _time_once(fn, n)
        loops[name] = n
    samples = {name: [] for name, _ in cands}
    gc.collect()
    gc.disable()
    try:
        for r in range(repeats):
            order = cands if r % 2 == 0 else cands[::-1]
            for name, fn in order:
                samples[name].append(_time_once(fn, loops[name]) / loops[name])
    finally:
        if gc_was:
            gc.enable()
    return {name: statistics.median(s) for name, s in samples.items()}


def fmt_t(s):
    if s is None:
        return "-"
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def fmt_r(r, nd=2):
    return "-" if r is None else f"{r:.{nd}f}"


OTHER_SCRIPTS = """Other benchmark scripts, each with its results file: `benchmarks/derive_times.py`
(`cartan derive` wall and CPU time for every shipped spec, planar < 10 s and 3D < 20 s:
[`benchmarks/results/derive_times.md`](../benchmarks/results/derive_times.md)),
`benchmarks/plan_step.py` (the planner's cost per control step, split into model, frame and
planner: [`benchmarks/results/plan_step.md`](../benchmarks/results/plan_step.md)),
`benchmarks/ensemble_step.py` (an ensemble's training step against a deterministic model's:
[`benchmarks/results/ensemble_step.md`](../benchmarks/results/ensemble_step.md)),
`benchmarks/denormals.py` (a long run's training update with IEEE subnormals against
subnormals flushed to zero, `--flush-denormals`:
[`benchmarks/results/denormals.md`](../benchmarks/results/denormals.md)) and
`benchmarks/before_after.py` (the generator before and after its per-run statements:
[`benchmarks/results/before_after.md`](../benchmarks/results/before_after.md)).
"""


def md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


# =============================================================================== machine

def machine_info(argv):
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    flags = ""
    try:
        txt = Path("/proc/cpuinfo").read_text()
        m = re.search(r"^flags\s*:(.*)$", txt, re.M)
        if m:
            fl = m.group(1).split()
            flags = ", ".join(f for f in ("avx2", "avx512f", "fma") if f in fl)
    except OSError:
        pass
    mem = ""
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text()).group(1))
        mem = f"{kb / 2**20:.0f} GiB"
    except (OSError, AttributeError):
        pass
    return {
        "cores": os.cpu_count(), "cpu": model, "cpu_flags": flags, "memory": mem,
        "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
        "sympy": sp.__version__, "platform": platform.platform(),
        "command": "python benchmarks/run.py" + ("" if not argv else " " + " ".join(shlex.quote(a) for a in argv)),
        "loadavg_start": _loadavg(),
    }


def _loadavg():
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


# =============================================================================== 1. derivation

ALL_SPECS = sorted(p.stem for p in (ROOT / "specs").glob("*.yaml"))
NAIVE_DEFAULT = ["car", "reacher", "parking", "two_points", "goal", "cartpole", "point_mass",
                 "linear_scaling", "planar_quadrotor"]


def cartan_cli():
    exe = Path(sys.executable).parent / "cartan"
    return [str(exe)] if exe.exists() else [sys.executable, str(ROOT / "cli.py")]


def bench_derive_cli(stem, tmp):
    cmd = cartan_cli() + ["derive", f"specs/{stem}.yaml", "-o", tmp]
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    m = re.search(r"solved in ([0-9.]+) s", p.stdout)
    return {"wall": wall, "solve": float(m.group(1)) if m else None, "rc": p.returncode,
            "err": p.stderr.strip().splitlines()[-1] if p.returncode else ""}


def bench_naive(stem, timeout, blocks=False, check_timeout=120):
    """Run benchmarks/naive.py; ``timeout`` bounds the naive derivation (solve + simplify) only,
    the untimed check after it gets ``check_timeout`` more seconds."""
    import threading

    cmd = [sys.executable, str(ROOT / "benchmarks" / "naive.py"), f"specs/{stem}.yaml"] + (["--blocks"] if blocks else [])
    t = time.perf_counter()
    stages = {}
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines = []

    def read_out():
        for line in p.stdout:
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            stages[d["stage"]] = d

    def read_err():
        err_lines.extend(p.stderr.readlines())

    threads = [threading.Thread(target=read_out, daemon=True), threading.Thread(target=read_err, daemon=True)]
    for th in threads:
        th.start()
    timed_out = False
    while p.poll() is None:
        limit = timeout + (check_timeout if "simplify" in stages else 0)
        if time.perf_counter() - t > limit:
            p.kill()
            timed_out = "simplify" not in stages
            break
        time.sleep(0.05)
    p.wait()
    for th in threads:
        th.join(timeout=5)
    wall = time.perf_counter() - t
    err = "".join(err_lines).strip().splitlines()
    res = {"wall": wall, "timeout": timeout if timed_out else None, "solve": stages.get("solve"),
           "simplify": stages.get("simplify"), "check": stages.get("check"), "rc": p.returncode,
           "err": "" if p.returncode == 0 or timed_out else (err or [""])[-1]}
    return res


def section_derive(args):
    log("derivation: cartan derive (CLI, subprocess, fresh interpreter) per spec")
    rows = []
    cli = {}
    with tempfile.TemporaryDirectory() as tmp:
        for stem in args.derive_specs:
            runs = [bench_derive_cli(stem, tmp) for _ in range(args.derive_repeats)]
            walls = [r["wall"] for r in runs]
            solves = [r["solve"] for r in runs if r["solve"] is not None]
            cli[stem] = {"wall": statistics.median(walls), "solve": statistics.median(solves) if solves else None,
                         "rc": max(r["rc"] for r in runs), "err": runs[-1]["err"]}
            log(f"  {stem}: {cli[stem]['wall']:.2f} s wall, solve {cli[stem]['solve']}")
    naive = {}
    naive_specs = args.naive_specs
    for stem in naive_specs:
        log(f"derivation: naive sympy.solve + simplify on {stem} (timeout {args.naive_timeout} s)")
        naive[stem] = bench_naive(stem, args.naive_timeout)
        if stem == "parking":
            log("derivation: naive, parking block by block (car + goal, each solved once)")
            naive["parking (per block)"] = bench_naive(stem, args.naive_timeout, blocks=True)
    for stem in args.derive_specs:
        c = cli[stem]
        keys = [k for k in naive if k == stem or k.startswith(stem + " (")]
        if not keys:
            rows.append(_derive_row(stem, c, None))
        for k in keys:
            rows.append(_derive_row(k, c, naive[k]))
    return {"cli": cli, "naive": naive, "rows": rows}


def _derive_row(name, c, n):
    wall = c["wall"]
    base = [name, f"{wall:.2f} s" + ("" if c["rc"] == 0 else f" (rc {c['rc']})"),
            "-" if c["solve"] is None else f"{c['solve']:.2f} s"]
    if n is None:
        return base + ["not run (`--naive-all`)", "-", "-", "-", "-", "-"]
    if n["timeout"]:
        got = "solve done, simplify" if n["solve"] else "solve"
        t_txt = f"timeout > {n['timeout']} s ({got} unfinished)"
        naive_s = None
    elif n["simplify"] is None:
        t_txt = f"failed: {n['err'][:60]}"
        naive_s = None
    else:
        naive_s = n["simplify"]["seconds"]
        t_txt = f"{naive_s:.2f} s (solve {n['solve']['seconds']:.2f} s)"
    branches = n["solve"]["branches"] if n["solve"] else "?"
    ck = n.get("check")
    if ck:
        match = ck["matching_branches"]
        valid = sum(1 for b in ck["per_branch"] if b["valid_frac"] > 0.99)
        half = any(b["atan_half_angle"] for b in ck["per_branch"])
        dens = sorted({d for b in ck["per_branch"] for d in b["atan_denominators"]})
        right = "yes" if ck["right_single_branch"] else "no"
        br = f"{branches} ({valid} solve the equations, {len(match)} = cartan's)"
        form = ("half-angle atan" + (f", singular at {' = 0, '.join(dens)} = 0" if dens else "")) if half else "closed form"
    elif "per block" in name and n["solve"]:
        br = f"{branches} = " + " x ".join(f"{v} ({k})" for k, v in n["solve"]["per_block"].items())
        right, form = "no" if branches != 1 else "yes", "as car / goal"
    else:
        br, right, form = str(branches), "?", "-"
    ratio_solve = f"{naive_s / c['solve']:.2g}x" if naive_s and c["solve"] else (
        f"> {n['timeout'] / c['solve']:.0f}x" if n["timeout"] and c["solve"] else "-")
    ratio_wall = f"{naive_s / wall:.2g}x" if naive_s else (f"> {n['timeout'] / wall:.0f}x" if n["timeout"] else "-")
    return base + [t_txt, br, right, form, ratio_solve, ratio_wall]


DERIVE_HEADER = ["spec", "cartan derive (CLI wall)", "cartan solve (in CLI)", "naive solve+simplify",
                 "naive branches", "naive right single branch", "naive form", "naive / cartan solve",
                 "naive / cartan CLI wall"]


# =============================================================================== 2. generated code

CODE_SPECS = ["car", "parking", "reacher"]


def load_generated(stem, backend):
    return cartan.load_frame(ROOT / "generated" / f"{stem}_{backend}.py", backend)


def lambdify_route(frame, backend):
    """sympy.lambdify(cse=True) on cartan's own frame expressions, outputs stacked batch-first."""
    x = list(frame.system.state)
    u = list(frame.system.control)
    deltas = [delta_symbol(s) for s in x]
    f_rho = sp.lambdify(x, list(frame.rho), modules=backend, cse=True)
    identity_u = tuple(frame.canonical_control) == tuple(u)
    f_u = None if identity_u else sp.lambdify(x + u, list(frame.canonical_control), modules=backend, cse=True)
    f_rec = sp.lambdify(x + deltas, list(frame.reconstruct), modules=backend, cse=True)
    if backend == "numpy":
        def cols(a):
            return tuple(np.moveaxis(a, -1, 0))

        def stack(entries, like):
            entries = [e if isinstance(e, np.ndarray) else np.full(like.shape[:-1], e, like.dtype) for e in entries]
            return np.stack(np.broadcast_arrays(*entries), axis=-1)
    else:
        def cols(a):
            return a.unbind(-1)

        def stack(entries, like):
            entries = [e if isinstance(e, torch.Tensor) else torch.full(like.shape[:-1], e, dtype=like.dtype)
                       for e in entries]
            return torch.stack(torch.broadcast_tensors(*entries), dim=-1)

    def canonicalize(state, control):
        reduced = stack(f_rho(*cols(state)), state)
        return reduced, (control if identity_u else stack(f_u(*cols(state), *cols(control)), control))

    def reconstruct(state, delta_bar):
        return stack(f_rec(*cols(state), *cols(delta_bar)), delta_bar)

    return canonicalize, reconstruct


def _peak_numpy(fn):
    gc.collect()
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
        del out
    finally:
        tracemalloc.stop()
    return peak - before


def _peak_torch(fn):
    """Peak bytes live in torch's CPU allocator during fn(), from the profiler's memory events."""
    import torch.profiler as P

    gc.collect()
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)  # the profiler (kineto) prints start/stop lines on fd 2
    try:
        with P.profile(activities=[P.ProfilerActivity.CPU], profile_memory=True) as prof:
            out = fn()
            del out
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    evs = [(e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    evs.sort()
    cur = peak = 0
    for _, nb in evs:
        cur += nb
        peak = max(peak, cur)
    return peak


def section_codegen(args):
    results = []
    derivs = {stem: cartan.derive(ROOT / "specs" / f"{stem}.yaml") for stem in CODE_SPECS}
    rng = np.random.default_rng(0)
    for stem in CODE_SPECS:
        d = derivs[stem]
        pool_x = d.sample_states(rng, 4096)
        pool_u = d.sample_controls(rng, 4096)
        pool_d = rng.normal(scale=0.1, size=pool_x.shape)
        n, m, k = pool_x.shape[1], pool_u.shape[1], len(d.frame.rho)
        for backend in ("numpy", "torch"):
            gen = load_generated(stem, backend)
            lam_c, lam_r = lambdify_route(d.frame, backend)
            refs = reference.REFERENCE[(stem, backend)]
            for dtype in ("float32", "float64"):
                for batch in args.batches:
                    reps = int(np.ceil(batch / 4096))
                    x = np.ascontiguousarray(np.tile(pool_x, (reps, 1))[:batch].astype(dtype))
                    u = np.ascontiguousarray(np.tile(pool_u, (reps, 1))[:batch].astype(dtype))
                    db = np.ascontiguousarray(np.tile(pool_d, (reps, 1))[:batch].astype(dtype))
                    if backend == "torch":
                        x, u, db = (torch.from_numpy(a) for a in (x, u, db))
                    for fname in ("canonicalize", "reconstruct"):
                        if fname == "canonicalize":
                            args_ = (x, u)
                            gen_f = gen.canonicalize
                            lam_f = lam_c
                            ref_fs = {v: fs[0] for v, fs in refs.items()}
                            out_elems = batch * k
                            in_elems = batch * n
                        else:
                            args_ = (x, db)
                            gen_f = gen.reconstruct
                            lam_f = lam_r
                            ref_fs = {v: fs[1] for v, fs in refs.items()}
                            out_elems = batch * n
                            in_elems = 2 * batch * n
                        first = (lambda o: o[0]) if fname == "canonicalize" else (lambda o: o)
                        # correctness: all routes agree with the generated code
                        want = np.asarray(first(gen_f(*args_)))
                        tol = 1e-5 if dtype == "float32" else 1e-12
                        for nm, f in [("lambdify", lam_f)] + [(f"ref-{v}", g) for v, g in ref_fs.items()]:
                            got = np.asarray(first(f(*args_)))
                            if got.shape != want.shape or got.dtype != want.dtype or not np.allclose(got, want, atol=tol, rtol=tol):
                                raise AssertionError(f"{stem} {backend} {dtype} {batch} {fname}: {nm} disagrees")
                        tot = in_elems + out_elems
                        if backend == "numpy":
                            src = np.ones(tot, dtype=dtype)
                            dst = np.empty_like(src)
                            floor = lambda: np.copyto(dst, src)  # noqa: E731
                        else:
                            src = torch.ones(tot, dtype=getattr(torch, dtype))
                            dst = torch.empty_like(src)
                            floor = lambda: dst.copy_(src)  # noqa: E731
                        cands = [("gen", lambda: gen_f(*args_)), ("lambdify", lambda: lam_f(*args_)),
                                 ("floor", floor)]
                        cands += [(f"ref-{v}", (lambda g: lambda: g(*args_))(g)) for v, g in ref_fs.items()]
                        repeats = args.repeats_large if batch >= 1 << 18 else args.repeats
                        with torch.no_grad():
                            # at large batch the correctness check above was the warm-up call
                            t = measure(cands, repeats, warmup=0 if batch >= 1 << 18 else 2)
                        best_ref = min((v for v in ref_fs), key=lambda v: t[f"ref-{v}"])
                        rec = {"spec": stem, "backend": backend, "dtype": dtype, "batch": batch, "fn": fname,
                               "gen": t["gen"], "lambdify": t["lambdify"], "floor": t["floor"],
                               "ref": t[f"ref-{best_ref}"], "ref_variant": best_ref,
                               **{f"ref-{v}": t[f"ref-{v}"] for v in ref_fs},
                               "bytes_out": out_elems * np.dtype(dtype).itemsize,
                               "bytes_floor": tot * np.dtype(dtype).itemsize}
                        if batch == max(args.batches):
                            peak = _peak_numpy if backend == "numpy" else _peak_torch
                            with torch.no_grad():
                                rec["peak_gen"] = peak(lambda: gen_f(*args_))
                                rec["peak_lambdify"] = peak(lambda: lam_f(*args_))
                                rec["peak_ref"] = peak(lambda: ref_fs[best_ref](*args_))
                        results.append(rec)
                        del src, dst
                    log(f"  {stem} {backend} {dtype} batch {batch}: "
                        + ", ".join(f"{r['fn']} gen/ref {r['gen'] / r['ref']:.2f} lam/gen {r['lambdify'] / r['gen']:.2f}"
                                    for r in results[-2:]))
                    del x, u, db
                    gc.collect()
    return results


CODE_HEADER = ["spec", "backend", "dtype", "batch", "generated", "hand-written (a)", "lambdify (b)",
               "copy floor (c)", "gen / (a)", "lambdify / (a)", "gen / (c)", "lambdify / (c)",
               "lambdify / gen"]


def code_rows(results, fname):
    rows = []
    for r in results:
        if r["fn"] != fname:
            continue
        rows.append([r["spec"], r["backend"], r["dtype"], f"{r['batch']:,}", fmt_t(r["gen"]),
                     f"{fmt_t(r['ref'])} ({r['ref_variant']})", fmt_t(r["lambdify"]), fmt_t(r["floor"]),
                     fmt_r(r["gen"] / r["ref"]), fmt_r(r["lambdify"] / r["ref"]), fmt_r(r["gen"] / r["floor"], 1),
                     fmt_r(r["lambdify"] / r["floor"], 1), fmt_r(r["lambdify"] / r["gen"])])
    return rows


def mem_rows(results):
    rows = []
    mb = lambda b: f"{b / 2**20:.0f} MB"  # noqa: E731
    for r in results:
        if "peak_gen" not in r:
            continue
        o = r["bytes_out"]
        rows.append([r["spec"], r["backend"], r["dtype"], r["fn"], mb(o),
                     f"{mb(r['peak_gen'])} ({r['peak_gen'] / o:.1f}x)",
                     f"{mb(r['peak_ref'])} ({r['peak_ref'] / o:.1f}x)",
                     f"{mb(r['peak_lambdify'])} ({r['peak_lambdify'] / o:.1f}x)"])
    return rows


MEM_HEADER = ["spec", "backend", "dtype", "function", "output size", "generated peak", "hand-written peak",
              "lambdify peak"]


# =============================================================================== 3. training

def section_training(args):
    data = {}
    for stem in ("parking", "reacher"):
        d = cartan.derive(ROOT / "specs" / f"{stem}.yaml")
        rng = np.random.default_rng(1)
        x = d.sample_states(rng, args.train_pool)
        u = d.sample_controls(rng, args.train_pool)
        xn = x + rng.normal(scale=0.05, size=x.shape)
        data[stem] = tuple(torch.as_tensor(a, dtype=torch.float32) for a in (x, u, xn))
    width = {"parking": 128, "reacher": 64}
    try:
        from cartan.harness.models import BaselineModel, SymmetricModel
        source = "cartan.harness.models (BaselineModel, SymmetricModel)"
    except Exception as exc:  # noqa: BLE001 - fall back to the self-contained models below
        BaselineModel = SymmetricModel = None
        source = f"self-contained MLP (harness models unavailable: {type(exc).__name__})"
    rows, results = [], []
    batch = 256
    for stem in ("parking", "reacher"):
        x, u, xn = data[stem]
        n, m = x.shape[1], u.shape[1]
        frame_path = ROOT / "generated" / f"{stem}_torch.py"
        frame = load_generated(stem, "torch")
        for layers in (1, 2, 3):
            g = torch.Generator().manual_seed(0)
            if BaselineModel is not None:
                base = BaselineModel(n, m, layers, width[stem], generator=g)
                sym = SymmetricModel(str(frame_path), layers, width[stem], generator=g)
                base.fit_normalization(x, u, xn)
                sym.fit_normalization(x, u, xn)
            else:
                base, sym = _fallback_models(frame, n, m, layers, width[stem])
            models = {"baseline": base, "symmetric": sym}
            opts = {k: torch.optim.Adam(mdl.net.parameters(), lr=3e-4, weight_decay=1e-4) for k, mdl in models.items()}
            nb = x.shape[0] // batch
            batches = [(x[i * batch:(i + 1) * batch], u[i * batch:(i + 1) * batch], xn[i * batch:(i + 1) * batch])
                       for i in range(nb)]
            pre = {}
            for k, mdl in models.items():
                with torch.no_grad():
                    pre[k] = [mdl.prepare(*b) for b in batches]
            state = {"i": 0}

            def step_e2e(k):
                mdl, opt = models[k], opts[k]
                bx, bu, bxn = batches[state["i"] % nb]
                state["i"] += 1
                loss = torch.mean((mdl(bx, bu) - (bxn - bx)) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            def step_loss(k):
                mdl, opt = models[k], opts[k]
                b = batches[state["i"] % nb]
                state["i"] += 1
                loss = mdl.loss(*b)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            def step_pre(k):
                mdl, opt = models[k], opts[k]
                z, t = pre[k][state["i"] % nb]
                state["i"] += 1
                loss = torch.mean((mdl.net(z) - t) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            for mode, step in (("end-to-end", step_e2e), ("loss()", step_loss), ("precomputed", step_pre)):
                t = measure([(k, (lambda k: lambda: step(k))(k)) for k in models], args.train_repeats,
                            target=20e-3, warmup=10)
                r = {"spec": stem, "layers": layers, "width": width[stem], "mode": mode,
                     "baseline": t["baseline"], "symmetric": t["symmetric"]}
                results.append(r)
                rows.append([stem, layers, width[stem], mode, fmt_t(r["baseline"]), fmt_t(r["symmetric"]),
                             fmt_r(r["symmetric"] / r["baseline"])])
            log(f"  training {stem} {layers} layer(s): " + ", ".join(
                f"{r['mode']} sym/base {r['symmetric'] / r['baseline']:.2f}" for r in results[-3:]))
    return {"rows": rows, "results": results, "source": source}


def _fallback_models(frame, n, m, layers, width):
    """Self-contained baseline/symmetric models with the harness's interface (used only if the
    harness models cannot be imported)."""
    from torch import nn

    def mlp(i, o):
        mods, d = [], i
        for _ in range(layers):
            mods += [nn.Linear(d, width), nn.SiLU()]
            d = width
        return nn.Sequential(*mods, nn.Linear(d, o))

    class Base(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = mlp(n + m, n)

        def forward(self, x, u):
            return self.net(torch.cat([x, u], -1))

        def prepare(self, x, u, xn):
            return torch.cat([x, u], -1), xn - x

        def loss(self, x, u, xn):
            z, t = self.prepare(x, u, xn)
            return torch.mean((self.net(z) - t) ** 2)

    class Sym(Base):
        def __init__(self):
            nn.Module.__init__(self)
            self.net = mlp(len(frame.REDUCED_NAMES) + m, n)

        def forward(self, x, u):
            return frame.reconstruct(x, self.net(torch.cat(frame.canonicalize(x, u), -1)))

        def prepare(self, x, u, xn):
            return torch.cat(frame.canonicalize(x, u), -1), frame.reduce_delta(x, xn - x)

    return Base(), Sym()


TRAIN_HEADER = ["env", "hidden layers", "width", "step", "baseline", "symmetric", "symmetric / baseline"]


# =============================================================================== main

def targets(derive, code, train, args):
    out = []
    big = max(args.batches)
    if code:
        worst = max(code, key=lambda r: r["gen"] / r["ref"])
        miss = [r for r in code if r["gen"] / r["ref"] > 1.0]
        out.append(("generated no slower than hand-written (gen / (a) <= 1.0), every batch, backend and dtype",
                    "holds" if not miss else f"missed in {len(miss)} of {len(code)} cases",
                    f"worst {worst['gen'] / worst['ref']:.2f} ({worst['spec']} {worst['backend']} {worst['dtype']} "
                    f"batch {worst['batch']:,} {worst['fn']}); misses by batch: "
                    + ", ".join(f"{b:,}: {sum(1 for r in miss if r['batch'] == b)}/{sum(1 for r in code if r['batch'] == b)}"
                                for b in args.batches)))
        for b in args.batches:  # one line per batch size: the range of gen / (a) per backend
            for backend in ("numpy", "torch"):
                rs = [r for r in code if r["batch"] == b and r["backend"] == backend]
                if not rs:
                    continue
                bad = [r for r in rs if r["gen"] / r["ref"] > 1.0]
                lo, hi = min(rs, key=lambda r: r["gen"] / r["ref"]), max(rs, key=lambda r: r["gen"] / r["ref"])
                out.append((f"  gen / (a) <= 1.0 at batch {b:,}, {backend}",
                            "holds" if not bad else f"missed in {len(bad)} of {len(rs)}",
                            f"{lo['gen'] / lo['ref']:.2f} to {hi['gen'] / hi['ref']:.2f} (worst {hi['spec']} "
                            f"{hi['dtype']} {hi['fn']})"))
        large = [r for r in code if r["batch"] == big]
        lmiss = [r for r in large if r["lambdify"] / r["gen"] < 2]
        lo = min(large, key=lambda r: r["lambdify"] / r["gen"])
        hi = max(large, key=lambda r: r["lambdify"] / r["gen"])
        out.append((f">= 2x faster than lambdify at batch {big:,}",
                    "holds" if not lmiss else f"missed in {len(lmiss)} of {len(large)} cases",
                    f"lambdify / gen from {lo['lambdify'] / lo['gen']:.2f} ({lo['spec']} {lo['backend']} {lo['dtype']} "
                    f"{lo['fn']}) to {hi['lambdify'] / hi['gen']:.2f}"))
        pairs = {}
        for r in large:
            pairs.setdefault((r["spec"], r["backend"], r["dtype"]), {})[r["fn"]] = r
        ratios = []
        for key, p in pairs.items():
            if len(p) == 2:
                g = p["canonicalize"]["gen"] + p["reconstruct"]["gen"]
                f = p["canonicalize"]["floor"] + p["reconstruct"]["floor"]
                ratios.append((g / f, key))
        bad = [r for r in ratios if r[0] > 4]
        w = max(ratios)
        out.append((f"canonicalize + reconstruct within 4x of the copy floor at batch {big:,}",
                    "holds" if not bad else f"missed in {len(bad)} of {len(ratios)} cases",
                    f"(gen c + gen r) / (floor c + floor r) from {min(ratios)[0]:.1f} to {w[0]:.1f} ({' '.join(w[1])})"))
    if train:
        e2e = [r for r in train["results"] if r["mode"] == "end-to-end"]
        bad = [r for r in e2e if r["symmetric"] / r["baseline"] > 1.3]
        w = max(e2e, key=lambda r: r["symmetric"] / r["baseline"])
        pre = [r["symmetric"] / r["baseline"] for r in train["results"] if r["mode"] == "precomputed"]
        out.append(("symmetric training step within 1.3x of baseline (end-to-end: canonicalize -> MLP -> reconstruct)",
                    "holds" if not bad else f"missed in {len(bad)} of {len(e2e)} cases",
                    f"worst {w['symmetric'] / w['baseline']:.2f} ({w['spec']}, {w['layers']} layer(s)); with the "
                    f"harness's precomputed inputs {min(pre):.2f}-{max(pre):.2f}"))
    if derive:
        walls = derive["cli"]
        bad = [s for s, c in walls.items() if c["wall"] >= 10 or c["rc"]]
        w = max(walls, key=lambda s: walls[s]["wall"])
        out.append(("every spec derives in < 10 s (CLI wall incl. interpreter start)",
                    "holds" if not bad else f"missed for {', '.join(bad)}",
                    f"slowest {w} {walls[w]['wall']:.2f} s; solve alone <= "
                    f"{max(c['solve'] or 0 for c in walls.values()):.2f} s"))
    return out


def _previous_derivation(path):
    """(section text, target row) of the derivation section of an earlier docs/benchmarks.md, or
    (None, None): kept when this run skips the derivation (``--only code,train``)."""
    try:
        old = path.read_text()
    except OSError:
        return None, None
    m = re.search(r"\n## 1\. Derivation\n(.*?)(?=\n## 2\.|\n## 3\.|\Z)", old, re.S)
    row = re.search(r"^\| (?:\(earlier run, section 1\) )?every spec derives.*$", old, re.M)
    row = row.group(0).replace("| (earlier run, section 1) ", "| ", 1) if row else None
    return (m.group(1).strip("\n") if m else None), row


def write_doc(path, info, derive, code, train, tgts, args, elapsed):
    kept, kept_row = (None, None) if derive else _previous_derivation(path)
    L = []
    L.append("# Benchmarks\n")
    L.append("Generated by `benchmarks/run.py` (`--quick` for a smoke run); rerun it to refresh every number "
             "here.\n")
    L.append("## Machine\n")
    L.append(md_table(["", ""], [
        ["command", f"`{info['command']}`"], ["cores", info["cores"]], ["CPU", f"{info['cpu']} ({info['cpu_flags']})"],
        ["memory", info["memory"]], ["python", info["python"]], ["torch", info["torch"]], ["numpy", info["numpy"]],
        ["sympy", info["sympy"]], ["platform", info["platform"]],
        ["threads", "1 (OMP/MKL/OPENBLAS_NUM_THREADS=1 before numpy import, torch.set_num_threads(1))"],
        ["load average (1/5/15 min) at start / end", f"{info['loadavg_start']} / {info['loadavg_end']}"],
        ["run wall time", f"{elapsed:.0f} s"],
    ]))
    L.append("\nThe machine is shared with other jobs (the load average above says how busy): absolute "
             "times are noisy, so every comparison is a ratio of medians from one interleaved run "
             "(candidates alternate order each repeat, warm-up first, gc off, >= 5 ms per sample). "
             f"Repeats: {args.repeats} (batch < 262,144), {args.repeats_large} (larger), "
             f"{args.train_repeats} (training).\n")
    L.append("## Targets\n")
    L.append("Checked on the shipped `generated/` modules (issue 12's targets: generated <= 1.0x the "
             "hand-written reference at every batch, backend and dtype; canonicalize + reconstruct <= 4x the copy "
             "floor at the largest batch; the symmetric training step with the frame inside the step <= 1.3x "
             "the baseline's).\n")
    L.append(md_table(["target", "status", "numbers"], tgts) + (f"\n{kept_row.replace('| every spec', '| (earlier run, section 1) every spec', 1)}" if kept_row else ""))
    L.append("\n" + OTHER_SCRIPTS)
    if kept:
        L.append("\n## 1. Derivation\n")
        L.append("Not rerun in this run (`--only` without `derive`): the section below is the earlier run's, "
                 "kept as it was.\n")
        L.append(kept.replace("Not rerun in this run (`--only` without `derive`): the section below is the earlier "
                              "run's, kept as it was.\n\n", ""))
    if derive:
        L.append("\n## 1. Derivation\n")
        L.append("`cartan derive specs/<spec>.yaml -o <tmp>` as a subprocess (fresh interpreter: includes "
                 "Python start, importing sympy/torch, solving, the checks and writing both modules), "
                 f"{'one run' if args.derive_repeats == 1 else f'median of {args.derive_repeats} runs'} per spec; "
                 f"*cartan solve* is the `solved in` time the CLI prints (parse + solve + "
                 "checks, in-process). *Naive*: `benchmarks/naive.py` in a subprocess with a "
                 f"{args.naive_timeout} s timeout: `sympy.solve` of the same cross-section equations in the "
                 "declared parameters (angles as real unknowns under cos/sin, no (c, s) pair, no state "
                 "constraints), then `sympy.simplify` of every gamma and rho component of every branch; its time "
                 "excludes interpreter start and the check. The check (untimed) compares each naive branch with "
                 "cartan's gamma and rho at 2000 random valid states (angles mod 2 pi) and evaluates the "
                 "cross-section residual: *solve the equations* = residual < 1e-8 at > 99% of states. "
                 "*per block*: the composite solved block by block (car once, goal once, as cartan does), "
                 "times summed. *naive / cartan solve* compares like with like (in-process solving; cartan's "
                 "includes its group-axiom and invariance checks, so for the translation-only specs, where "
                 "`sympy.solve` is instantaneous, it is below 1).\n")
        L.append(md_table(DERIVE_HEADER, derive["rows"]))
        L.append("\nThe naive route is run by default on the specs the issue names (car, reacher, parking, "
                 "two_points) and the cheap translation-only ones; landmark, reacher_v5, parking_joint and "
                 "unicycle are variations of the car/reacher equations (`sympy.solve` alone took 4-10 s each "
                 "in a trial run, before simplify), so they are opt-in (`--naive-all`) to keep the run under "
                 "10 minutes.")
        forms = [(k, v["check"]["gamma_text"]) for k, v in derive["naive"].items() if v.get("check")]
        if forms:
            L.append("\nNaive gamma, first branch (for the rotation specs):\n")
            for k, g in forms:
                if any("atan" in e for br in g for e in br):
                    shown = [e for e in g[0] if "atan" in e or "sqrt" in e][:3]
                    L.append(f"- {k}: `{'`, `'.join(shown)}`" + (", ..." if len(shown) < len(g[0]) else ""))
    if code:
        big = max(args.batches)
        L.append("\n## 2. Generated code\n")
        L.append("`canonicalize(state, control)` and `reconstruct(state, delta_bar)` from `generated/<spec>_<backend>.py` "
                 "(*generated*), against (a) the hand-written vectorized code in `benchmarks/reference.py` (two "
                 "variants each, column ops and einsum; the faster one at each size is (a), named in brackets), (b) "
                 "`sympy.lambdify(..., modules=backend, cse=True)` on cartan's own frame expressions "
                 "(`frame.rho`, `frame.reconstruct`), arguments passed as column views (`moveaxis`/`unbind`) and the "
                 "returned list stacked with `stack(broadcast_arrays(...), -1)`, and (c) the copy floor: "
                 "`dst.copy_(src)` (numpy `copyto`) into a preallocated buffer, with as many elements as the "
                 "function's inputs plus outputs (canonicalize: state + reduced, the control passes through untouched "
                 "in every route; reconstruct: state + delta_bar + delta). Inputs are C-contiguous (batch, n); all "
                 "routes were checked to agree with the generated code before timing. torch runs under `no_grad`.\n")
        L.append("### canonicalize\n")
        L.append(md_table(CODE_HEADER, code_rows(code, "canonicalize")))
        L.append("\n### reconstruct\n")
        L.append(md_table(CODE_HEADER, code_rows(code, "reconstruct")))
        L.append(f"\n### Peak memory at batch {big:,}\n")
        L.append("numpy: `tracemalloc` peak during one call minus before (numpy reports its buffers to tracemalloc). "
                 "torch: peak of live bytes in torch's CPU allocator during one call, summed from the profiler's "
                 "`[memory]` events (`torch.profiler.profile(profile_memory=True)`): tensor bytes only, not RSS. In "
                 "brackets: the peak as a multiple of the returned tensor's size (1.0x = nothing but the output).\n")
        L.append(md_table(MEM_HEADER, mem_rows(code)))
    if train:
        L.append("\n## 3. Training step\n")
        L.append(f"One parameter update (forward, MSE loss, backward, Adam lr 3e-4, weight decay 1e-4), batch 256, "
                 f"float32, the paper's sizes (width 128 parking, 64 reacher; 1-3 hidden layers, SiLU). Models: "
                 f"{train['source']}. Steps: *end-to-end* = loss on `model(x, u)` (baseline: MLP on cat(x, u) -> "
                 f"delta; symmetric: canonicalize -> normalize -> MLP -> reconstruct, autograd through "
                 f"reconstruct), *loss()* = the models' own `loss(x, u, x_next)` (canonicalize and reduce_delta "
                 f"of the target computed each step without grad, loss in normalized reduced space), "
                 f"*precomputed* = what `cartan.harness.train.train` does (network inputs/targets prepared once "
                 f"for the whole data set; the step is the bare MLP, 8 vs 28 inputs for parking, 8 vs 13 "
                 f"reacher).\n")
        L.append(md_table(TRAIN_HEADER, train["rows"]))
    path.write_text("\n".join(L) + "\n")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fast smoke run (small batches, few repeats, car only derive)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "benchmarks.md"), help="Markdown output (default docs/benchmarks.md)")
    ap.add_argument("--only", default="derive,code,train", help="comma-separated sections to run")
    ap.add_argument("--naive-timeout", type=float, default=None)
    ap.add_argument("--naive-all", action="store_true", help="run the naive route on every spec (slow)")
    a = ap.parse_args(argv)
    only = set(a.only.split(","))
    if a.quick:
        a.batches = [1, 256, 4096]
        a.repeats, a.repeats_large, a.train_repeats, a.derive_repeats = 3, 3, 3, 1
        a.naive_timeout = a.naive_timeout or 30
        a.naive_specs = ["car"]
        a.derive_specs = ["car", "parking", "reacher", "two_points"]
        a.train_pool = 2048
    else:
        a.batches = [1, 256, 4096, 1 << 20]
        a.repeats, a.repeats_large, a.train_repeats, a.derive_repeats = 9, 3, 7, 1
        a.naive_timeout = a.naive_timeout or 60
        a.naive_specs = ALL_SPECS if a.naive_all else NAIVE_DEFAULT
        a.derive_specs = ALL_SPECS
        a.train_pool = 8192
    info = machine_info(argv)
    log(f"machine: {info['cores']} cores, {info['cpu']}, torch {info['torch']}, numpy {info['numpy']}, "
        f"load {info['loadavg_start']}")
    derive = section_derive(a) if "derive" in only else None
    code = section_codegen(a) if "code" in only else None
    train = section_training(a) if "train" in only else None
    info["loadavg_end"] = _loadavg()
    tgts = targets(derive, code, train, a)
    elapsed = time.perf_counter() - T_START
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_doc(out, info, derive, code, train, tgts, a, elapsed)
    # console summary
    print()
    print(md_table(["target", "status", "numbers"], tgts))
    if derive:
        print("\n" + md_table(DERIVE_HEADER, derive["rows"]))
    if code:
        print("\ncanonicalize\n" + md_table(CODE_HEADER, code_rows(code, "canonicalize")))
        print("\nreconstruct\n" + md_table(CODE_HEADER, code_rows(code, "reconstruct")))
        print("\n" + md_table(MEM_HEADER, mem_rows(code)))
    if train:
        print("\n" + md_table(TRAIN_HEADER, train["rows"]))
    print(f"\nwrote {out}; total wall time {elapsed:.0f} s")


if __name__ == "__main__":
    main()
