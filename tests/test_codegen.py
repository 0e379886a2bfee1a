"""Code generation treats every spec as untrusted: names never change a number, text never runs,
inputs are checked, the singular set gives NaN. Each property is checked on modules derived
here from specs written by the test, against the same spec with plain names or tame text."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import itertools
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cartan
from cartan import codegen
from conftest import derive

ROOT = Path(__file__).resolve().parent.parent
_counter = itertools.count()

# An SE(2) spec with a rotated control pair, so canonicalize computes two outputs (out0, out1).
# Placeholders {y} ... are replaced as whole words by the names under test.
TEMPLATE = """\
name: named
description: SE(2) on a point, a velocity, a heading and a force
state: [{y}, {z}, {vy}, {vz}, {hy}, {hz}]
control: [{fx}, {fy}]
constraints:
  - {hy}**2 + {hz}**2 = 1
group:
  name: SE(2)
  params:
    - {{name: {tx}, kind: real}}
    - {{name: {tz}, kind: real}}
    - {{name: {th}, kind: angle}}
action:
  state:
    {y}: cos({th})*{y} - sin({th})*{z} + {tx}
    {z}: sin({th})*{y} + cos({th})*{z} + {tz}
    {vy}: cos({th})*{vy} - sin({th})*{vz}
    {vz}: sin({th})*{vy} + cos({th})*{vz}
    {hy}: cos({th})*{hy} - sin({th})*{hz}
    {hz}: sin({th})*{hy} + cos({th})*{hz}
  control:
    {fx}: cos({th})*{fx} - sin({th})*{fy}
    {fy}: sin({th})*{fx} + cos({th})*{fy}
cross_section:
  normalize: {{{y}: 0, {z}: 0, {hy}: 1, {hz}: 0}}
"""
PLAIN = dict(y="y", z="z", vy="v_y", vz="v_z", hy="h_y", hz="h_z", fx="fx", fy="fy", tx="tx", tz="tz", th="theta")
ODD = {
    "outputs-and-arguments": dict(y="out0", z="out1", vy="out", vz="state", hy="control", hz="numpy",
                                  fx="torch", fy="delta", tx="group", tz="group1", th="delta_bar"),
    "delta-names": dict(y="y", z="delta_y", vy="delta_delta_y", vz="delta_y_", hy="delta_bar", hz="delta",
                        fx="delta_fx", fy="fx", tx="delta_tx", tz="tz", th="theta"),
    "module-names": dict(y="gamma", z="rho", vy="phi", vz="psi", hy="compose", hz="canonicalize",
                         fx="STATE_NAMES", fy="SPEC", tx="sample_group", tz="BACKEND", th="annotations"),
    "builtins-and-helpers": dict(y="len", z="float", vy="max", vz="blocked", hy="broadcast", hz="outs",
                                 fx="kernel", fy="args", tx="t0", tz="x_", th="Sequence"),
}


def _import(path: Path):
    spec = importlib.util.spec_from_file_location(f"_codegen_test_{next(_counter)}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _derive_modules(text: str, folder: Path, stem: str = "named"):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{stem}.yaml"
    path.write_text(text)
    d = cartan.derive(path)
    cartan.write(d, folder)
    return d, {b: _import(folder / f"{stem}_{b}.py") for b in codegen.BACKENDS}


def _spec(names: dict) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: names[m.group(1)], TEMPLATE.replace("{{", "\0").replace("}}", "\1")) \
        .replace("\0", "{").replace("\1", "}")


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return _derive_modules(_spec(PLAIN), tmp_path_factory.mktemp("plain"))


def _inputs(d, rng, n=7):
    x = d.sample_states(rng, n)
    return {"state": x, "control": rng.normal(size=(n, 2)), "group": d.sample_group(rng, n),
            "group1": d.sample_group(rng, n), "group2": d.sample_group(rng, n),
            "delta": rng.normal(size=(n, 6)), "delta_bar": rng.normal(size=(n, 6))}


ARGS = {"gamma": ("state",), "gamma_inv": ("state",), "rho": ("state",), "phi": ("group", "state"),
        "phi_inv": ("group", "state"), "psi": ("group", "control"), "compose": ("group1", "group2"),
        "inverse": ("group",), "canonicalize": ("state", "control"), "reconstruct": ("state", "delta_bar"),
        "reduce_delta": ("state", "delta")}


def _call(module, backend, name, inputs):
    args = [inputs[a].copy() for a in ARGS[name]]
    given_args = [a.copy() for a in args]
    if backend == "torch":
        args = [torch.from_numpy(a) for a in args]
    out = getattr(module, name)(*args)
    for a, before in zip(args, given_args):  # no function writes into its arguments
        np.testing.assert_array_equal(np.asarray(a), before, err_msg=f"{name} modified its input")
    outs = out if isinstance(out, tuple) else (out,)
    return [np.asarray(o) for o in outs]


@pytest.mark.parametrize("case", sorted(ODD))
def test_odd_names_give_the_numbers_of_plain_names(case, plain, tmp_path):
    d_plain, plain_modules = plain
    d_odd, odd_modules = _derive_modules(_spec(ODD[case]), tmp_path)
    assert d_odd.state_names == tuple(ODD[case][k] for k in ("y", "z", "vy", "vz", "hy", "hz"))
    inputs = _inputs(d_plain, np.random.default_rng(0))
    for backend in codegen.BACKENDS:
        for name in ARGS:
            want = _call(plain_modules[backend], backend, name, inputs)
            got = _call(odd_modules[backend], backend, name, inputs)
            assert len(got) == len(want)
            for g, w in zip(got, want):
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=f"{case} {backend} {name}")


def test_state_named_like_a_delta_keeps_reconstruct_right(tmp_path):
    """Hand-derived: rotating (y, delta_y) to the positive y axis; reconstruct rotates delta_bar back."""
    text = """\
name: rot
description: a point in the plane, rotations about the origin
state: [y, delta_y]
group:
  params:
    - {name: theta, kind: angle}
action:
  state:
    y: cos(theta)*y - sin(theta)*delta_y
    delta_y: sin(theta)*y + cos(theta)*delta_y
cross_section:
  normalize: {delta_y: 0}
  where: [y > 0]
"""
    _, modules = _derive_modules(text, tmp_path, "rot")
    rng = np.random.default_rng(1)
    x, db = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    angle = np.arctan2(x[:, 1], x[:, 0])
    c, s = np.cos(angle), np.sin(angle)
    want = np.stack([c * db[:, 0] - s * db[:, 1], s * db[:, 0] + c * db[:, 1]], -1)
    for backend, m in modules.items():
        conv = torch.from_numpy if backend == "torch" else np.asarray
        np.testing.assert_allclose(np.asarray(m.reconstruct(conv(x), conv(db))), want, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(m.reduce_delta(conv(x), conv(want))), db, rtol=1e-12, atol=1e-12)


def test_namespace_mangles_around_taken_names_without_stealing_plain_ones():
    ns = codegen.Namespace({"state", "out", "numpy"})
    syms = sp.symbols("state state_ out y lambda_", real=True)
    names = ns.claim_all(syms)
    assert [names[s] for s in syms] == ["state__", "state_", "out_", "y", "lambda_"]
    assert len(set(names.values())) == len(syms)
    assert ns.claim("lambda") == "lambda__"  # a keyword is never handed out; lambda_ is taken


@pytest.mark.parametrize("backend", codegen.BACKENDS)
def test_module_level_names_are_the_ones_codegen_reserves(backend):
    for path in sorted((ROOT / "generated").glob(f"*_{backend}.py")):
        tree = ast.parse(path.read_text())
        defined = set()
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                defined.add(node.name)
            elif isinstance(node, ast.Assign):
                defined |= {t.id for t in node.targets}
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                defined |= {(a.asname or a.name).split(".")[0] for a in node.names}
        reserved = set(codegen.module_names(backend))
        kernels = {f"_{f}" for f in ARGS}  # a function that only passes an input through has none
        assert defined <= reserved and reserved - defined <= kernels, path.name


# --------------------------------------------------------------------------- free text

@pytest.fixture(scope="module")
def car_frame():
    return derive("car").frame


def _render_with(frame, backend, **text):
    system = dataclasses.replace(frame.system, **text)
    return codegen.render(dataclasses.replace(frame, system=system), (backend,))[f"car_{backend}.py"]


def _skeleton(source: str):
    """The module's AST without its docstring and text constants: what would run on import."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            node.value = ""
    return ast.dump(tree)


TEXT = st.text(max_size=60)  # arbitrary unicode (hypothesis leaves out surrogates), NUL included
NASTY = ['"""; import os; os.system("echo pwned"); """', "C:\\Users\\new\\N{BULLET}\\", 'end"', "a\nimport os\n",
         "\r\x00\x0b\x0c\x1c\x85\u2028\u2029\u202e\ufeff", "tab\there  two  spaces", "'''", "\\", '"', "#"]
SOURCE = st.text(min_size=1, max_size=40)


@pytest.mark.parametrize("backend", codegen.BACKENDS)
def test_nasty_text_is_inert(car_frame, tmp_path, backend):
    reference = _skeleton(_render_with(car_frame, backend))
    for k, text in enumerate(NASTY):
        src = _render_with(car_frame, backend, name=text, description=text, reference=text, group_name=text,
                           source=f"specs/{text}.yaml")
        _check_inert(src, reference, tmp_path / f"m{k}_{backend}.py", [text], f"specs/{text}.yaml")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=TEXT, description=TEXT, reference=TEXT, group_name=TEXT, source=SOURCE)
def test_arbitrary_text_is_inert(car_frame, tmp_path, name, description, reference, group_name, source):
    src = _render_with(car_frame, "numpy", name=name, description=description, reference=reference,
                       group_name=group_name, source=source)
    _check_inert(src, _skeleton(_render_with(car_frame, "numpy")), tmp_path / f"m{next(_counter)}.py",
                 [name, description, reference, group_name], source)


def _check_inert(src, reference, path, texts, source):
    assert _skeleton(src) == reference  # the same statements as with tame text: nothing added runs
    lines = src.splitlines()
    assert lines[0].startswith("# Generated by cartan") and lines[1].startswith("# Regenerate with: cartan derive ")
    assert lines[2].startswith('"""')
    path.write_text(src, encoding="utf-8")
    module = _import(path)
    doc = " ".join(module.__doc__.split())
    for text in texts:  # the docstring holds the text, whitespace runs made one space (documented)
        assert " ".join(text.split()) in doc
    assert module.SPEC == source


def test_escape_keeps_literals_exact():
    for text in NASTY + ["", "plain", 'x"y""z"""', "\U0001f600\x7f\xa0"]:
        assert ast.literal_eval(codegen.literal(text)) == text
        assert ast.literal_eval('"""' + codegen.escape(text) + '\n"""') == text + "\n"


# --------------------------------------------------------------------------- printers

def test_torch_and_numpy_print_fractional_powers(tmp_path):
    """x**(3/2) (the crash ``_print_Pow() got an unexpected keyword argument 'rational'``): a
    scaling group x -> lam^2 x, y -> lam^3 y normalized at x = 1 gives rho = y / x^(3/2)."""
    text = """\
name: powers
description: weighted scaling
state: [x, y]
group:
  params:
    - {name: lam, kind: positive}
action:
  state:
    x: lam**2*x
    y: lam**3*y
cross_section:
  normalize: {x: 1}
"""
    _, modules = _derive_modules(text, tmp_path, "powers")
    x = np.array([[0.5, 2.0], [4.0, -1.0], [1.7, 0.3]])
    want = x[:, 1:] / x[:, :1] ** 1.5
    np.testing.assert_allclose(modules["numpy"].rho(x), want, rtol=1e-13)
    np.testing.assert_allclose(modules["torch"].rho(torch.from_numpy(x)).numpy(), want, rtol=1e-13)


# --------------------------------------------------------------------------- input checks

STEMS_FOR_CHECKS = ("car", "two_points")


def _module(stem, backend):
    return _import(ROOT / "generated" / f"{stem}_{backend}.py")


def _widths(m):
    n, mm, r = len(m.STATE_NAMES), len(m.CONTROL_NAMES), len(m.PARAM_NAMES)
    return {"state": (n, m.STATE_NAMES), "control": (mm, m.CONTROL_NAMES), "group": (r, m.PARAM_NAMES),
            "group1": (r, m.PARAM_NAMES), "group2": (r, m.PARAM_NAMES), "delta": (n, m.STATE_NAMES),
            "delta_bar": (n, m.STATE_NAMES)}


@pytest.mark.parametrize("backend", codegen.BACKENDS)
@pytest.mark.parametrize("stem", STEMS_FOR_CHECKS)
@pytest.mark.parametrize("name", sorted(ARGS))
@pytest.mark.parametrize("change", [-1, 1])
def test_wrong_width_names_function_shape_and_components(stem, backend, name, change):
    m = _module(stem, backend)
    widths = _widths(m)
    make = (lambda shape: torch.zeros(shape, dtype=torch.float64)) if backend == "torch" else np.zeros
    for bad in ARGS[name]:
        if widths[bad][0] + change < 0:
            continue
        args = [make((3, widths[a][0] + (change if a == bad else 0))) for a in ARGS[name]]
        with pytest.raises(ValueError) as err:
            getattr(m, name)(*args)
        msg = str(err.value)
        width, comps = widths[bad]
        assert msg.startswith(f"{name}: {bad} must have shape (..., {width})"), msg
        assert ", ".join(comps) in msg and f"got shape (3, {width + change})" in msg


@pytest.mark.parametrize("stem", STEMS_FOR_CHECKS)
def test_numpy_accepts_array_likes_and_refuses_other_dtypes(stem):
    m = _module(stem, "numpy")
    d = derive(stem)
    x = d.sample_states(np.random.default_rng(2), 4)
    np.testing.assert_array_equal(m.gamma(x.tolist()), m.gamma(x))
    np.testing.assert_array_equal(m.rho(tuple(map(tuple, x))), m.rho(x))
    for bad in (x.astype(str), x.astype(complex), np.array([[None] * x.shape[1]])):
        with pytest.raises(TypeError, match="gamma: state must hold real numbers"):
            m.gamma(bad)


def test_torch_refuses_non_tensors_clearly():
    m = _module("car", "torch")
    for bad in ([[0.0] * 6], np.zeros((2, 6)), 3.0):
        with pytest.raises(TypeError, match=r"rho: state must be a torch.Tensor; got \w+"):
            m.rho(bad)
    with pytest.raises(TypeError, match="canonicalize: control must be a torch.Tensor"):
        m.canonicalize(torch.zeros(2, 6), [[0.0, 0.0]] * 2)


# --------------------------------------------------------------------------- singular set

SINGULAR_ROWS = {  # stem: rows on the singular set (the module docstring's conditions), hand-picked
    "car": [[1.0, 2.0, 0.3, -0.4, 0.0, 0.0]],
    "two_points": [[1.5, -2.0, 1.5, -2.0]],
    "reacher": [[0.0, 0.3, 0.0, 0.5, 0.1, 0.1, 0.2, 0.3, 0.1, 0.2, 0.0]],
}


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("backend", codegen.BACKENDS)
@pytest.mark.parametrize("stem", sorted(SINGULAR_ROWS))
def test_singular_set_gives_nan_and_leaves_other_rows_alone(stem, backend):
    m = _module(stem, backend)
    assert "return NaN" in m.__doc__
    d = derive(stem)
    rng = np.random.default_rng(3)
    good = d.sample_states(rng, 5)
    x = np.concatenate([good[:2], np.array(SINGULAR_ROWS[stem]), good[2:]])
    bad = np.zeros(len(x), dtype=bool)
    bad[2:2 + len(SINGULAR_ROWS[stem])] = True
    inputs = {"state": x, "control": rng.normal(size=(len(x), len(m.CONTROL_NAMES))),
              "delta": rng.normal(size=x.shape), "delta_bar": rng.normal(size=x.shape),
              "group": d.sample_group(rng, len(x))}
    alone = {k: v[~bad] for k, v in inputs.items()}
    identity_control = tuple(d.frame.canonical_control) == tuple(d.system.control)
    for name in codegen.FRAME_FUNCTIONS:
        got = _call(m, backend, name, inputs)
        want = _call(m, backend, name, alone)
        computed = got[:1] if name == "canonicalize" and identity_control else got
        for g in computed:
            assert np.isnan(g[bad]).all(), f"{stem} {name} at the singular set"
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g[~bad], w, err_msg=f"{stem} {name} away from the singular set")
    for name in ("phi", "phi_inv", "psi"):  # not derived from gamma: finite everywhere
        assert all(np.isfinite(g).all() for g in _call(m, backend, name, inputs))


def test_torch_gradients_stay_finite_away_from_the_singular_set():
    m = _module("car", "torch")
    x = torch.tensor([[1.0, 2.0, 0.3, -0.4, 0.6, 0.8], [0.5, 0.1, 1.0, 2.0, 0.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    for fn in (m.gamma, m.rho, lambda s: m.canonicalize(s, torch.zeros(2, 2, dtype=torch.float64))[0]):
        out = fn(x)
        assert torch.isnan(out[1]).all() and torch.isfinite(out[0]).all()
        (grad,) = torch.autograd.grad(out[0].sum(), x)
        assert torch.isfinite(grad[0]).all()


# --------------------------------------------------------------------------- determinism

def test_output_does_not_depend_on_the_hash_seed(tmp_path):
    outs = []
    for seed in ("0", "4242"):
        folder = tmp_path / seed
        subprocess.run([sys.executable, str(ROOT / "cli.py"), "derive", "specs/car.yaml", "-o", str(folder), "-q"],
                       cwd=ROOT, check=True, capture_output=True, env={"PYTHONHASHSEED": seed, "PATH": "/usr/bin:/bin"})
        outs.append({f.name: f.read_bytes() for f in folder.iterdir()})
    assert outs[0] == outs[1]
    assert outs[0]["car_numpy.py"] == (ROOT / "generated" / "car_numpy.py").read_bytes()


# --------------------------------------------------------------------------- runs of columns

def test_runs_group_isomorphic_entries_in_arithmetic_progressions():
    """Hand-worked: two rotations of pairs by one angle each (columns 0-3 by (c1, s1) at input
    columns 0, 1, columns 4-7 by (c2, s2) at 2, 3), then a copied block."""
    c1, s1, c2, s2, a0, a1, a2, a3, b0, b1, b2, b3, g0, g1 = sp.symbols("c1 s1 c2 s2 a0 a1 a2 a3 b0 b1 b2 b3 g0 g1")
    state = (c1, s1, c2, s2)
    delta = (a0, a1, a2, a3, b0, b1, b2, b3, g0, g1)
    exprs = [c1 * a0 - s1 * a1, s1 * a0 + c1 * a1, c1 * a2 - s1 * a3, s1 * a2 + c1 * a3,
             c2 * b0 - s2 * b1, s2 * b0 + c2 * b1, c2 * b2 - s2 * b3, s2 * b2 + c2 * b3, g0, g1]
    views = codegen._Views([("state", state, "S"), ("delta", delta, "D")])
    runs = [(start, step, count, n) for start, step, count, n, _ in views.vectorized(exprs)]
    # the "c a - s b" entries 0, 2 | 4, 6 and the "s a + c b" entries 1, 3 | 5, 7: runs of 2 merged
    # across the two angles (columns 0, 2, 4, 6 as a (2, 2) view), the copies 8, 9 as one slice
    assert runs == [(0, 2, 2, 2), (1, 2, 2, 2), (8, 1, 2, 1)]
    codes = sorted(views.code(k, ("state", "delta")[k[0]]) for k in views.symbols)
    assert "state[..., 0:3:2, None]" in codes  # c1, c2: one column per run, broadcast over the pair
    assert "_split(delta[..., 0:7:2], 2)" in codes  # a0, a2, b0, b2 as (..., 2, 2)
    assert "delta[..., 8:10]" in codes
    # a negative step or a change of argument ends a run
    p = [codegen._pattern(e)[0] for e in (a1, a0)]
    assert codegen._runs(p, [((1, 1),), ((1, 0),)]) == [(0, 1, 1, (0,)), (1, 1, 1, (0,))]
    assert codegen._runs(p[:1] * 2, [((0, 1),), ((1, 2),)]) == [(0, 1, 1, (0,)), (1, 1, 1, (0,))]


def test_repeated_blocks_take_one_statement_per_run():
    """parking's reconstruct: four blocks of six columns (two cars, two goals), each block's
    three (y, z)-like pairs rotated back by that block's own heading; the same column of the
    four blocks is one run (stride 6), so six statements for 24 outputs."""
    source = (ROOT / "generated" / "parking_torch.py").read_text()
    kernel = source.split("def _reconstruct(", 1)[1].split("\n\n\n", 1)[0]
    assigns = [line for line in kernel.splitlines() if "] = " in line and not line.lstrip().startswith("#")]
    assert len(assigns) == 6, kernel
    targets = sorted(a.split(" = ")[0].strip() for a in assigns)
    assert targets == [f"out[..., {k}:{k + 19}:6]" for k in range(6)], kernel


@pytest.mark.parametrize("stem", ["parking", "reacher", "two_points", "pose"])
def test_vectorized_kernels_match_sympy_column_by_column_with_broadcast_batches(stem):
    """Every computed output against the frame's own expressions evaluated one column at a time
    (sympy.lambdify, numpy), with arguments of different batch shapes (broadcast) and more rows
    than one block (row-blocked path) for both backends."""
    from cartan.solver import delta_symbol

    d = derive(stem)
    f, s = d.frame, d.system
    x, u = s.state, s.control
    rng = np.random.default_rng(5)
    X = d.sample_states(rng, 3 * 5).reshape(3, 5, len(x))
    D = rng.normal(size=(1, 5, len(x)))
    cases = {"rho": ((X,), [list(x)], f.rho),
             "reconstruct": ((X, D), [list(x), [delta_symbol(v) for v in x]], f.reconstruct),
             "reduce_delta": ((X, D), [list(x), [delta_symbol(v) for v in x]], f.reduce_delta)}
    big = d.sample_states(rng, 4096 * 2 + 3)
    for name, (args, syms, exprs) in cases.items():
        flat = [a for ss in syms for a in ss]
        cols = [np.broadcast_to(c, np.broadcast_shapes(*(a.shape[:-1] for a in args)))
                for a in args for c in np.moveaxis(a, -1, 0)]
        want = np.stack([np.broadcast_to(sp.lambdify(flat, e, "numpy")(*cols), cols[0].shape) for e in exprs], -1)
        for backend in codegen.BACKENDS:
            m = _module(stem, backend)
            conv = torch.from_numpy if backend == "torch" else np.asarray
            got = np.asarray(getattr(m, name)(*(conv(np.ascontiguousarray(a)) for a in args)))
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10, err_msg=f"{stem} {backend} {name}")
    rho_big = np.stack([sp.lambdify(list(x), e, "numpy")(*big.T) * np.ones(len(big)) for e in f.rho], -1)
    for backend in codegen.BACKENDS:
        conv = torch.from_numpy if backend == "torch" else np.asarray
        got = np.asarray(_module(stem, backend).rho(conv(big)))
        np.testing.assert_allclose(got, rho_big, rtol=1e-10, atol=1e-10, err_msg=f"{stem} {backend} rho, blocked")


@pytest.mark.parametrize("name", ["canonicalize", "reconstruct", "reduce_delta", "phi"])
def test_torch_gradients_through_column_views_match_finite_differences(name):
    """autograd through the strided and split views of the parking kernels (torch.autograd.gradcheck)."""
    m = _module("parking", "torch")
    d = derive("parking")
    rng = np.random.default_rng(2)
    x = torch.tensor(d.sample_states(rng, 3), requires_grad=True)
    other = {"canonicalize": rng.normal(size=(3, 4)), "reconstruct": rng.normal(size=(3, 24)),
             "reduce_delta": rng.normal(size=(3, 24)), "phi": d.sample_group(rng, 3)}[name]
    y = torch.tensor(other, requires_grad=True)
    fn = {"phi": lambda a, b: m.phi(b, a),
          "canonicalize": lambda a, b: torch.cat(m.canonicalize(a, b), -1)}.get(name, getattr(m, name))
    assert torch.autograd.gradcheck(fn, (x, y))
