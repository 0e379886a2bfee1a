"""Trust: odd but valid names give the same numbers as plain names; the expression parser and
the spec loader, fed random text, only ever raise cartan's own errors and never hang."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import cartan
from cartan.solver import delta_symbol

ROOT = Path(__file__).resolve().parent.parent
CAR = (ROOT / "specs" / "car.yaml").read_text()
REACHER = (ROOT / "specs" / "reacher.yaml").read_text()


def _rename(text, table):
    """Rename whole-word names in a spec's text (the YAML keys and the expressions alike)."""
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, table)) + r")\b")
    return pattern.sub(lambda m: table[m.group(1)], text)


# Names that cartan's solver once used for its own symbols: cos/sin coordinates (c_<angle>,
# s_<angle>), the copies of the parameters of g1, g2 and g (<param>_1, <param>_2, <param>_g) and
# the state increments (delta_<state>).
ODD = [
    ("car", CAR, {"v_y": "c_theta", "v_z": "s_theta"}),
    ("car", CAR, {"v_y": "ty_1", "v_z": "tz_2"}),
    ("car", CAR, {"v_y": "ty_g", "v_z": "theta_g"}),
    ("car", CAR, {"v_y": "delta_y", "v_z": "delta_h_y"}),
    ("car", CAR, {"ty": "c_theta", "tz": "s_theta"}),
    ("car", CAR, {"v_y": "theta_1", "v_z": "theta_2"}),
    ("reacher", REACHER, {"x5": "d1_1", "x6": "theta_g"}),
]


def _numbers(d, rng_state, names):
    """gamma, rho and reconstruct of a derivation at given states, by component position."""
    x = tuple(d.system.state)
    deltas = tuple(delta_symbol(s) for s in x)
    exprs = list(d.frame.gamma) + list(d.frame.rho) + list(d.frame.reconstruct)
    fn = sp.lambdify(x + deltas, exprs, "numpy", dummify=True)
    xs, ds = rng_state
    return np.array([np.broadcast_to(v, (len(xs),)) for v in fn(*xs.T, *ds.T)])


@pytest.mark.parametrize("stem,text,table", ODD, ids=[f"{s}-{'-'.join(t.values())}" for s, _, t in ODD])
def test_odd_names_give_the_same_numbers_as_plain_names(tmp_path, stem, text, table):
    plain = cartan.derive(ROOT / "specs" / f"{stem}.yaml")
    odd_path = tmp_path / f"{stem}.yaml"
    odd_path.write_text(_rename(text, table))
    odd = cartan.derive(odd_path)
    renamed = tuple(table.get(n, n) for n in plain.state_names)
    assert odd.state_names == renamed
    rng = np.random.default_rng(7)
    xs = plain.sample_states(rng, 50)
    ds = rng.normal(size=xs.shape)
    np.testing.assert_allclose(_numbers(odd, (xs, ds), renamed), _numbers(plain, (xs, ds), plain.state_names),
                               rtol=1e-12, atol=1e-12)
    assert [sp.sstr(e) for e in odd.frame.law] == [sp.sstr(e.xreplace(_param_map(plain, table)))
                                                    for e in plain.frame.law]


def _param_map(d, table):
    from cartan.spec import law_symbols

    renamed = [cartan.spec.Param(table.get(p.name, p.name), p.kind, p.symbol) for p in d.system.params]
    return {a: b for g, h in zip(law_symbols(d.system.params), law_symbols(renamed)) for a, b in zip(g, h)}


# --------------------------------------------------------------------------- the loader

def test_each_included_file_is_read_once_per_load(tmp_path, monkeypatch):
    """A diamond of includes (top -> left, right -> car) reads car.yaml once, not once per use."""
    from cartan import spec

    (tmp_path / "car.yaml").write_text(CAR)
    for side in ("left", "right"):
        (tmp_path / f"{side}.yaml").write_text(f"name: {side}\ndescription: d\nblocks:\n"
                                               f"  - {{name: c1, spec: car.yaml}}\n  - {{name: c2, spec: car.yaml}}\n")
    (tmp_path / "top.yaml").write_text("name: top\ndescription: d\nblocks:\n"
                                       "  - {name: l, spec: left.yaml}\n  - {name: r, spec: right.yaml}\n")
    reads = []
    real = spec._read_bytes
    monkeypatch.setattr(spec, "_read_bytes", lambda path, shown: reads.append(Path(path).name) or real(path, shown))
    system = spec.load(tmp_path / "top.yaml")
    assert sorted(reads) == ["car.yaml", "left.yaml", "right.yaml", "top.yaml"]
    assert len(system.state) == 4 * 6
    assert system.state_names[:2] == ("l_c1_y", "l_c1_z") and system.state_names[-1] == "r_c2_h_z"


def test_include_chain_deeper_than_the_limit_is_refused(tmp_path):
    from cartan import spec

    (tmp_path / "b0.yaml").write_text(CAR)
    for k in range(1, spec.MAX_INCLUDE_DEPTH + 2):
        (tmp_path / f"b{k}.yaml").write_text(f"name: b{k}\ndescription: d\nblocks:\n  - {{name: a, spec: b{k - 1}.yaml}}\n")
    with pytest.raises(cartan.SpecError, match="levels deep"):
        spec.load(tmp_path / f"b{spec.MAX_INCLUDE_DEPTH + 1}.yaml")


# --------------------------------------------------------------------------- the parser

def test_long_sums_and_products_parse_without_recursion():
    from cartan.expressions import parse_expression

    x = {f"x{i}": sp.Symbol(f"x{i}", real=True) for i in range(20)}
    text = " + ".join(f"{i % 5 + 1}*x{i % 20}" for i in range(1000)) + " - " + " * ".join(["x0"] * 60)
    expected = sum((i % 5 + 1) * x[f"x{i % 20}"] for i in range(1000)) - x["x0"] ** 60
    assert parse_expression(text, x) == expected


# --------------------------------------------------------------------------- errors and the CLI

def test_internal_error_is_one_line_and_exit_1(monkeypatch, capsys):
    import cli
    from cartan import solver

    def broken(system, rng):
        raise KeyError("a bug")

    monkeypatch.setattr(solver, "solve_frame", broken)
    assert cli.main(["derive", str(ROOT / "specs" / "point_mass.yaml"), "-o", "/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "cartan: internal error (KeyError: 'a bug'), please report it; rerun with --debug" in err
    assert cli.main(["--debug", "derive", str(ROOT / "specs" / "point_mass.yaml"), "-o", "/nonexistent/never"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError: 'a bug'" in err


def test_sympy_giving_up_is_a_spec_error_naming_the_step(monkeypatch):
    from cartan import algebra

    def gives_up(*args, **kwargs):
        raise sp.PolynomialError("cannot do that")

    monkeypatch.setattr(algebra.sp, "groebner", gives_up)
    with pytest.raises(cartan.SpecError) as info:  # the car's rotation is solved by a Groebner basis
        cartan.derive(ROOT / "specs" / "car.yaml")
    assert "sympy could not complete the " in str(info.value)
    assert "(PolynomialError: cannot do that)" in str(info.value)


# --------------------------------------------------------------------------- the time budget

SLOW = ROOT / "tests" / "slow_specs"


# Each of these budgets must fire. They are tested against load without a wall-clock margin
# that a busy machine can outlast: what is timed starts where the budget starts (imports, reading
# files, Python's start-up are not the budget's business), and the margins are tens of seconds
# while the work they stop runs for many minutes without a budget (tests/slow_specs/*.yaml:
# projective_line and rotation_chain6 were still running after 15 minutes of CPU).
FIRES_WITHIN_S = 30.0  # after the budget ran out; the unbudgeted work is many times longer


@pytest.fixture()
def budget_started(monkeypatch):
    """The times (time.monotonic) at which cartan.budget.limit started a budget."""
    from contextlib import contextmanager

    from cartan import budget

    starts, limit = [], budget.limit

    @contextmanager
    def noted(seconds):
        starts.append(time.monotonic())
        with limit(seconds):
            yield

    monkeypatch.setattr(budget, "limit", noted)
    return starts


@pytest.mark.parametrize("stem", ["projective_line", "rotation_chain6"])
def test_slow_spec_runs_out_of_time_naming_the_step(stem, tmp_path, capsys, budget_started):
    import cli

    code = cli.main(["derive", str(SLOW / f"{stem}.yaml"), "--timeout", "2", "-o", str(tmp_path / "out")])
    elapsed = time.monotonic() - budget_started[0]
    err = capsys.readouterr().err
    assert code == 2
    assert elapsed < 2 + FIRES_WITHIN_S, f"stopped {elapsed:.1f} s after a 2 s budget started"
    assert "ran out of its time budget (2 s) in the " in err and "--timeout" in err
    assert f"{stem}.yaml:" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_alarm_is_not_swallowed_by_except_exception():
    from cartan import budget

    start = time.monotonic()
    with pytest.raises(budget.OutOfTime):
        with budget.limit(0.3):
            while time.monotonic() - start < 0.3 + FIRES_WITHIN_S:  # ends the test if swallowed
                try:
                    sp.expand((sp.Symbol("a") + 1) ** 30)
                except Exception:  # what sympy does internally: must not catch the alarm
                    pass


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped alarm, printed
def test_alarm_dropped_in_a_finalizer_fires_again():
    """An alarm that lands in __del__ (the garbage collector runs them anywhere inside sympy) is
    printed and dropped by Python; the next one, a moment later, still stops the derivation."""
    from cartan import budget

    dropped = []

    class SlowToCollect:
        def __del__(self):
            end = time.monotonic() + 1.0
            try:
                while time.monotonic() < end:  # the first alarm (at 0.3 s) lands here
                    pass
            except budget.OutOfTime:
                dropped.append(True)  # what Python does with it: printed, not propagated
                raise

    start = time.monotonic()
    with pytest.raises(budget.OutOfTime):
        with budget.limit(0.3):
            SlowToCollect()  # collected at once: its __del__ runs here
            while time.monotonic() - start < 0.3 + FIRES_WITHIN_S:  # ends the test if not repeated
                pass
    assert dropped == [True]  # (a loaded machine cannot make the first alarm miss __del__:
    # the instance is collected at once, within its 1 s of wall-clock time from creation)


def test_no_alarm_outside_the_main_thread():
    import threading

    from cartan import budget

    seen = []
    thread = threading.Thread(target=lambda: seen.append(budget.can_interrupt()))
    thread.start()
    thread.join()
    assert seen == [False] and budget.can_interrupt()


# --------------------------------------------------------------------------- fuzzing

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

TOKENS = ["x", "y", "theta", "pi", "E", "0", "1", "2", "10", "0.5", "1e308", "9" * 30, "+", "-", "*", "/", "**",
          "(", ")", ",", " ", "sin(", "cos(", "exp(", "log(", "sqrt(", "atan2(", "Abs(", "tan(", "__import__(",
          "lambda", "[", "]", "=", "==", ">", "<", "^", ".", "'", "\\", "\n", "\0", "_", "é"]


@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.lists(st.sampled_from(TOKENS), max_size=40).map("".join), st.text(max_size=60)))
def test_parser_raises_only_expression_errors(text):
    from cartan.expressions import ExpressionError, parse_condition, parse_equation, parse_expression

    symbols = {"x": sp.Symbol("x", real=True), "y": sp.Symbol("y", real=True), "theta": sp.Symbol("theta", real=True)}
    for parser in (parse_expression, parse_equation, parse_condition):
        try:
            result = parser(text, symbols)
        except ExpressionError:
            continue
        assert isinstance(result, sp.Expr)
        assert result.free_symbols <= set(symbols.values())


YAML_TOKENS = ["name: ", "description: ", "state: ", "group: ", "params: ", "action: ", "cross_section: ",
               "normalize: ", "blocks: ", "spec: ", "car.yaml", "law: ", "constraints: ", "where: ", "kind: ",
               "real", "angle", "{", "}", "[", "]", ", ", "\n", "  ", "- ", "&a ", "*a", "!!python/object ", "y",
               "z", "y + a", "cos(theta)", "0", "1", "null", "~", "'", '"', "#", ":", "\t", "? ", "|", ">", "%"]


@settings(max_examples=200, deadline=5000, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(st.one_of(st.lists(st.sampled_from(YAML_TOKENS), max_size=60).map("".join), st.binary(max_size=200)))
def test_loader_raises_only_spec_errors(tmp_path, content):
    from cartan import spec

    (tmp_path / "car.yaml").write_text(CAR)
    path = tmp_path / "fuzz.yaml"
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    try:
        spec.load(path)
    except cartan.SpecError:
        pass


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["y", "z", "h_y", "ty", "theta", "1", "2"]), st.sampled_from(["+", "*", "-", "/"]),
       st.sampled_from(["y", "z", "h_y", "tz", "sin(theta)", "cos(theta)", "exp(ty)", "1", "0"]))
def test_derive_of_perturbed_action_raises_only_spec_errors(tmp_path, a, op, b):
    """Mutated actions are solved or refused as SpecErrors; never any other exception."""
    path = tmp_path / "car.yaml"
    z_action = "    z: sin(theta)*y + cos(theta)*z + tz"
    path.write_text(CAR.replace(z_action, f"{z_action} + {a}{op}{b}"))
    try:
        cartan.derive(path, timeout=30)
    except cartan.SpecError:
        pass


def test_time_budget_in_a_composite_names_the_block(tmp_path, monkeypatch):
    """The budget runs out inside block 'arm' (the slow rotation chain): the error names the
    block and points at its entry. The budget's clock is restarted as the block begins (an
    injected start), so reading the spec and the other steps before it, however slow on a
    loaded machine, cannot spend it."""
    from contextlib import contextmanager
    import signal

    from cartan import budget, solver

    (tmp_path / "car.yaml").write_text(CAR)
    (tmp_path / "chain.yaml").write_text((SLOW / "rotation_chain6.yaml").read_text())
    (tmp_path / "scene.yaml").write_text("name: scene\ndescription: d\nblocks:\n"
                                         "  - {name: arm, spec: chain.yaml}\n  - {name: car1, spec: car.yaml}\n")
    block, started = solver.block, []

    @contextmanager
    def block_starting_the_clock(name, key):
        with block(name, key):
            if name == "arm":
                started.append(name)
                signal.setitimer(signal.ITIMER_REAL, 0.5, budget.REPEAT)  # 0.5 s left from here
            yield

    monkeypatch.setattr(solver, "block", block_starting_the_clock)
    with pytest.raises(cartan.SpecError) as info:
        cartan.derive(tmp_path / "scene.yaml", timeout=3600)
    assert started == ["arm"]
    (problem,) = info.value.problems
    assert problem.key == "blocks.0" and problem.line == 4
    assert "ran out of its time budget (3600 s) in " in problem.message
    assert "of block 'arm'" in problem.message
