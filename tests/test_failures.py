"""Bad input: every kind gives exit status 2, a message naming file, key (and line) and what was
expected, no traceback, and nothing written or overwritten in the output folder."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import cli

ROOT = Path(__file__).resolve().parent.parent
CAR = (ROOT / "specs" / "car.yaml").read_text()
TWO_POINTS = (ROOT / "specs" / "two_points.yaml").read_text()
REACHER = (ROOT / "specs" / "reacher.yaml").read_text()


def _line(text, fragment):
    """1-based line of the first line containing fragment (computed, not hard-coded)."""
    return next(i for i, line in enumerate(text.splitlines(), 1) if fragment in line)


def _edit(text, old, new):
    assert old in text, f"test fixture out of date: {old!r} not in spec"
    return text.replace(old, new, 1)


# (id, spec text or None for a missing file, fragments expected in stderr)
CASES = [
    ("missing-file", None, ["bad.yaml", "file not found"]),
    ("invalid-yaml", "state: [y, z\nname: x\n", ["bad.yaml:", "invalid YAML"]),
    ("not-a-mapping", "- y\n- z\n", ["bad.yaml", "the document is a list; expected a mapping"]),
    ("empty-file", "", ["bad.yaml", "empty"]),
    ("unknown-key", _edit(CAR, "constraints:", "constraint:"),
     [f"bad.yaml:{_line(CAR, 'constraints:')}: constraint: unknown key 'constraint'"]),
    ("missing-key", CAR.split("cross_section:")[0], ["missing key 'cross_section'"]),
    ("undefined-symbol", _edit(CAR, "h_z: sin(theta)*h_y + cos(theta)*h_z", "h_z: sin(theta)*h_y + cos(theta)*hz"),
     [f"bad.yaml:{_line(CAR, '    h_z: sin(theta)')}: action.state.h_z: undefined symbol 'hz'"]),
    ("non-numeric-cross-section", _edit(CAR, "{y: 0, z: 0, h_y: 1, h_z: 0}", "{y: zero, z: 0, h_y: 1, h_z: 0}"),
     ["cross_section.normalize.y", "undefined symbol 'zero'"]),
    ("dimension-mismatch", _edit(CAR, "    h_z: sin(theta)*h_y + cos(theta)*h_z\n", ""),
     ["action.state", "missing state component(s) h_z"]),
    ("too-few-normalized", _edit(CAR, "{y: 0, z: 0, h_y: 1, h_z: 0}", "{y: 0, z: 0}"),
     ["cross_section.normalize", "expected at least 3"]),
    ("not-identity", _edit(CAR, "y: cos(theta)*y - sin(theta)*z + ty", "y: cos(theta)*y - sin(theta)*z + ty + 1"),
     ["action.state.y", "not the identity"]),
    ("not-closed-under-law", _edit(REACHER, "d1: d1_2 + cos(theta_2)*d1_1 + sin(theta_2)*d2_1", "d1: d1_1 + d1_2")
     .replace("d2: d2_2 - sin(theta_2)*d1_1 + cos(theta_2)*d2_1", "d2: d2_1 + d2_2"),
     ["group.law", "not a group action", "Counterexample: x = ("]),
    ("no-solution", _edit(TWO_POINTS, "{x1: 0, y1: 0, y2: 0}", "{x1: 0, y1: 0, x2: 0, y2: 0}"),
     ["cross_section.normalize", "no unique solution", "only where"]),
    ("underdetermined", _edit(CAR, "{y: 0, z: 0, h_y: 1, h_z: 0}", "{y: 0, h_y: 1, h_z: 0}"),
     ["cross_section.normalize", "not determined"]),
    ("several-solutions", _edit(TWO_POINTS, "  where:\n    - x2 > 0\n", ""),
     ["cross_section", "have 2 solutions", "cross_section.where"]),
    ("angle-outside-trig", _edit(CAR, "y: cos(theta)*y - sin(theta)*z + ty", "y: cos(theta)*y - sin(theta)*z + theta"),
     ["action.state.y", "must appear only inside cos() and sin()"]),
    ("unsafe-expression", _edit(CAR, "z: sin(theta)*y + cos(theta)*z + tz", "z: __import__('os').getcwd()"),
     ["action.state.z", "unknown function"]),
    ("caret-power", _edit(CAR, "h_y**2 + h_z**2 = 1", "h_y^2 + h_z^2 = 1"), ["constraints.0", "write powers with '**'"]),
    ("bad-kind", _edit(CAR, "{name: theta, kind: angle}", "{name: theta, kind: rotation}"),
     ["group.params.2.kind", "unknown parameter kind 'rotation'"]),
    ("reserved-name", _edit(CAR, "control: [acceleration, steering]", "control: [acceleration, lambda]"),
     ["control.1", "reserved"]),
    ("missing-block-spec", "name: p\ndescription: d\nblocks:\n  - {name: a, spec: nowhere.yaml}\n",
     ["nowhere.yaml", "file not found"]),
    ("several-errors", _edit(_edit(CAR, "constraints:", "constraint:"), "cos(theta)*h_z", "cos(theta)*hz"),
     ["2 problems", "unknown key 'constraint'", "undefined symbol 'hz'"]),
]


@pytest.mark.parametrize("text,fragments", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_spec_is_refused_cleanly(tmp_path, capsys, text, fragments):
    spec = tmp_path / "bad.yaml"
    if text is not None:
        spec.write_text(text)
    out = tmp_path / "out"
    out.mkdir()
    sentinel = out / "bad_numpy.py"
    sentinel.write_text("# existing file\n")
    # Run from tmp_path so the file is reported as 'bad.yaml'.
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        code = cli.main(["derive", "bad.yaml", "-o", str(out)])
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert code == 2
    for fragment in fragments:
        assert fragment in err, f"expected {fragment!r} in:\n{err}"
    assert "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["bad_numpy.py"]
    assert sentinel.read_text() == "# existing file\n"


def test_one_bad_spec_among_good_ones_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("- not a spec\n")
    out = tmp_path / "out"
    code = cli.main(["derive", str(ROOT / "specs" / "car.yaml"), str(bad), "-o", str(out)])
    assert code == 2
    assert not out.exists() or not any(out.iterdir())
    assert "nothing was written" in capsys.readouterr().err


def test_real_process_exit_status_and_no_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(_edit(CAR, "cos(theta)*h_z", "cos(theta)*hz"))
    proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), "derive", str(bad), "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert "undefined symbol 'hz'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()
