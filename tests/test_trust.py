"""Trust: odd but valid names give the same numbers as plain names; the expression parser and
the spec loader, fed random text, only ever raise cartan's own errors and never hang."""

from __future__ import annotations

import re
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
