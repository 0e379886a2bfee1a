"""Bad input: every kind gives exit status 2, a message naming file, key (and line) and what was
expected, no traceback, and nothing written or overwritten in the output folder."""

from __future__ import annotations

import os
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


# ---- issue 8: the strict loader (duplicate keys, YAML anchors and aliases, depth, size, bytes)
SECOND_STATE = CAR + "state: [a, b]\n"
DUP_COMPONENT = _edit(CAR, "    z: sin(theta)*y", "    y: y\n    z: sin(theta)*y")
BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\nc: [*b, *b, *b, *b, *b]\n"
LOADER = [
    ("second-state-key", SECOND_STATE,
     [f"bad.yaml:{len(CAR.splitlines()) + 1}: state: duplicate key 'state' (first at line {_line(CAR, 'state:')})"]),
    ("duplicate-component", DUP_COMPONENT,
     [f"bad.yaml:{_line(DUP_COMPONENT, '    y: y')}: action.state.y: duplicate key 'y'"]),
    ("second-normalize-key", CAR + "  normalize: {y: 0}\n", ["cross_section.normalize: duplicate key 'normalize'"]),
    ("key-with-newline", CAR + '"a\\nb": 1\n', [f"bad.yaml:{len(CAR.splitlines()) + 1}: a\\nb: unknown key 'a\\nb'"]),
    ("yaml-anchor", CAR + "x: &a 1\n", [f"bad.yaml:{len(CAR.splitlines()) + 1}:", "anchors and aliases"]),
    ("alias-bomb", BOMB, ["bad.yaml:1:", "anchors and aliases"]),
    ("deep-nesting", "name: " + "[" * 100 + "]" * 100 + "\n", ["bad.yaml:1:", "nested more than 32 levels"]),
    ("nul-byte", _edit(CAR, "control:", "\0control:"), [f"bad.yaml:{_line(CAR, 'control:')}:", "NUL byte"]),
    ("too-large", CAR + "#" * (256 * 1024) + "\n", ["bad.yaml", "at most 262144"]),
    ("not-utf8", CAR.encode() + b"# \xff\n", [f"bad.yaml:{len(CAR.splitlines()) + 1}:", "not UTF-8"]),
    ("integer-over-4300-digits", _edit(CAR, "{y: 0, z: 0,", "{y: 1" + "0" * 5000 + ", z: 0,"),
     [f"bad.yaml:{_line(CAR, 'normalize:')}: cross_section.normalize.y: cannot read the value"]),
    ("too-many-components", _edit(CAR, "state: [y, z, v_y, v_z, h_y, h_z]",
                                  "state: [y, z, v_y, v_z, h_y, h_z, " + ", ".join(f"w{i}" for i in range(1000)) + "]"),
     ["state: 1006 state names; at most 1000"]),
    ("many-problems", _edit(CAR, "h_y, h_z]", "h_y, h_z, " + ", ".join(["y"] * 50) + "]"),
     ["error: 50 problems in bad.yaml", "'y' is already used as a state name", "  ... and 30 more"]),
]

# ---- issue 8: the expression parser (bounded folding, limits) and non-polynomial actions
Y_ACTION = "y: cos(theta)*y - sin(theta)*z + ty"
Y_LINE = _line(CAR, Y_ACTION)
EXPRESSIONS = [
    ("power-tower", _edit(CAR, Y_ACTION, Y_ACTION + " + 10**10**10"),
     [f"bad.yaml:{Y_LINE}: action.state.y: the exponent 10000000000", "too large"]),
    ("long-number", _edit(CAR, "{y: 0, z: 0,", "{y: '" + "9" * 120 + "', z: 0,"),
     ["cross_section.normalize.y", "more than 100 digits"]),
    ("folded-number", _edit(CAR, Y_ACTION, Y_ACTION + " + " + "*".join(["1" + "0" * 60] * 3) + "*y"),
     [f"bad.yaml:{Y_LINE}: action.state.y", "folds to a number with more than 100 digits"]),
    ("deep-parentheses", _edit(CAR, Y_ACTION, Y_ACTION + " + " + "sin(" * 150 + "y" + ")" * 150),
     [f"bad.yaml:{Y_LINE}: action.state.y", "nested more than 100 levels"]),
    ("too-long", _edit(CAR, Y_ACTION, Y_ACTION + " + y" * 6000), [f"bad.yaml:{Y_LINE}: action.state.y", "at most 10000"]),
    ("division-by-zero", _edit(CAR, Y_ACTION, Y_ACTION + " + y/0"), ["action.state.y", "divides by zero"]),
    ("not-real", _edit(CAR, Y_ACTION, Y_ACTION + " + sqrt(-1)"), ["action.state.y", "is not real"]),
    ("symbolic-exponent", _edit(CAR, Y_ACTION, Y_ACTION + " + 2**ty"), ["action.state.y", "exponent ty", "not a number"]),
    # issue 10: a real parameter used only inside exp() is solved as P = exp(ty) (here the
    # action is then not the identity at ty = 0); used inside and outside exp() it is refused
    ("exp-of-parameter", _edit(CAR, Y_ACTION, "y: cos(theta)*y - sin(theta)*z + exp(ty)"),
     [f"bad.yaml:{Y_LINE}: action.state.y: the action at the identity (exp(ty)=1, tz=0, theta=0) is not the "
      "identity: y becomes y + 1"]),
    ("exp-of-parameter-and-parameter", _edit(CAR, Y_ACTION, Y_ACTION + " + exp(ty) - 1"),
     [f"bad.yaml:{Y_LINE}: action.state.y: exp(ty) in", "not a rational function of the group parameters"]),
    ("exp-of-parameter-times-state", _edit(CAR, Y_ACTION, "y: cos(theta)*exp(ty*z)*y - sin(theta)*z"),
     [f"bad.yaml:{Y_LINE}: action.state.y: exp(ty*z) in", "not a rational function of the group parameters"]),
    ("cosh-of-angle", _edit(CAR, Y_ACTION, "y: cosh(theta)*y - sin(theta)*z + ty"),
     [f"bad.yaml:{Y_LINE}: action.state.y: angle parameter(s) theta must appear only inside cos() and sin()"]),
    ("cosh-of-parameter-and-parameter", _edit(CAR, Y_ACTION, "y: cosh(ty)*y - sin(theta)*z + ty"),
     [f"bad.yaml:{Y_LINE}: action.state.y: cosh(ty) in", "not a rational function of the group parameters"]),
    ("log-of-parameter", _edit(CAR, Y_ACTION, Y_ACTION + " + log(1 + tz**2)"),
     ["action.state.y: log(tz**2 + 1) in", "not a rational function of the group parameters"]),
    ("sqrt-of-parameter", _edit(CAR, Y_ACTION, Y_ACTION + " + sqrt(1 + ty**2) - 1"),
     ["action.state.y: sqrt(ty**2 + 1) in", "not a rational function of the group parameters"]),
    ("real-parameter-in-cos", _edit(CAR, Y_ACTION, "y: cos(ty)*y - sin(theta)*z"),
     ["action.state.y: cos(ty) in", "trigonometric function of a parameter that is not an angle"]),
    ("state-not-rational", _edit(CAR, Y_ACTION, Y_ACTION + " + sqrt(h_y**2 + h_z**2) - 1"),
     ["action.state.y: sqrt(h_y**2 + h_z**2) in", "not a rational function of the state"]),
]

# ---- issue 8: mathematical validity (constraints preserved, cross-section point, free action)
CIRCLE = """name: circle
description: a point on the unit circle, translated
state: [c, s, y]
constraints:
  - c**2 + s**2 = 1
group:
  params: [{name: a, kind: real}]
action:
  state: {c: c + a, s: s, y: y + a}
cross_section:
  normalize: {y: 0}
"""
POINT = """name: point
description: SE(2) on one point and a quantity it does not move
state: [x, y, w]
group:
  params: [{name: tx, kind: real}, {name: ty, kind: real}, {name: theta, kind: angle}]
action:
  state: {x: cos(theta)*x - sin(theta)*y + tx, y: sin(theta)*x + cos(theta)*y + ty, w: w}
cross_section:
  normalize: {x: 0, y: 0, w: 0}
"""
VALIDITY = [
    ("constraint-not-preserved", CIRCLE,
     [f"bad.yaml:{_line(CIRCLE, 'c**2')}: constraints.0: the action does not preserve the constraint c**2 + s**2 - 1 = 0",
      "at x = (", "instead of 0"]),
    ("cross-section-violates-constraint", _edit(CAR, "h_y: 1, h_z: 0}", "h_y: 2, h_z: 0}"),
     ["cross_section.normalize: the cross-section point (h_y = 2, h_z = 0) does not satisfy constraint 0"]),
    ("not-effective", _edit(_edit(_edit(CAR, "{name: theta, kind: angle}", "{name: theta, kind: angle}\n    - {name: b, kind: real}"),
                                  Y_ACTION, Y_ACTION + " + b"), "h_y: 1, h_z: 0}", "h_y: 1, h_z: 0, v_y: 0}"),
     ["action.state", "not effective", "ty = ", "b = ", "stabiliser"]),
    ("not-free", POINT, ["action.state", "not free", "stabiliser of a generic state is non-trivial", "at x = (x = "]),
]

# ---- issue 8: composite specs (null or non-text block entries, cycles, renaming collisions)
BLOCKS = "name: p\ndescription: d\nblocks:\n"
BLOCK_CASES = [
    ("block-null-name", BLOCKS + "  - {name: a, spec: car.yaml}\n  - {name: null, spec: car.yaml}\n",
     ["bad.yaml:5: blocks.1.name: the block has no name"]),
    ("block-null-spec", BLOCKS + "  - {name: a, spec: car.yaml}\n  - {name: b, spec: null}\n",
     ["bad.yaml:5: blocks.1.spec: expected the path of a spec file as text, got nothing (null)"]),
    ("block-group-list", BLOCKS + "  - {name: a, spec: car.yaml}\n  - {name: b, spec: car.yaml, group: [a]}\n",
     ["bad.yaml:5: blocks.1.group: expected the name of an earlier block as text, got list"]),
    ("block-renaming-collision", BLOCKS + "  - {name: a, spec: car.yaml}\n  - {name: a_v, spec: car.yaml}\n",
     ["blocks.1.name: block 'a_v' state 'y' and block 'a' state 'v_y' would both be named 'a_v_y'"]),
    ("block-cycle", BLOCKS + "  - {name: a, spec: bad.yaml}\n", ["blocks.0.spec", "includes itself"]),
    ("block-is-a-folder", BLOCKS + "  - {name: a, spec: sub}\n", ["sub: is a folder"]),
    ("block-is-a-pipe", BLOCKS + "  - {name: a, spec: pipe.yaml}\n", ["pipe.yaml: is not a regular file"]),
    ("block-is-dev-zero", BLOCKS + "  - {name: a, spec: /dev/zero}\n", ["is not a regular file"]),
]

# ---- issue 10: the quaternion kind (SO(3) as unit quaternions)
ATTITUDE = (ROOT / "specs" / "attitude.yaml").read_text()
POSE = (ROOT / "specs" / "pose.yaml").read_text()
TWO_VECTORS = """name: two_vectors
description: SO(3) on two vectors, the Gram-Schmidt frame (equations quadratic in q).
state: [ax, ay, az, bx, by, bz]
group:
  params:
    - {name: q, kind: quaternion}
action:
  state:
    ax: (1 - 2*(q_y**2 + q_z**2))*ax + 2*(q_x*q_y - q_w*q_z)*ay + 2*(q_x*q_z + q_w*q_y)*az
    ay: 2*(q_x*q_y + q_w*q_z)*ax + (1 - 2*(q_x**2 + q_z**2))*ay + 2*(q_y*q_z - q_w*q_x)*az
    az: 2*(q_x*q_z - q_w*q_y)*ax + 2*(q_y*q_z + q_w*q_x)*ay + (1 - 2*(q_x**2 + q_y**2))*az
    bx: (1 - 2*(q_y**2 + q_z**2))*bx + 2*(q_x*q_y - q_w*q_z)*by + 2*(q_x*q_z + q_w*q_y)*bz
    by: 2*(q_x*q_y + q_w*q_z)*bx + (1 - 2*(q_x**2 + q_z**2))*by + 2*(q_y*q_z - q_w*q_x)*bz
    bz: 2*(q_x*q_z - q_w*q_y)*bx + 2*(q_y*q_z + q_w*q_x)*by + (1 - 2*(q_x**2 + q_y**2))*bz
cross_section:
  normalize: {ay: 0, az: 0, bz: 0}
  where: [ax > 0, by > 0]
"""
QUATERNION = [
    ("quaternion-state-kind", _edit(ATTITUDE, "{name: p, kind: quaternion}", "{name: p, kind: matrix}"),
     [f"bad.yaml:{_line(ATTITUDE, '{name: p, kind')}: state.0.kind: unknown state kind 'matrix'"]),
    ("quaternion-without-name", _edit(ATTITUDE, "{name: q, kind: quaternion}", "{kind: quaternion}"),
     ["group.params.0", "missing key 'name'"]),
    ("quaternion-component-clash", _edit(ATTITUDE, "  - {name: p, kind: quaternion}\n", "  - {name: p, kind: quaternion}\n  - q_x\n")
     .replace("p_z: q_w*p_z", "q_x: q_x\n    p_z: q_w*p_z"),
     ["group.params.0.name", "'q_x' is already used as a state name"]),
    ("quaternion-law-stated", _edit(POSE, "  law:", "  law:\n    q_w: q_w_1*q_w_2"),
     ["group.law.q_w", "quaternion product) is built in"]),
    ("quaternion-too-few-normalized", _edit(ATTITUDE, "{p_w: 1, p_x: 0, p_y: 0, p_z: 0}", "{p_x: 0, p_y: 0}"),
     ["cross_section.normalize", "dimension 3", "expected at least 3"]),
    # SO(3) alone on vectors is solved (the Gram-Schmidt frame, tests/test_rotations.py); these
    # are the cross-sections it cannot solve, each refused with what it expects.
    ("gram-schmidt-no-where", TWO_VECTORS.replace("  where: [ax > 0, by > 0]\n", ""),
     ["cross_section", "4 solutions; expected one", "cross_section.where", "u_x > 0 and v_y > 0"]),
    ("gram-schmidt-one-where", TWO_VECTORS.replace("[ax > 0, by > 0]", "[ax > 0]"),
     ["cross_section.where", "do not pick one solution", "2 solutions satisfy them everywhere"]),
    ("gram-schmidt-nonzero-value", TWO_VECTORS.replace("{ay: 0, az: 0, bz: 0}", "{ay: 0, az: 0, bz: 1}"),
     [f"bad.yaml:{_line(TWO_VECTORS, 'normalize:')}: cross_section.normalize", "Gram-Schmidt shape only",
      "a term free of the rotation", "normalized to 0"]),
    ("gram-schmidt-three-rows", TWO_VECTORS.replace("{ay: 0, az: 0, bz: 0}", "{ax: 0, by: 0, az: 0}"),
     ["cross_section.normalize", "expected three equations: two components of one rotated vector and one of another",
      "1 on row x, 1 on row y, 1 on row z"]),
    # action.rotate, the shorthand for R(q) v and q * p
    ("rotate-not-a-list", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate: {by: q}\n"),
     ["action.rotate", "expected a list of {by: <quaternion parameter>, vector: [a, b, c]}"]),
    ("rotate-by-not-a-quaternion", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate:\n    - {by: p, vector: [ax, ay, az]}\n"),
     ["action.rotate.0.by", "'p' is not a quaternion group parameter; expected one of: q"]),
    ("rotate-two-names", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate:\n    - {by: q, vector: [ax, ay]}\n"),
     ["action.rotate.0.vector", "expected three component names [a, b, c]"]),
    ("rotate-given-twice", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate:\n    - {by: q, vector: [ax, ay, az]}\n"),
     ["action.rotate.0", "'ax' is moved here and also under action.state; expected one of the two"]),
    ("rotate-not-a-quaternion-state", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate:\n    - {by: q, quaternion: a}\n"),
     ["action.rotate.0.quaternion", "'a' is not a quaternion-valued state"]),
    ("rotate-both", _edit(TWO_VECTORS, "action:\n", "action:\n  rotate:\n    - {by: q, quaternion: a, vector: [ax, ay, az]}\n"),
     ["action.rotate.0", "expected exactly one of vector: [a, b, c] and quaternion: <name>"]),
    ("quaternion-quadratic-frame-with-translation", _edit(POSE, "normalize: {p_w: 1, p_x: 0, p_y: 0, p_z: 0, x: 0, y: 0, z: 0}",
                                                          "normalize: {x: 0, y: 0, z: 0, v_x: 0, v_y: 0, v_z: 0}"),
     ["cross_section.normalize", "quadratic in q", "only when q is the group's only parameter",
      "quaternion-valued state"]),
]
ZYX = ["cos(a)*cos(b)*{x} + (sin(b)*sin(c)*cos(a) - sin(a)*cos(c))*{y} + (sin(a)*sin(c) + sin(b)*cos(a)*cos(c))*{z}",
       "sin(a)*cos(b)*{x} + (sin(a)*sin(b)*sin(c) + cos(a)*cos(c))*{y} + (sin(a)*sin(b)*cos(c) - sin(c)*cos(a))*{z}",
       "-sin(b)*{x} + sin(c)*cos(b)*{y} + cos(b)*cos(c)*{z}"]
ZYZ = ["(cos(a)*cos(b)*cos(c) - sin(a)*sin(c))*{x} - (sin(a)*cos(c) + sin(c)*cos(a)*cos(b))*{y} + sin(b)*cos(a)*{z}",
       "(sin(a)*cos(b)*cos(c) + sin(c)*cos(a))*{x} + (cos(a)*cos(c) - sin(a)*sin(c)*cos(b))*{y} + sin(a)*sin(b)*{z}",
       "-sin(b)*cos(c)*{x} + sin(b)*sin(c)*{y} + cos(b)*{z}"]


def _euler(rows):
    """SO(3) by three angles, R = Rz(a) Ry(b) R?(c) with ``rows`` its rows, on two vectors u, v."""
    action = "".join(f"    {v}{k}: {row.format(x=v + 'x', y=v + 'y', z=v + 'z')}\n"
                     for v in "uv" for k, row in zip("xyz", rows))
    return ("name: euler\ndescription: SO(3) by Euler angles on two vectors.\n"
            "state: [ux, uy, uz, vx, vy, vz]\ngroup:\n  params:\n    - {name: a, kind: angle}\n"
            "    - {name: b, kind: angle}\n    - {name: c, kind: angle}\naction:\n  state:\n" + action +
            "cross_section:\n  normalize: {uy: 0, uz: 0, vz: 0}\n  where: [ux > 0, vy > 0]\n")


# Refused at once (the law's Groebner basis ran for many minutes; ZYZ was called "not effective",
# as its a and c turn about the same axis at the identity), pointing at the quaternion kind.
EULER = [(name, _euler(rows), ["bad.yaml:5: group.params", "angle parameters a and b do not commute",
                               "kind quaternion", "docs/spec.md"]) for name, rows in [("euler-zyx", ZYX),
                                                                                       ("euler-zyz", ZYZ)]]
CASES += LOADER + EXPRESSIONS + VALIDITY + BLOCK_CASES + QUATERNION + EULER


@pytest.mark.parametrize("text,fragments", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_spec_is_refused_cleanly(tmp_path, capsys, text, fragments):
    spec = tmp_path / "bad.yaml"
    if text is not None:
        spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    # What the block cases include: a valid spec, a folder and a named pipe.
    (tmp_path / "car.yaml").write_text(CAR)
    (tmp_path / "sub").mkdir()
    os.mkfifo(tmp_path / "pipe.yaml")
    out = tmp_path / "out"
    out.mkdir()
    sentinel = out / "bad_numpy.py"
    sentinel.write_text("# existing file\n")
    # Run from tmp_path so the file is reported as 'bad.yaml'.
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


# ---- issue 10: angle-valued state components
UNICYCLE_ANGLE = (ROOT / "specs" / "unicycle_angle.yaml").read_text()
THETA = "    theta: theta + alpha"
ANGLE_CASES = [
    ("state-kind-unknown", _edit(UNICYCLE_ANGLE, "{name: theta, kind: angle}", "{name: theta, kind: heading}"),
     [f"bad.yaml:{_line(UNICYCLE_ANGLE, 'state: [')}: state.2.kind: unknown state kind 'heading'"]),
    ("state-entry-no-name", _edit(UNICYCLE_ANGLE, "{name: theta, kind: angle}", "{kind: angle}"),
     ["state.2: missing key 'name'"]),
    ("state-entry-extra-key", _edit(UNICYCLE_ANGLE, "{name: theta, kind: angle}", "{name: theta, kind: angle, unit: rad}"),
     ["state.2.unit: unknown key 'unit'"]),
    ("angle-action-scaled", _edit(UNICYCLE_ANGLE, THETA, "    theta: 2*theta + alpha"),
     [f"bad.yaml:{_line(UNICYCLE_ANGLE, THETA)}: action.state.theta: the action on the angle state theta must be "
      "theta plus a sum of angle parameters", "found alpha + 2*theta"]),
    ("angle-action-state-dependent", _edit(UNICYCLE_ANGLE, THETA, "    theta: theta + alpha + x"),
     ["action.state.theta: the action on the angle state theta must be", "depending on no state"]),
    ("angle-action-real-parameter", _edit(UNICYCLE_ANGLE, THETA, "    theta: theta + tx"),
     ["action.state.theta: the action on the angle state theta must be", "found theta + tx"]),
    ("angle-action-half-turn", _edit(UNICYCLE_ANGLE, THETA, "    theta: theta + alpha/2"),
     ["action.state.theta", "integer coefficients"]),
    ("angle-action-constant", _edit(UNICYCLE_ANGLE, THETA, "    theta: theta + alpha + 1"),
     ["action.state.theta", "found alpha + theta + 1"]),
    ("angle-state-outside-trig", _edit(UNICYCLE_ANGLE, "x: cos(alpha)*x - sin(alpha)*y + tx",
                                       "x: cos(alpha)*x - sin(alpha)*y + tx + theta"),
     ["action.state.x: the angle state(s) theta may appear in the action only inside cos() and sin()"]),
    ("angle-state-in-where", UNICYCLE_ANGLE + "  where:\n    - theta > 0\n",
     ["cross_section.where.0: the angle state(s) theta may appear in a condition only inside cos() and sin()"]),
]


@pytest.mark.parametrize("text,fragments", [c[1:] for c in ANGLE_CASES], ids=[c[0] for c in ANGLE_CASES])
def test_bad_angle_spec_is_refused_cleanly(tmp_path, capsys, text, fragments):
    (tmp_path / "unicycle_angle.yaml").write_text(UNICYCLE_ANGLE)
    test_bad_spec_is_refused_cleanly(tmp_path, capsys, text, fragments)


# ---- issue 10: exp(), cosh(), sinh() of real parameters
EXP_SCALING = (ROOT / "specs" / "exp_scaling.yaml").read_text()
BOOST = (ROOT / "specs" / "boost.yaml").read_text()
EXP_CASES = [
    ("exp-law-wrong", _edit(EXP_SCALING, "  name: (R, +) by exp\n", "  name: (R, +) by exp\n  law: {s: s_1 - s_2}\n"),
     ["group.law", "not a group action", "Counterexample"]),
    ("cosh-is-reserved", _edit(BOOST, "state: [t, x, t2, x2]", "state: [t, x, t2, cosh]"),
     ["state.3", "'cosh' is a reserved word"]),
    ("boost-not-a-boost", _edit(BOOST, "t: cosh(b)*t + sinh(b)*x", "t: cosh(b)*t - sinh(b)*x"),
     ["action.state: the composition phi_{g1}(phi_{g2}(x)) is not phi_h(x) for any h"]),
]


@pytest.mark.parametrize("text,fragments", [c[1:] for c in EXP_CASES], ids=[c[0] for c in EXP_CASES])
def test_bad_exponential_spec_is_refused_cleanly(tmp_path, capsys, text, fragments):
    test_bad_spec_is_refused_cleanly(tmp_path, capsys, text, fragments)


def test_commuting_rotations_are_not_refused(tmp_path):
    """Several angles on the same components pass the rotation check when their rotations commute
    (a chain of two links: the second link turns by a1 + a2), and the law is the sum of angles."""
    import cartan

    spec = tmp_path / "chain.yaml"
    spec.write_text("""name: chain
description: two links, the second turned by both joints.
state: [c1, s1, c2, s2]
constraints: [c1**2 + s1**2 = 1, c2**2 + s2**2 = 1]
group:
  params: [{name: a1, kind: angle}, {name: a2, kind: angle}]
action:
  state:
    c1: cos(a1)*c1 - sin(a1)*s1
    s1: sin(a1)*c1 + cos(a1)*s1
    c2: cos(a1 + a2)*c2 - sin(a1 + a2)*s2
    s2: sin(a1 + a2)*c2 + cos(a1 + a2)*s2
cross_section:
  normalize: {c1: 1, s1: 0, c2: 1, s2: 0}
""")
    derivation = cartan.derive(spec)
    assert derivation.param_names == ("a1", "a2")
    assert [str(e) for e in derivation.frame.law] == ["a1_1 + a1_2", "a2_1 + a2_2"]
