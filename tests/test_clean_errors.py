"""Clean errors everywhere (issue 21, item 4): every hostile input below gets one line naming
the file or option, the key and what was expected, exit status 2, no traceback and nothing
written, from every command that reads that kind of input; and text from a spec reaches the
terminal with its control characters escaped."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

import cartan
from cartan import cli
from conftest import ROOT

POINT_MASS = (ROOT / "specs" / "point_mass.yaml").read_text()


def _run(argv, capsys):
    """(exit status, stdout, stderr) of ``cartan ARGV`` in this process (argparse's exit too)."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _clean(code, err, *fragments):
    assert code == 2, err
    assert "Traceback" not in err and "internal error" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines, "no message"
    for fragment in fragments:
        assert fragment in err, f"expected {fragment!r} in {err!r}"


# --- constraints with no real solution --------------------------------------------------------

def _spec_with_constraints(constraints: list[str]) -> str:
    """A rotation of (x, y) about the origin, with the given constraints on (x, y)."""
    return "\n".join([
        "name: impossible", "description: constraints that no real state satisfies",
        "state: [x, y, v]", "control: [a]",
        "constraints: [" + ", ".join(constraints) + "]",
        "group:", "  params: [{name: theta, kind: angle}]",
        "action:", "  state:", "    x: cos(theta)*x - sin(theta)*y", "    y: sin(theta)*x + cos(theta)*y",
        "    v: v", "cross_section:", "  normalize: {y: 0}", ""])


NO_REAL_POINTS = [["x**2 + y**2 = -1"], ["x**2 + y**2 + 3 = 0"], ["x**4 + y**2 = -2"],
                  ["x**2 + y**2 = 1", "x**2 + y**2 = 4"], ["x**2 = -y**2 - 1/10"]]


def _derive_cli(path, capsys):
    return _run(["derive", str(path), "-o", str(path.parent / "out")], capsys)


def _derive_api(path, capsys):
    try:
        cartan.derive(path)
    except cartan.CartanError as exc:
        return 2, "", str(exc)
    return 0, "", ""


def _load_frame(path, capsys):
    try:
        cartan.load_frame(path)
    except cartan.CartanError as exc:
        return 2, "", str(exc)
    return 0, "", ""


SPEC_READERS = {"derive": _derive_cli, "cartan.derive": _derive_api, "load_frame": _load_frame}


@pytest.mark.parametrize("reader", sorted(SPEC_READERS))
@pytest.mark.parametrize("constraints", NO_REAL_POINTS, ids=lambda c: " & ".join(c))
def test_constraints_no_real_state_satisfies_are_a_spec_error(tmp_path, monkeypatch, capsys,
                                                               constraints, reader):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "impossible.yaml"
    path.write_text(_spec_with_constraints(constraints))
    code, _, err = SPEC_READERS[reader](path, capsys)
    _clean(code, err, "impossible.yaml", "constraints", "no real state satisfies the constraints")
    assert not (tmp_path / "out").exists()


def test_constraints_with_real_points_still_derive(tmp_path):
    path = tmp_path / "circle.yaml"
    path.write_text(_spec_with_constraints(["x**2 + y**2 = 1"]).replace("normalize: {y: 0}",
                                                                       "normalize: {x: 1, y: 0}"))
    assert cartan.derive(path).frame.reduced  # the circle has points: derived as before


# --- spec suffixes in any case ----------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".YAML", ".Yml", ".yAmL", ".YML"])
def test_every_command_takes_a_spec_suffix_in_any_case(tmp_path, monkeypatch, capsys, suffix):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    spec = tmp_path / f"point_mass{suffix}"
    spec.write_text(POINT_MASS)
    assert _run(["derive", str(spec), "-o", "out", "-q"], capsys)[0] == 0
    assert cartan.load_frame(spec).SPEC == spec.name
    assert cartan.load_frame(spec, "numpy", named_in="summary.json").BACKEND == "numpy"
    # check-symmetry reads it as a spec (the point mass does not fit parking: a clean refusal
    # about the sizes, after the spec was derived; before: AttributeError, exit 1)
    code, _, err = _run(["check-symmetry", "parking", str(spec), "--states", "2"], capsys)
    _clean(code, err, "has 4 state and 2 control components")


@pytest.mark.parametrize("name", ["notes.txt", "frame", "frame.pyc"])
def test_a_frame_file_that_is_neither_spec_nor_module_is_refused(tmp_path, capsys, name):
    path = tmp_path / name
    path.write_text("import os\n")
    with pytest.raises(cartan.CartanError, match="is neither a spec .* nor a generated module"):
        cartan.load_frame(path)
    code, _, err = _run(["check-symmetry", "parking", str(path)], capsys)
    _clean(code, err, name, "neither a spec")


# --- --env-kwargs -------------------------------------------------------------------------------

PENDULUM = "\n".join([
    "name: pendulum", "description: gymnasium's Pendulum-v1, for option checks",
    "state: [c, s, w]", "control: [torque]", "constraints: [c**2 + s**2 = 1]",
    "group:", "  params: [{name: t, kind: real}]",
    "action:", "  state: {c: c, s: s, w: w + t}", "cross_section:", "  normalize: {w: 0}", ""])

ENV_KWARGS = {
    "nested-5000": ("[" * 5000 + "]" * 5000, "nested too deeply"),
    "nested-5000-in-an-object": ('{"g": ' + "[" * 5000 + "]" * 5000 + "}", "nested too deeply"),
    "nested-100": ('{"g": ' + "[" * 100 + "]" * 100 + "}", "nested too deeply"),
    "nan": ('{"g": NaN}', "NaN is not JSON"),
    "infinity": ('{"g": Infinity}', "Infinity is not JSON"),
    "minus-infinity": ('{"g": -Infinity}', "-Infinity is not JSON"),
    "overflowing-number": ('{"g": 1e400}', "not a finite number"),
    "string-for-a-float": ('{"g": "heavy"}', "'g' is 'heavy'; expected a number"),
    "bool-for-a-float": ('{"g": true}', "'g' is True; expected a number"),
    "list-for-a-float": ('{"g": [9.8]}', "'g' is a list; expected a number"),
    "unknown-keyword": ('{"gravity": 9.8}', "'gravity' is not a keyword argument of Pendulum-v1"),
    "float-for-steps": ('{"max_episode_steps": 2.5}', "'max_episode_steps' is 2.5; expected a whole number"),
    "string-for-a-bool": ('{"disable_env_checker": "yes"}', "'disable_env_checker' is 'yes'; expected true or false"),
    "not-an-object": ("[1, 2]", "expected a JSON object"),
    "not-json": ("{g: 1}", "expected a JSON object"),
}


def _pendulum(tmp_path):
    spec = tmp_path / "pendulum.yaml"
    spec.write_text(PENDULUM)
    return str(spec)


COMMANDS = {
    "collect": lambda spec, kw, tmp: ["collect", "gym:Pendulum-v1", "--spec", spec, "--env-kwargs", kw,
                                      "-n", "10", "-q", "-o", str(tmp / "out" / "d.npz")],
    "experiment": lambda spec, kw, tmp: ["experiment", "gym:Pendulum-v1", "--spec", spec, "--env-kwargs",
                                         kw, "--quick", "-q", "--out", str(tmp / "out"),
                                         "--data-dir", str(tmp / "out" / "data")],
    "check-symmetry": lambda spec, kw, tmp: ["check-symmetry", "gym:Pendulum-v1", spec, "--env-kwargs", kw],
    "discover": lambda spec, kw, tmp: ["discover", "gym:Pendulum-v1", "--env-kwargs", kw, "-q",
                                       "-o", str(tmp / "out" / "pendulum.yaml")],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("case", sorted(ENV_KWARGS))
def test_env_kwargs_are_checked_before_anything_runs(tmp_path, monkeypatch, capsys, command, case):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    text, message = ENV_KWARGS[case]
    code, _, err = _run(COMMANDS[command](_pendulum(tmp_path), text, tmp_path), capsys)
    _clean(code, err, "--env-kwargs", message)
    assert len(err.strip().splitlines()) <= 2  # argparse's usage line, then the message
    assert not (tmp_path / "out").exists()


def test_env_kwargs_of_the_right_types_are_accepted(tmp_path, monkeypatch, capsys):
    """The checks refuse only what is wrong: an int for a float, a registered keyword, make()'s own."""
    from cartan.harness.commands import check_env_kwargs

    assert check_env_kwargs("Pendulum-v1", {"g": 9, "max_episode_steps": 20, "render_mode": None}) \
        == {"g": 9, "max_episode_steps": 20, "render_mode": None}
    out = tmp_path / "d.npz"
    code, _, err = _run(["collect", "gym:Pendulum-v1", "--spec", _pendulum(tmp_path), "--env-kwargs",
                         '{"g": 3.5}', "-n", "5", "-q", "-o", str(out)], capsys)
    assert code == 0 and out.is_file(), err
    from cartan.harness import data

    assert data.load(out).meta["env_config"]["env_kwargs"] == {"g": 3.5}


# --- --timeout ----------------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["1e10", "1e300", "inf", "nan", "-1", "1000001", "ten"])
def test_timeout_out_of_range_is_refused_as_an_option(tmp_path, capsys, value):
    spec = tmp_path / "point_mass.yaml"
    spec.write_text(POINT_MASS)
    code, _, err = _run(["derive", str(spec), "--timeout", value, "-o", str(tmp_path / "out")], capsys)
    _clean(code, err, "--timeout", "expected a number of seconds from 0 to 1000000")
    assert "sympy" not in err and "point_mass.yaml" not in err  # the option is wrong, not the spec
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value", [1e10, float("inf"), float("nan"), -1.0, "120"])
def test_derive_refuses_a_timeout_out_of_range(value):
    with pytest.raises(cartan.CartanError, match="timeout must be a number of seconds from 0 to 1000000") as err:
        cartan.derive(ROOT / "specs" / "point_mass.yaml", timeout=value)
    assert not isinstance(err.value, cartan.SpecError)


# --- text from a spec on the terminal -----------------------------------------------------------

HOSTILE_TEXT = {
    "clear-screen": "\x1b[2J\x1b[H",
    "carriage-return": "fake line\rcartan: ok",
    "window-title": "\x1b]0;owned\x07",
    "bidi-override": "\u202egnp.exe",
    "c1-control": "\x9b31m",
    "backspace": "ab\x08\x08ok",
}


def _yaml_quoted(text: str) -> str:
    return json.dumps(text)  # a JSON string is a YAML double-quoted scalar


def _with_text(where: str, text: str, folder):
    """point_mass.yaml with ``text`` as its name, its group's name, or in its file name."""
    spec = POINT_MASS
    if where == "name":
        spec = re.sub(r"^name: .*$", lambda _: f"name: {_yaml_quoted(text)}", spec, count=1, flags=re.M)
    elif where == "group name":
        spec = spec.replace("  name: R^2 (translations)", f"  name: {_yaml_quoted(text)}", 1)
    path = folder / (("pm" + text.replace("/", "")) if where == "file name" else "hostile")
    path = path.with_name(path.name + ".yaml")
    path.write_text(spec)
    return path


@pytest.mark.parametrize("where", ["name", "group name", "file name"])
@pytest.mark.parametrize("case", sorted(HOSTILE_TEXT))
def test_spec_text_reaches_the_terminal_escaped(tmp_path, monkeypatch, capsys, where, case):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    text = "pm " + HOSTILE_TEXT[case] + " end"
    spec = _with_text(where, text, tmp_path)
    code, out, err = _run(["derive", str(spec), "-o", str(tmp_path / "out")], capsys)
    assert code == 0, err
    for stream in (out, err):
        raw = [ch for ch in stream if not (ch.isprintable() or ch in "\n")]
        assert not raw, f"raw control characters {raw!r} in {stream!r}"
    assert cli.printable(text) in out  # still shown, escaped


@pytest.mark.parametrize("error", ["cartan", "os", "internal"])
def test_every_error_line_is_printed_escaped(monkeypatch, capsys, error):
    """Whatever a message holds (text from a file, a file name), main prints it escaped."""
    from cartan.harness import plan_commands

    hostile = "x\x1b[2J\ry\u202ez"

    def command(args):
        if error == "cartan":
            raise cartan.CartanError(f"error: {hostile}")
        if error == "os":
            raise FileNotFoundError(2, "No such file or directory", hostile)
        raise RuntimeError(hostile)

    monkeypatch.setattr(plan_commands, "cmd_plan", command)
    code, _, err = _run(["plan", "reacher"], capsys)
    assert code == (1 if error == "internal" else 2)
    assert not [ch for ch in err if not (ch.isprintable() or ch == "\n")], repr(err)
    assert "x\\x1b[2J" in err and "y\\u202ez" in err


# --- datasets -------------------------------------------------------------------------------------

def _dataset(path, edit=None, meta_edit=None, raw_meta=None):
    """A valid 3-episode dataset (continuous within episodes), then ``edit`` on its arrays and
    ``meta_edit`` on its meta (or ``raw_meta`` as the meta's JSON text)."""
    rng = np.random.default_rng(0)
    lengths = (4, 5, 3)
    xs, us, xns, eps = [], [], [], []
    for e, length in enumerate(lengths):
        x = rng.normal(size=(length + 1, 2))
        xs.append(x[:-1]); xns.append(x[1:]); us.append(rng.normal(size=(length, 1)))
        eps.append(np.full(length, e, dtype=np.int64))
    arrays = {"x": np.concatenate(xs), "u": np.concatenate(us), "x_next": np.concatenate(xns),
              "episode": np.concatenate(eps), "terminated": np.zeros(12, bool),
              "truncated": np.zeros(12, bool)}
    arrays["truncated"][[3, 8, 11]] = True
    meta = {"format": "cartan-transitions", "version": 1, "env": "reacher", "env_id": "Reacher-v4",
            "env_config": {}, "policy": "random", "policy_config": {}, "seed": 0, "transitions": 12,
            "state_names": ["a", "b"], "control_names": ["u"], "episodes": 3, "versions": {}}
    if edit:
        edit(arrays)
    if meta_edit:
        meta_edit(meta)
    np.savez(path, meta=np.array(raw_meta if raw_meta is not None else json.dumps(meta)), **arrays)
    return path


def _put(name, row, col, value):
    def edit(a):
        a[name][row, col] = value
    return edit


def _swap_rows(i, j):
    def edit(a):
        for k in a:
            a[k][[i, j]] = a[k][[j, i]]
    return edit


def _meta(key, value):
    return lambda m: m.update({key: value})


def _deep(depth):
    return '{"format": "cartan-transitions", "env_config": ' + "[" * depth + "]" * depth + "}"


DATASETS = {
    "x-overflows-float32": (dict(edit=_put("x", 7, 1, 1e300)), "'x' holds 1e+300 at row 7, column 1 (b)"),
    "x-next-overflows-float32": (dict(edit=_put("x_next", 2, 0, -1e39)), "'x_next' holds -1e+39 at row 2, column 0 (a)"),
    "u-overflows-float32": (dict(edit=_put("u", 0, 0, 3.5e38)), "'u' holds 3.5e+38 at row 0"),
    "rows-of-two-episodes-swapped": (dict(edit=_swap_rows(2, 6)), "rows out of episode order"),
    "rows-within-an-episode-swapped": (dict(edit=_swap_rows(4, 5)), "row 5 (episode 1) does not start where row 4 ended"),
    "episode-ids-from-one": (dict(edit=lambda a: a["episode"].__iadd__(1)), "rows out of episode order"),
    "episode-ids-skip": (dict(edit=lambda a: a["episode"].__setitem__(slice(9, 12), 3),
                              meta_edit=_meta("episodes", 3)), "rows out of episode order"),
    "meta-nested-10000": (dict(raw_meta=_deep(10_000)), "'meta' is nested too deeply"),
    "meta-nested-100": (dict(raw_meta=_deep(100)), "'meta' is nested too deeply"),
    "meta-nan": (dict(raw_meta='{"format": NaN}'), "'meta' is not JSON (NaN)"),
    "state-names-a-number": (dict(meta_edit=_meta("state_names", 5)), "meta 'state_names' is 5; expected a list of names"),
    "state-names-a-string": (dict(meta_edit=_meta("state_names", "ab")), "meta 'state_names' is 'ab'"),
    "state-names-numbers": (dict(meta_edit=_meta("state_names", [1, 2])), "meta 'state_names' is a list"),
    "control-names-null": (dict(meta_edit=_meta("control_names", None)), "meta 'control_names' is None"),
    "transitions-a-float": (dict(meta_edit=_meta("transitions", 12.0)), "meta 'transitions' is 12.0; expected a whole number"),
    "transitions-a-bool": (dict(meta_edit=_meta("transitions", True)), "meta 'transitions' is True"),
    "episodes-a-string": (dict(meta_edit=_meta("episodes", "3")), "meta 'episodes' is '3'"),
    "env-a-number": (dict(meta_edit=_meta("env", 3)), "meta 'env' is 3; expected a string"),
    "seed-a-list": (dict(meta_edit=_meta("seed", [0])), "meta 'seed' is a list"),
    "env-config-a-list": (dict(meta_edit=_meta("env_config", [])), "meta 'env_config' is a list; expected a JSON object"),
    "meta-a-list": (dict(raw_meta="[1]"), "'meta' must hold a JSON object"),
}


def _load_api(path, capsys):
    from cartan.harness import data

    try:
        data.load(path)
    except data.DataError as exc:
        return 2, "", str(exc)
    return 0, "", ""


DATASET_READERS = {
    "data.load": _load_api,
    "experiment --dataset": lambda path, capsys: _run(
        ["experiment", "reacher", "--dataset", str(path), "--quick", "-q", "--out",
         str(path.parent / "out")], capsys),
}


@pytest.mark.parametrize("reader", sorted(DATASET_READERS))
@pytest.mark.parametrize("case", sorted(DATASETS))
def test_a_bad_dataset_is_refused_naming_file_what_and_where(tmp_path, capsys, reader, case):
    kwargs, message = DATASETS[case]
    path = _dataset(tmp_path / "d.npz", **kwargs)
    code, _, err = DATASET_READERS[reader](path, capsys)
    _clean(code, err, "d.npz", message)
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_the_valid_dataset_of_these_tests_loads(tmp_path):
    from cartan.harness import data

    d = data.load(_dataset(tmp_path / "d.npz"))
    assert len(d) == 12 and d.n_episodes == 3 and d.state_names == ("a", "b")
