"""Shared helpers for cartan's property and paper-regression tests.

Everything here is written independently of cartan's implementation: the generated modules are
imported by file path (through cartan.load_frame, the loader users get), and what a spec *means* (names, cross-section constants, the action, the
constraints) is read straight from the YAML with pyyaml and sympy, following docs/spec.md.
"""

from __future__ import annotations

import os

# One OpenMP/BLAS thread per process (torch's intra-op pool, numpy's OpenBLAS), set before
# either library is first imported (this file loads before any test module). The suite's arrays
# and networks are small: on a busy 2-core machine the extra threads only contend (a 400-update
# fit of a 64-wide MLP took 50 s with the default two threads and 4 s with one). Subprocesses,
# pool workers and Ray workers inherit the setting. A value set by the caller is kept. No number
# a test compares depends on it: the experiment sets one thread per run itself
# (cartan.harness.experiment), and every other comparison is made within the same process.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import sympy
import yaml

ROOT = Path(__file__).resolve().parents[1]
SPEC_DIR = ROOT / "specs"
GEN_DIR = ROOT / "generated"
BACKENDS = ("numpy", "torch")

# Sentinel used when specs/ holds no spec at all: parametrizing over an empty list would make
# pytest skip silently, and a missing spec set must fail instead.
NO_SPECS = "<no specs/*.yaml found>"


def spec_stems() -> list[str]:
    """Every spec in specs/, globbed at collection time (a new spec is tested automatically)."""
    stems = sorted(p.stem for p in SPEC_DIR.glob("*.yaml"))
    return stems or [NO_SPECS]


def spec_path(stem: str) -> Path:
    if stem == NO_SPECS:
        pytest.fail("specs/ contains no *.yaml spec")
    path = SPEC_DIR / f"{stem}.yaml"
    if not path.exists():
        pytest.fail(f"spec {path} does not exist (yet)")
    return path


# --------------------------------------------------------------------------------------------
# generated modules
# --------------------------------------------------------------------------------------------
_MODULES: dict[tuple[str, str], object] = {}


def load_generated(stem: str, backend: str):
    """Import generated/<stem>_<backend>.py by file path; FAIL (never skip) if it is missing."""
    key = (stem, backend)
    if key in _MODULES:
        return _MODULES[key]
    if stem == NO_SPECS:
        pytest.fail("specs/ contains no *.yaml spec")
    path = GEN_DIR / f"{stem}_{backend}.py"
    if not path.exists():
        pytest.fail(f"generated module {path.relative_to(ROOT)} is missing "
                    f"(run the generator for specs/{stem}.yaml)")
    import cartan

    module = cartan.load_frame(path, backend)  # also checks the cartan.Frame contract
    _MODULES[key] = module
    return module


_DERIVED: dict[str, object] = {}


def derive(stem: str):
    """cartan.derive(specs/<stem>.yaml), cached per session (sympy solving is not free).

    Derived from the repository root, whatever the calling test's working folder: the spec is
    then named ``specs/<stem>.yaml`` (relative to the root) in headers and messages, exactly as
    ``cartan derive specs/<stem>.yaml`` run there names it, so the golden test
    (tests/test_golden.py) can compare these derivations' modules with generated/. Callers must
    not modify the derivation they get (it is shared)."""
    if stem not in _DERIVED:
        import cartan

        path = spec_path(stem)
        cwd = os.getcwd()
        os.chdir(ROOT)
        try:
            _DERIVED[stem] = cartan.derive(path.relative_to(ROOT))
        finally:
            os.chdir(cwd)
    return _DERIVED[stem]


# --------------------------------------------------------------------------------------------
# backend wrapper: call a generated function with numpy inputs, get numpy outputs back
# --------------------------------------------------------------------------------------------
class Backend:
    def __init__(self, stem: str, name: str, dtype: str = "float64"):
        self.stem = stem
        self.name = name
        self.mod = load_generated(stem, name)
        self.dtype = dtype

    def to(self, a):
        a = np.array(a, dtype=np.float64)  # a writable copy
        if self.name == "numpy":
            return a.astype(self.dtype)
        import torch

        return torch.as_tensor(a, dtype=getattr(torch, self.dtype))

    @staticmethod
    def back(out):
        if isinstance(out, tuple):
            return tuple(Backend.back(o) for o in out)
        if hasattr(out, "detach"):
            return out.detach().cpu().numpy().astype(np.float64)
        return np.asarray(out, dtype=np.float64)

    def __call__(self, fname: str, *args):
        fn = getattr(self.mod, fname)
        return self.back(fn(*(self.to(a) for a in args)))


# --------------------------------------------------------------------------------------------
# comparisons
# --------------------------------------------------------------------------------------------
def wrap_angle(d):
    return (np.asarray(d) + np.pi) % (2 * np.pi) - np.pi


def assert_close(actual, expected, *, scale=1.0, tol=1e-9, angle_mask=None, what=""):
    """|actual - expected| <= tol * (scale + |expected|), entries under angle_mask mod 2 pi."""
    a = np.asarray(actual, dtype=np.float64)
    e = np.asarray(expected, dtype=np.float64)
    assert a.shape == e.shape, f"{what}: shape {a.shape} != expected {e.shape}"
    assert np.all(np.isfinite(a)), f"{what}: non-finite entries in {a}"
    d = a - e
    if angle_mask is not None and a.size:
        mask = np.asarray(angle_mask, dtype=bool)
        if mask.any():
            d = d.copy()
            d[..., mask] = wrap_angle(d[..., mask])
    bound = tol * (scale + np.abs(e))
    bad = np.abs(d) > bound
    if bad.any():
        idx = np.unravel_index(np.argmax(np.abs(d) - bound), d.shape)
        raise AssertionError(
            f"{what}: {int(bad.sum())} of {d.size} entries differ; worst at {idx}: "
            f"got {a[idx]!r}, expected {e[idx]!r} (tol {bound[idx]:.3g})")


def scale_of(*arrays) -> float:
    return 1.0 + max((float(np.max(np.abs(a))) if np.size(a) else 0.0) for a in arrays)


# --------------------------------------------------------------------------------------------
# independent reading of a spec (docs/spec.md), composite specs flattened by hand
# --------------------------------------------------------------------------------------------
_FUNCS = {
    "sin": sympy.sin, "cos": sympy.cos, "tan": sympy.tan, "exp": sympy.exp, "log": sympy.log,
    "sqrt": sympy.sqrt, "cosh": sympy.cosh, "sinh": sympy.sinh, "atan2": sympy.atan2, "Abs": sympy.Abs, "pi": sympy.pi, "E": sympy.E,
}


def parse_expr(text, names) -> sympy.Expr:
    """Parse a spec expression (a trusted test fixture) with sympy, names bound to Symbols."""
    if isinstance(text, (int, float)):
        return sympy.nsimplify(text) if isinstance(text, int) else sympy.Float(text)
    local = dict(_FUNCS)
    local.update({n: sympy.Symbol(n) for n in names})
    return sympy.sympify(str(text), locals=local)


def parse_equation(text, names) -> sympy.Expr:
    """'lhs = rhs' or 'expr' (meaning expr = 0) -> lhs - rhs."""
    text = str(text)
    if "=" in text and not any(op in text for op in ("==", "<=", ">=")):
        lhs, rhs = text.split("=", 1)
        return parse_expr(lhs, names) - parse_expr(rhs, names)
    return parse_expr(text, names)


@dataclass
class SpecInfo:
    """What a spec declares, flattened: all names in the joint (block-prefixed) namespace."""

    state: list[str]
    control: list[str]
    params: list[tuple[str, str]]  # (name, kind)
    action_state: dict[str, sympy.Expr]  # state name -> image, in state/param symbols
    action_control: dict[str, sympy.Expr]
    normalize: dict[str, float]  # state name -> constant of the cross-section
    where: list[sympy.Expr] = field(default_factory=list)  # relations on the moved state
    constraints: list[sympy.Expr] = field(default_factory=list)  # expressions equal to 0
    law: dict[str, sympy.Expr] | None = None  # only for a flat spec that writes group.law
    angles: list[str] = field(default_factory=list)  # states declared {name: ..., kind: angle}

    @property
    def param_names(self):
        return [p for p, _ in self.params]

    @property
    def param_kinds(self):
        return [k for _, k in self.params]

    @property
    def reduced(self):
        return [s for s in self.state if s not in self.normalize]

    @property
    def identity(self):
        # positive: 1; a quaternion q: (1, 0, 0, 0) for its components (q_w, q_x, q_y, q_z)
        return np.array([1.0 if k == "positive" or (k == "quaternion" and n.endswith("_w")) else 0.0
                         for n, k in self.params])

    @property
    def angle_mask(self):
        return np.array([k == "angle" for k in self.param_kinds], dtype=bool)

    @property
    def state_angle_mask(self):
        """States compared modulo 2 pi (angle states)."""
        return np.array([s in self.angles for s in self.state], dtype=bool)

    @property
    def reduced_angle_mask(self):
        return np.array([s in self.angles for s in self.reduced], dtype=bool)


def _rename(expr, mapping):
    return expr.xreplace({sympy.Symbol(a): sympy.Symbol(b) for a, b in mapping.items()})


_INFO: dict[Path, SpecInfo] = {}


def read_spec(path: Path) -> SpecInfo:
    path = Path(path).resolve()
    if path in _INFO:
        return _INFO[path]
    data = yaml.safe_load(path.read_text())
    if "blocks" in data:
        info = _read_composite(path, data)
    else:
        info = _read_flat(data)
    _INFO[path] = info
    return info


def _quaternion(name):
    """The components a {name, kind: quaternion} entry stands for (docs/spec.md)."""
    return [f"{name}_{part}" for part in "wxyz"]


def _read_flat(data) -> SpecInfo:
    state, units = [], []
    for s in data["state"]:
        if isinstance(s, dict) and s.get("kind") == "quaternion":  # p_w, p_x, p_y, p_z with |p| = 1
            units.append(_quaternion(s["name"]))
            state += units[-1]
        else:  # a name, or {name: theta, kind: angle | real}
            state.append(str(s["name"]) if isinstance(s, dict) else str(s))
    angles = [str(s["name"]) for s in data["state"] if isinstance(s, dict) and s.get("kind") == "angle"]
    control = [str(c) for c in (data.get("control") or [])]
    params = []
    for p in data["group"]["params"]:
        names = _quaternion(p["name"]) if p["kind"] == "quaternion" else [str(p["name"])]
        params += [(n, str(p["kind"])) for n in names]
    pnames = [p for p, _ in params]
    names = state + control + pnames
    act = data["action"]
    action_state = {str(k): parse_expr(v, names) for k, v in (act.get("state") or {}).items()}
    if act.get("control"):
        action_control = {str(k): parse_expr(v, names) for k, v in act["control"].items()}
    else:
        action_control = {c: sympy.Symbol(c) for c in control}
    for entry in act.get("rotate") or []:  # action.rotate, written out here independently of cartan
        w, x, y, z = (sympy.Symbol(n) for n in _quaternion(entry["by"]))
        if "vector" in entry:
            r = sympy.Matrix([[1 - 2 * (y**2 + z**2), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                              [2 * (x * y + w * z), 1 - 2 * (x**2 + z**2), 2 * (y * z - w * x)],
                              [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x**2 + y**2)]])
            v = [str(n) for n in entry["vector"]]
            target = action_state if v[0] in state else action_control
            target.update(zip(v, r * sympy.Matrix([sympy.Symbol(n) for n in v])))
        else:
            pw, px, py, pz = (sympy.Symbol(n) for n in _quaternion(entry["quaternion"]))
            action_state.update(zip(_quaternion(entry["quaternion"]),
                                    (w * pw - x * px - y * py - z * pz, w * px + x * pw + y * pz - z * py,
                                     w * py - x * pz + y * pw + z * px, w * pz + x * py - y * px + z * pw)))
    cs = data["cross_section"]
    normalize = {str(k): float(parse_expr(v, []).evalf()) for k, v in cs["normalize"].items()}
    where = [parse_expr(w, state) for w in (cs.get("where") or [])]
    constraints = [parse_equation(c, state) for c in (data.get("constraints") or [])]
    constraints += [parse_equation(" + ".join(f"{n}**2" for n in names) + " = 1", state) for names in units]
    law = None
    if data["group"].get("law"):
        lnames = [f"{p}_{i}" for p in pnames for i in (1, 2)]
        law = {str(k): parse_expr(v, lnames) for k, v in data["group"]["law"].items()}
    quaternions = [p["name"] for p in data["group"]["params"] if p["kind"] == "quaternion"]
    if quaternions and (law is not None or len(quaternions) == len(data["group"]["params"])):
        law = dict(law or {})
        for q in quaternions:  # the Hamilton product, written out independently of cartan
            (aw, ax, ay, az), (bw, bx, by, bz) = ([sympy.Symbol(f"{n}_{i}") for n in _quaternion(q)] for i in (1, 2))
            law.update(zip(_quaternion(q), (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                                            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)))
    return SpecInfo(state, control, params, action_state, action_control, normalize, where,
                    constraints, law, angles)


def _read_composite(path: Path, data) -> SpecInfo:
    blocks = data["blocks"]
    subs = {b["name"]: read_spec(path.parent / b["spec"]) for b in blocks}
    out = SpecInfo([], [], [], {}, {}, {}, [], [], None)
    for b in blocks:
        name, sub = b["name"], subs[b["name"]]
        pre = f"{name}_"
        ren = {n: pre + n for n in sub.state + sub.control}
        leader = b.get("group")
        if leader is None:
            ren.update({p: pre + p for p in sub.param_names})
            out.params += [(pre + p, k) for p, k in sub.params]
            out.normalize.update({pre + k: v for k, v in sub.normalize.items()})
            out.where += [_rename(w, ren) for w in sub.where]
        else:
            # moved by the leader's group: same kinds and law, parameters matched in order;
            # no cross-section of its own, all its components are reduced coordinates
            lead = subs[leader]
            assert [k for _, k in lead.params] == sub.param_kinds, "leader kinds differ"
            ren.update({p: f"{leader}_{lp}" for p, lp in zip(sub.param_names, lead.param_names)})
        out.state += [pre + s for s in sub.state]
        out.control += [pre + c for c in sub.control]
        out.action_state.update({pre + k: _rename(v, ren) for k, v in sub.action_state.items()})
        out.action_control.update(
            {pre + k: _rename(v, ren) for k, v in sub.action_control.items()})
        out.constraints += [_rename(c, ren) for c in sub.constraints]
    return out


def spec_info(stem: str) -> SpecInfo:
    return read_spec(spec_path(stem))


def lambdify_columns(symbols, exprs):
    """Vectorized numpy evaluation: f(*columns) -> (..., len(exprs)) with constants broadcast."""
    f = sympy.lambdify(symbols, list(exprs), modules="numpy")

    def call(*cols):
        shape = np.broadcast(*cols).shape if cols else ()
        outs = f(*cols)
        return np.stack([np.broadcast_to(np.asarray(o, dtype=np.float64), shape) for o in outs],
                        axis=-1) if outs else np.zeros(shape + (0,))

    return call


_LAMBDAS: dict = {}


def eval_action(info: SpecInfo, group, state, control=None):
    """phi_g(x) (and psi_g(u) when control is given) evaluated from the YAML by sympy."""
    group = np.asarray(group, dtype=np.float64)
    state = np.asarray(state, dtype=np.float64)
    key = (id(info), "action")
    if key not in _LAMBDAS:
        syms = [sympy.Symbol(n) for n in info.param_names + info.state + info.control]
        _LAMBDAS[key] = (
            lambdify_columns(syms, [info.action_state[s] for s in info.state]),
            lambdify_columns(syms, [info.action_control[c] for c in info.control]))
    fx, fu = _LAMBDAS[key]
    cols = [group[..., i] for i in range(group.shape[-1])]
    cols += [state[..., i] for i in range(state.shape[-1])]
    if control is None:
        control = np.zeros(state.shape[:-1] + (len(info.control),))
    control = np.asarray(control, dtype=np.float64)
    cols += [control[..., i] for i in range(control.shape[-1])]
    return fx(*cols), fu(*cols)


def eval_on_state(info: SpecInfo, exprs, state):
    key = (id(info), tuple(exprs))
    if key not in _LAMBDAS:
        _LAMBDAS[key] = lambdify_columns([sympy.Symbol(n) for n in info.state], exprs)
    state = np.asarray(state, dtype=np.float64)
    return _LAMBDAS[key](*[state[..., i] for i in range(state.shape[-1])])


# --------------------------------------------------------------------------------------------
# random inputs (from cartan's samplers, which the property tests also check)
# --------------------------------------------------------------------------------------------
POOL = 1024
_POOLS: dict[str, np.ndarray] = {}


def state_pool(stem: str) -> np.ndarray:
    """POOL states from cartan's sampler, drawn once per spec (the sampler is not cheap)."""
    if stem not in _POOLS:
        x = np.asarray(derive(stem).sample_states(np.random.default_rng(20240), POOL),
                       dtype=np.float64)
        _POOLS[stem] = x
    return _POOLS[stem]


def samples(stem: str, rng: np.random.Generator, n: int):
    """n states (a random subset of the pool), n group elements and n controls."""
    d = derive(stem)
    pool = state_pool(stem)
    x = pool[rng.choice(len(pool), size=n, replace=n > len(pool))]
    g = np.asarray(d.sample_group(rng, n), dtype=np.float64)
    u = np.asarray(d.sample_controls(rng, n), dtype=np.float64)
    return x, g, u


# --------------------------------------------------------------------------------------------
# end-to-end runs shared by several test files (each is minutes of CPU; run once per session)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def quick_reacher(tmp_path_factory):
    """``cartan experiment reacher --quick`` through the command line, local, one worker: every
    arm, both data sources, collected into its own data folder. Returns (exit status, results
    folder, folder holding results/ and data/). Shared by tests/test_experiment.py (what it
    writes) and tests/test_executor.py (Ray gives the same): tests only read it (their own
    runs go to their own tmp_path, reusing data/)."""
    import cli

    tmp = tmp_path_factory.mktemp("experiment")
    out = tmp / "results"
    code = cli.main(["experiment", "reacher", "--quick", "--out", str(out),
                     "--data-dir", str(tmp / "data"), "-q"])
    return code, out, tmp


def result_rows(path, key=lambda r: True) -> list[dict]:
    """The rows of an experiment's CSV table for which ``key`` holds, wall-clock times aside."""
    import csv

    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in ("wall_s", "train_s")}
                for r in csv.DictReader(fh) if key(r)]


def pytest_report_header(config):
    return f"cartan specs under test: {', '.join(spec_stems())}"


# When the suite runs in parallel (pyproject.toml runs it under pytest-xdist, ``-n auto --dist
# loadgroup``) every worker makes its own session fixtures. The users of the quick experiment
# (a minute of CPU) go to one worker so that it is made once; every other test goes to
# whichever worker is free (a worker running a Ray test opens its own local instance).
SHARED_RUN_FIXTURES = frozenset({"quick_reacher"})


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        if SHARED_RUN_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group("quick_reacher"))


def default_sigint() -> None:
    """``preexec_fn`` for a child process that a test interrupts with SIGINT. Under pytest-xdist
    the worker running the test ignores SIGINT (the controller handles Ctrl-C), an ignored
    signal stays ignored across exec, and Python then installs no KeyboardInterrupt handler:
    the child would never see the signal. (A command started with SIGINT ignored, as under
    nohup, is right to keep ignoring it.)"""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


# Waiting in tests that start processes or send signals: never a fixed sleep that a loaded
# machine can outlast. A test polls for what it waits for, up to a deadline far beyond what the
# work needs (WAIT_S), so a load of 20 on two cores only makes it slower, never wrong; the
# deadline is reached only when something is broken (a hang, a process that never exits).
WAIT_S = 300.0


def wait_until(predicate, timeout: float = WAIT_S, interval: float = 0.1) -> bool:
    """Poll ``predicate()`` until it is true (returns True) or ``timeout`` seconds have passed
    (returns its last value, False)."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(interval)


# tiny shared utility for tests that want the car heading from an angle
def unit(angle):
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


__all__ = [
    "ROOT", "SPEC_DIR", "GEN_DIR", "BACKENDS", "NO_SPECS", "spec_stems", "spec_path",
    "load_generated", "derive", "Backend", "wrap_angle", "assert_close", "scale_of",
    "SpecInfo", "read_spec", "spec_info", "eval_action", "eval_on_state", "samples",
    "parse_expr", "parse_equation", "lambdify_columns", "unit", "POOL", "state_pool",
    "result_rows", "default_sigint", "WAIT_S", "wait_until",
]
