"""The grouping of output columns into strided statements ("runs") computes what one statement
per column computes.

codegen prints a kernel's output columns whose expressions are one pattern as one strided
statement (torch; numpy prints one statement per column). Grouping two columns that are not
alike changes numbers silently: issue 21 found a torch ``reconstruct`` that applied an angle's
wrap, atan2(sin, cos), to the rates after two angle states (a rate delta of 5.0 came back as
-1.28). These tests compare the grouped emission with the ungrouped one (every column alone)
and with sympy evaluating each column on its own, on randomized layouts of angle, real,
rotated-vector, unit-vector and quaternion components, with deltas far beyond +-pi.
"""

from __future__ import annotations

import functools
import importlib.util
import math

import numpy as np
import pytest
import sympy as sp
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import cartan
from cartan import codegen

from conftest import GEN_DIR

# derandomized, as in test_properties.py: the same layouts on every run
PROP = settings(max_examples=30, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
TOL = 1e-12
WIDTHS = {"angle": 1, "real": 1, "vector": 2, "unit": 2, "quaternion": 4}
ROWS = 7


def _product(a, b):
    (aw, ax, ay, az), (bw, bx, by, bz) = a, b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _wrap(e):
    return sp.atan2(sp.sin(e), sp.cos(e))


def layout_functions(layout):
    """Three kernels over a state of ``layout`` (component kinds), shaped like a frame's:

    - ``delta``(state, delta): reconstruct-like; an angle's delta wrapped, a real's passed
      through, a vector's rotated by the anchor's (cos, sin), a unit vector's moved point
      rotated and normalised, a quaternion's moved point multiplied by the state's quaternion
      and normalised;
    - ``act``(group, state): phi-like; angles turned by k alpha and read back with atan2, reals
      translated, vectors and unit vectors rotated by alpha, quaternions multiplied by the group's;
    - ``reduce``(state): rho-like, every component but the anchor (the first angle or unit
      vector, whose (cos, sin) the other two use) brought to the anchor's frame.

    Returns (inputs per function, expressions per function, angle columns)."""
    n = sum(WIDTHS[k] for k in layout)
    x = sp.symbols(f"x0:{n}", real=True)
    d = sp.symbols(f"d0:{n}", real=True)
    g = sp.symbols("alpha t q_w q_x q_y q_z", real=True)
    alpha, t, q = g[0], g[1], g[2:]
    col, starts = 0, []
    for kind in layout:
        starts.append(col)
        col += WIDTHS[kind]
    anchor = next(s for k, s in zip(layout, starts) if k in ("angle", "unit"))
    if layout[starts.index(anchor)] == "angle":
        c, s = sp.cos(x[anchor]), sp.sin(x[anchor])
    else:
        c, s = x[anchor], x[anchor + 1]
    quat = next((s_ for k, s_ in zip(layout, starts) if k == "quaternion"), None)
    delta, act, reduce = [], [], []
    angles = []
    for i, (kind, j) in enumerate(zip(layout, starts)):
        turns = 1 + (i // 3) % 2  # angles turned by alpha or 2 alpha: different patterns too
        if kind == "angle":
            angles.append(j)
            delta.append(_wrap(d[j]))
            act.append(sp.atan2(sp.sin(x[j] + turns * alpha), sp.cos(x[j] + turns * alpha)))
            if j != anchor:  # rho leaves out the normalized components
                reduce.append(sp.atan2(c * sp.sin(x[j]) - s * sp.cos(x[j]), c * sp.cos(x[j]) + s * sp.sin(x[j])))
        elif kind == "real":
            delta.append(d[j])
            act.append(x[j] + t)
            reduce.append(x[j])
        elif kind == "vector":
            delta += [c * d[j] - s * d[j + 1], s * d[j] + c * d[j + 1]]
            act += [sp.cos(alpha) * x[j] - sp.sin(alpha) * x[j + 1], sp.sin(alpha) * x[j] + sp.cos(alpha) * x[j + 1]]
            reduce += [c * x[j] + s * x[j + 1], -s * x[j] + c * x[j + 1]]
        elif kind == "unit":
            y, z = x[j] + d[j], x[j + 1] + d[j + 1]
            norm = sp.sqrt(y**2 + z**2)
            delta += [(c * y - s * z) / norm - x[j], (s * y + c * z) / norm - x[j + 1]]
            act += [sp.cos(alpha) * x[j] - sp.sin(alpha) * x[j + 1], sp.sin(alpha) * x[j] + sp.cos(alpha) * x[j + 1]]
            if j != anchor:
                reduce += [c * x[j] + s * x[j + 1], -s * x[j] + c * x[j + 1]]
        else:
            p = x[j:j + 4]
            moved = [a + b for a, b in zip(p, d[j:j + 4])]
            own = x[quat:quat + 4]
            prod = _product(own, moved)
            norm = sp.sqrt(sum(e**2 for e in prod))
            delta += [e / norm - a for e, a in zip(prod, p)]
            act += list(_product(q, p))
            conj = (own[0], -own[1], -own[2], -own[3])
            reduce += list(_product(conj, p))
    inputs = {"delta": [("state", x, "S"), ("delta", d, "S")],
              "act": [("group", g, "P"), ("state", x, "S")],
              "reduce": [("state", x, "S")]}
    return inputs, {"delta": delta, "act": act, "reduce": reduce}, angles


@functools.cache
def _helpers(backend):
    """The generated modules' own helpers (``_split`` and friends) and imports."""
    path = GEN_DIR / f"car_{backend}.py"
    spec = importlib.util.spec_from_file_location(f"_runs_helpers_{backend}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return {"numpy": np, "torch": torch, "math": math, "_split": module._split}


def kernel(backend, name, inputs, exprs, grouped, monkeypatch):
    """codegen's kernel for ``exprs``, grouped into runs or one statement per column, laid out
    as the templates lay it out, as a Python function (args..., out)."""
    monkeypatch.setattr(codegen, "COLUMN_BACKENDS", () if grouped else codegen.BACKENDS)
    fn = codegen._function(backend, name, inputs, [("out", exprs)], "", "")
    lines = [f"def _{name}({fn.kernel_args}):"]
    lines += [f"    {line}" for line in fn.unpack]
    lines += [f"    {local} = {expr}" for local, expr in fn.lines]
    lines += [f"    {target} = {expr}" for target, expr in fn.assigns]
    namespace = dict(_helpers(backend))
    exec(compile("\n".join(lines), f"<{backend} {name}>", "exec"), namespace)
    return namespace[f"_{name}"], "\n".join(lines)


def _values(layout, rng):
    """Random states (angles anywhere on the circle, unit vectors and quaternions of norm 1),
    deltas up to 3 pi in size, group elements (a unit quaternion part)."""
    cols = []
    for kind in layout:
        if kind == "angle":
            cols.append(rng.uniform(-np.pi, np.pi, (ROWS, 1)))
        elif kind == "real":
            cols.append(rng.normal(0, 3, (ROWS, 1)))
        elif kind == "vector":
            cols.append(rng.normal(0, 3, (ROWS, 2)))
        else:
            v = rng.normal(size=(ROWS, WIDTHS[kind]))
            cols.append(v / np.linalg.norm(v, axis=1, keepdims=True))
    state = np.concatenate(cols, axis=1)
    delta = rng.uniform(-3 * np.pi, 3 * np.pi, state.shape)
    for kind, sl in zip(layout, np.split(np.arange(state.shape[1]), np.cumsum([WIDTHS[k] for k in layout])[:-1])):
        if kind in ("unit", "quaternion"):  # a move that keeps the point away from the origin
            delta[:, sl] *= 0.03
    group = np.concatenate([rng.uniform(-np.pi, np.pi, (ROWS, 1)), rng.normal(0, 3, (ROWS, 1)),
                            (q := rng.normal(size=(ROWS, 4))) / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)
    return {"state": state, "delta": delta, "group": group}


def _truth(inputs, exprs, values):
    """sympy's own value of each column, one expression at a time."""
    syms = [s for _, ss, _ in inputs for s in ss]
    args = [c for arg, _, _ in inputs for c in values[arg].T]
    values = sp.lambdify(syms, list(exprs), "numpy", cse=False)(*args)  # each entry on its own
    return np.stack([np.broadcast_to(v, (ROWS,)) for v in values], axis=1)


def check_layout(layout, seed, monkeypatch):
    inputs, functions, angles = layout_functions(layout)
    values = _values(layout, np.random.default_rng(seed))
    for name, exprs in functions.items():
        if not exprs:
            continue
        truth = _truth(inputs[name], exprs, values)
        # torch as shipped (grouped), torch and numpy (as shipped) with one statement per column
        for backend, grouped in (("torch", True), ("torch", False), ("numpy", False)):
            fn, text = kernel(backend, name, inputs[name], exprs, grouped, monkeypatch)
            args = [values[arg] for arg, _, _ in inputs[name]]
            if backend == "torch":
                out = torch.empty(ROWS, len(exprs), dtype=torch.float64)
                fn(*(torch.from_numpy(a) for a in args), out)
                got = out.numpy()
            else:
                got = np.empty((ROWS, len(exprs)))
                fn(*args, got)
            err = np.abs(got - truth)
            bad = np.argwhere(err > TOL * (1 + np.abs(truth)))
            assert not len(bad), (f"layout {layout}, {name}, {backend}, {'grouped' if grouped else 'one column each'}: "
                                  f"column {bad[0][1]} gives {got[tuple(bad[0])]!r}, expected "
                                  f"{truth[tuple(bad[0])]!r}\n{text}")
    return angles


def _layout(drawn):
    """(block kinds, repeats) -> a layout with at least one anchor (an angle or a unit vector)."""
    blocks, repeats = drawn
    kinds = [k for kind in blocks for k in [kind] * repeats]
    return kinds if any(k in ("angle", "unit") for k in kinds) else ["angle"] + kinds


# Blocks of one kind repeated, all blocks of one layout equally long: neighbouring runs of one
# shape are what merging looks at. Angles and reals (one column each) twice as often as the rest.
KINDS = ("angle", "angle", "real", "real", "vector", "unit", "quaternion")
LAYOUTS = st.tuples(st.lists(st.sampled_from(KINDS), min_size=1, max_size=4), st.integers(1, 3)).map(
    _layout).filter(lambda kinds: len(kinds) <= 8)


@PROP
@given(layout=LAYOUTS, seed=st.integers(0, 2**32 - 1))
@example(layout=["angle", "angle", "real", "real"], seed=0)  # issue 21's spec: angles a, b, rates w1, w2
@example(layout=["angle", "angle", "quaternion", "real", "unit", "unit"], seed=1)
def test_grouped_columns_compute_what_each_column_alone_computes(layout, seed):
    """torch (grouped) = torch one statement per column = numpy (one per column) = sympy, to
    1e-12, for every column of three frame-shaped kernels over a random layout."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        check_layout(layout, seed, monkeypatch)


def test_runs_of_different_patterns_are_never_merged():
    """_merged compares the patterns of the runs' entries: two runs of two columns each, an
    angle's wrapped delta and a rate's plain delta, have one shape and progressing sources, and
    stay two statements."""
    a, b, w1, w2 = sp.symbols("a b w1 w2", real=True)
    exprs = [_wrap(a), _wrap(b), w1, w2]
    views = codegen._Views([("delta", (a, b, w1, w2), "S")])
    runs = [(start, step, count, n) for start, step, count, n, _ in views.vectorized(exprs)]
    assert runs == [(0, 1, 2, 1), (2, 1, 2, 1)]
    # and runs of one pattern still merge: two rotated pairs of one shape (the parking case)
    c, s = sp.symbols("c s", real=True)
    d = sp.symbols("d0:4", real=True)
    exprs = [c * d[0] - s * d[1], c * d[2] - s * d[3]]
    views = codegen._Views([("state", (c, s), "S"), ("delta", d, "D")])
    assert [(st_, step, count, n) for st_, step, count, n, _ in views.vectorized(exprs)] == [(0, 1, 2, 1)]


SPEC = """\
name: two_angles
description: Two angles a, b and their rates w1, w2; SO(2) turns both angles (issue 21).
state: [{name: a, kind: angle}, {name: b, kind: angle}, w1, w2]
group:
  params:
    - {name: alpha, kind: angle}
action:
  state: {a: a + alpha, b: b + alpha, w1: w1, w2: w2}
cross_section:
  normalize: {a: 0}
"""


def _load(path, backend):
    spec = importlib.util.spec_from_file_location(f"{path.stem}_{id(path)}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_rates_after_angle_states_are_not_wrapped(tmp_path, monkeypatch):
    """The issue's spec, derived and generated: the rates' deltas 5.0 and -7.0 come back as they
    are from reconstruct and reduce_delta (torch gave -1.28 and -0.72), the angles' deltas
    wrapped to (-pi, pi]; numpy = torch = torch printed one column per statement."""
    (tmp_path / "two_angles.yaml").write_text(SPEC)
    monkeypatch.chdir(tmp_path)
    d = cartan.derive("two_angles.yaml")
    modules = {}
    for label, columns in (("grouped", ()), ("columns", codegen.BACKENDS)):
        monkeypatch.setattr(codegen, "COLUMN_BACKENDS", columns)
        folder = tmp_path / label
        folder.mkdir()
        for file, text in d.sources().items():
            (folder / file).write_text(text)
            modules[label, file.split("_")[-1][:-3]] = _load(folder / file, None)
    x = np.array([[3.0, -3.0, 0.5, -0.25], [0.1, 2.9, 1.0, 2.0]])
    delta = np.array([[4.0, -4.5, 5.0, -7.0], [-7.0, 9.0, -7.0, 5.0]])
    wrap = lambda v: np.arctan2(np.sin(v), np.cos(v))
    for (label, backend), m in modules.items():
        conv = torch.from_numpy if backend == "torch" else np.asarray
        for name in ("reconstruct", "reduce_delta"):
            got = np.asarray(getattr(m, name)(conv(x), conv(delta)))
            np.testing.assert_allclose(got[:, 2:], delta[:, 2:], rtol=0, atol=1e-15, err_msg=f"{label} {backend} {name}")
            np.testing.assert_allclose(got[:, :2], wrap(delta[:, :2]), rtol=0, atol=1e-12, err_msg=f"{label} {backend} {name}")
