"""Numbers in a spec give exactly the numbers they say, or a clear refusal (issue 21, item 2).

Each refusal is a spec run through ``cartan derive`` (exit status 2, a line naming the file,
the line, the key and what is expected, nothing written); next to it, a correct spec that
differs only in the number derives, with the numbers checked against the hand-derived frame.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import sympy as sp

import cartan
import cli

PLANE = """\
name: plane
description: Translations of the plane; the cross-section puts the point at (0, VALUE).
state: [x, y]
group:
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
action:
  state:
    x: x + tx
    y: y + ty
cross_section:
  normalize: {x: 0, y: VALUE}
"""
SCALING = """\
name: scaling
description: A scaling acting on x and, to the fourth power, on y.
state: [x, y]
group:
  params:
    - {name: a, kind: positive}
action:
  state: {x: a*x, y: a**4*y}
cross_section:
  normalize: {x: VALUE}
"""
LAW = """\
name: law
description: Translations of the plane with their law stated.
state: [x, y]
group:
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
  law:
    tx: LAW
    ty: ty_1 + ty_2
action:
  state: {x: x + tx, y: y + ty}
cross_section:
  normalize: {x: 0, y: 0}
"""


def _line(text, fragment):
    return next(i for i, line in enumerate(text.splitlines(), 1) if fragment in line)


def plane(value):
    return PLANE.replace("VALUE", value)


NORMALIZE = _line(PLANE, "normalize:")
ACTION_X = _line(PLANE, "    x: x + tx")

# (id, spec text, fragments expected on stderr)
REFUSED = [
    # a decimal's exponent form is bounded like its digits (1e-400 was read as 0)
    ("tiny-exponent-yaml-number", plane("1e-400"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: '1e-400' is 1*10**-400, more than 100 digits as a fraction",
      "expected numbers of at most 100 digits"]),
    ("tiny-exponent-in-expression", plane("'2*1e-400'"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: '1e-400' is 1*10**-400, more than 100 digits"]),
    ("huge-exponent", plane("1.5e400"), [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: '1.5e400' is 15*10**399"]),
    ("exponent-of-many-digits", plane("1e-99999999999999999"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: '1e-99999999999999999' has an exponent of more than 12 digits"]),
    # every constant after folding, function values included (exp(1000) made gamma inf)
    ("exp-overflow", plane("exp(1000)"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: 'exp(1000)' holds the constant 'exp(1000)', of size "
      "1.97e+434; expected constants that are 0 or of size between 1e-100 and 1e100"]),
    ("exp-underflow", plane("exp(-1000)"), ["cross_section.normalize.y", "'exp(-1000)', of size 5.08e-435"]),
    # cosh(1000) - sinh(1000) = exp(-1000) made gamma NaN everywhere
    ("cancelling-functions", PLANE.replace("x: x + tx", "x: x + (cosh(1000) - sinh(1000))*tx").replace("VALUE", "0"),
     [f"bad.yaml:{ACTION_X}: action.state.x: 'x + (cosh(1000) - sinh(1000))*tx' holds the constant 'cosh(1000)', "
      "of size 9.85e+433"]),
    ("constant-that-cancels", plane("cosh(1)**2 - sinh(1)**2 - 1"),
     ["cross_section.normalize.y", "cannot be evaluated to 15 significant digits", "write it simplified"]),
    ("folded-product", plane("10**60*10**60"), ["cross_section.normalize.y", "folds to a number with more than 100 digits"]),
    # a frame whose constants overflow float64 (10**99 normalized under a**4: 10**396 in rho)
    ("frame-overflows-float64", SCALING.replace("VALUE", "1e99"),
     [f"bad.yaml:{_line(SCALING, 'cross_section:')}: cross_section: the derived frame holds the constant 1.00e+396, "
      "larger than float64 holds (1.8e+308)", "(in rho: 1.0e+396*y/x**4)", "expected a frame computable in float64"]),
    # YAML 1.1 integers: 017 was read as 15, 1:30 as 90
    ("yaml11-octal", plane("017"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: 017 has a leading zero: YAML 1.1 reads it as the octal "
      "number 15, YAML 1.2 as 17; write 17, or 0o17 for the octal number"]),
    ("yaml11-leading-zero", plane("019"), [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: 019 has a leading zero",
                                           "write 19"]),
    ("yaml11-sexagesimal", plane("1:30"),
     [f"bad.yaml:{NORMALIZE}: cross_section.normalize.y: 1:30 is a base-60 number in YAML 1.1 and the text '1:30' in "
      "YAML 1.2; write the number in decimal"]),
    # a declared law with a tiny wrong term: the symbolic difference is a counterexample
    ("law-with-tiny-term", LAW.replace("LAW", "tx_1 + tx_2 + tx_1**20/10**30"),
     [f"bad.yaml:{_line(LAW, '  law:')}: group.law: the action is not a group action under its composition law "
      "(as given in group.law): phi_g1(phi_g2(x)) - phi_(g1*g2)(x) is -tx_1**20/1000000000000000000000000000000 in "
      "component x, which is not 0 on the constraint set", "Counterexample: x = (", "Fix group.law"]),
]


@pytest.mark.parametrize("text,fragments", [c[1:] for c in REFUSED], ids=[c[0] for c in REFUSED])
def test_bad_number_is_refused_cleanly(tmp_path, capsys, monkeypatch, text, fragments):
    (tmp_path / "bad.yaml").write_text(text)
    monkeypatch.chdir(tmp_path)
    code = cli.main(["derive", "bad.yaml", "-o", "out"])
    err = capsys.readouterr().err
    assert code == 2, err
    for fragment in fragments:
        assert fragment in err, f"expected {fragment!r} in:\n{err}"
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def _numpy(d):
    """The derivation's generated numpy module, as a namespace."""
    module = {}
    exec(next(text for file, text in d.sources(("numpy",)).items() if file.endswith("_numpy.py")), module)
    return module


def _derive(tmp_path, text, name="good.yaml"):
    (tmp_path / name).write_text(text)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        return cartan.derive(name)
    finally:
        os.chdir(cwd)


x, y = sp.symbols("x y", real=True)


@pytest.mark.parametrize("value,expected", [
    # exactly 1 (a binary float gave gamma = (-x, 1098765432111 - y))
    ("'1.00000000000000000001*10**20 - 10**20'", sp.Integer(1)),
    ("1.00000000000000000001", sp.Rational(10**20 + 1, 10**20)),  # a YAML float keeps its digits
    ("0.1", sp.Rational(1, 10)),
    ("1.5e-3", sp.Rational(3, 2000)),
    ("1e-100", sp.Rational(1, 10**100)),  # at the limit: 100 digits
    ("exp(2)", sp.exp(2)),
    ("17", sp.Integer(17)),
    ("0o17", sp.Integer(15)),
    ("0x1F", sp.Integer(31)),
    ("90", sp.Integer(90)),
    ("'1_000.5'", sp.Rational(2001, 2)),
])
def test_nearby_numbers_derive_exactly(tmp_path, value, expected):
    """The cross-section point (0, v): gamma = (-x, v - y), v exactly as written."""
    d = _derive(tmp_path, plane(value))
    assert d.frame.gamma == (-x, expected - y)
    module = _numpy(d)  # the generated code's number
    got = module["gamma"](np.array([[0.5, 0.25]]))[0]
    assert got[0] == -0.5 and abs(got[1] - (float(expected) - 0.25)) <= 1e-15 * (1 + abs(float(expected)))


def test_yaml_1_2_words_are_text(tmp_path):
    """YAML 1.1 reads on, off, yes and no as booleans; a spec reads them as the names they are."""
    text = PLANE.replace("[x, y]", "[on, y]").replace("x: x + tx", "on: on + tx").replace("{x: 0,", "{on: 0,")
    d = _derive(tmp_path, text.replace("VALUE", "0"))
    assert d.system.state_names == ("on", "y")


def test_scaling_within_float64_derives_with_its_constant(tmp_path):
    """x normalized to 1e9 under (a x, a**4 y): gamma = 1e9/x, rho = 1e36 y/x**4, in float64."""
    d = _derive(tmp_path, SCALING.replace("VALUE", "1e9"))
    assert d.frame.gamma == (sp.Integer(10**9) / x,)
    assert sp.simplify(d.frame.rho[0] - sp.Integer(10**36) * y / x**4) == 0
    module = _numpy(d)
    rho = module["rho"](np.array([[2.0, 3.0]]))[0, 0]
    assert abs(rho - 3e36 / 16) <= 1e-15 * 3e36 / 16


def test_correct_law_is_accepted_and_composes(tmp_path):
    d = _derive(tmp_path, LAW.replace("LAW", "tx_1 + tx_2"))
    assert d.frame.law_source == "spec"
    module = _numpy(d)
    assert module["compose"](np.array([100.0, 0.0]), np.array([0.0, 0.0])).tolist() == [100.0, 0.0]
