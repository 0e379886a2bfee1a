"""Every module in generated/ satisfies the frame contract (cartan.contract.Frame), and its
sample_group draws elements of the group: checked against the group axioms through the module's
own phi, compose and inverse on random states."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
import yaml

from cartan import contract
from conftest import BACKENDS, GEN_DIR, derive, load_generated, spec_path, spec_stems

GENERATED = sorted(p.stem.rsplit("_", 1)[0] for p in GEN_DIR.glob("*_numpy.py"))


def test_every_spec_has_generated_modules_and_no_stale_ones():
    assert GENERATED == spec_stems()
    assert sorted(p.stem.rsplit("_", 1)[0] for p in GEN_DIR.glob("*_torch.py")) == GENERATED


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stem", GENERATED)
def test_module_satisfies_the_protocol(stem, backend):
    m = load_generated(stem, backend)
    assert contract.missing(m) == []
    assert isinstance(m, contract.Frame)
    assert m.BACKEND == backend
    assert m.SPEC == f"specs/{stem}.yaml"
    raw = spec_path(stem).read_bytes()
    if "blocks" not in yaml.safe_load(raw):  # an atomic spec: the digest of its bytes
        assert m.SPEC_SHA256 == hashlib.sha256(raw).hexdigest()
    else:
        assert len(m.SPEC_SHA256) == 64 and int(m.SPEC_SHA256, 16) >= 0
    assert set(m.PARAM_KINDS) <= {"real", "angle", "positive", "quaternion"} and len(m.PARAM_KINDS) == len(m.PARAM_NAMES)
    for name in contract.NAMES:
        assert isinstance(getattr(m, name), tuple) and all(isinstance(v, str) for v in getattr(m, name))


def _sample(m, backend, n, seed, **kw):
    if backend == "numpy":
        return m.sample_group(n, np.random.default_rng(seed), **kw)
    return m.sample_group(n, torch.Generator().manual_seed(seed), dtype=torch.float64, **kw).numpy()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stem", GENERATED)
def test_sample_group_distribution(stem, backend):
    m = load_generated(stem, backend)
    r, n = len(m.PARAM_NAMES), 4000
    g = _sample(m, backend, n, 0, scale=3.0)
    assert g.shape == (n, r) and g.dtype == np.float64
    np.testing.assert_array_equal(g, _sample(m, backend, n, 0, scale=3.0))  # seeded: reproducible
    for k, kind in enumerate(m.PARAM_KINDS):
        col = g[:, k]
        if kind == "quaternion" and m.PARAM_NAMES[k].endswith("_w"):
            # unit quaternions uniform on SO(3), sign w >= 0: each component's square has mean
            # 1/4 on the uniform 3-sphere, x, y, z are symmetric about 0; scale does not apply
            q = g[:, k:k + 4]
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-12)
            assert col.min() >= 0 and np.all(np.abs((q**2).mean(axis=0) - 0.25) < 0.02)
            assert np.all(np.abs(q[:, 1:].mean(axis=0)) < 0.03)
        elif kind == "quaternion":
            pass  # checked with its w component
        elif kind == "angle":
            assert col.min() >= -np.pi and col.max() <= np.pi and abs(col.mean()) < 0.15
            assert abs(col.std() - np.pi / np.sqrt(3)) < 0.1
        elif kind == "positive":
            assert col.min() >= np.exp(-1) and col.max() <= np.e
            assert abs(np.log(col).std() - 1 / np.sqrt(3)) < 0.05
        else:
            assert abs(col.mean()) < 0.3 and abs(col.std() - 3.0) < 0.2
    scales = [0.5 + k for k in range(r)]
    g = _sample(m, backend, n, 1, scale=scales)
    for k, kind in enumerate(m.PARAM_KINDS):
        if kind == "real":
            assert abs(g[:, k].std() - scales[k]) < 0.1 * scales[k]
    with pytest.raises(ValueError, match="sample_group: scale must be one number or"):
        _sample(m, backend, 3, 0, scale=[1.0] * (r + 1))


def test_sample_group_defaults():
    m = load_generated("car", "numpy")
    assert m.sample_group(5).shape == (5, 3) and m.sample_group(5).dtype == np.float64
    t = load_generated("car", "torch")
    assert t.sample_group(5).dtype == torch.get_default_dtype()
    assert t.sample_group(5, dtype=torch.float64).shape == (5, 3)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stem", GENERATED)
def test_sampled_elements_satisfy_the_group_axioms(stem, backend):
    m = load_generated(stem, backend)
    n = 200
    x = derive(stem).sample_states(np.random.default_rng(2), n)
    g, h = _sample(m, backend, len(x), 3), _sample(m, backend, len(x), 4)
    to = (lambda a: torch.from_numpy(np.ascontiguousarray(a))) if backend == "torch" else np.asarray

    def f(name, *args):
        return np.asarray(getattr(m, name)(*(to(a) for a in args)))

    tol = 1e-9 * (1 + np.abs(x).max())
    checks = {
        "phi_{g h} = phi_g o phi_h": (f("phi", f("compose", g, h), x), f("phi", g, f("phi", h, x))),
        "g g^-1 acts as the identity": (f("phi", f("compose", g, f("inverse", g)), x), x),
        "phi_{g^-1} o phi_g = id": (f("phi", f("inverse", g), f("phi", g, x)), x),
        "phi_inv = phi of the inverse": (f("phi_inv", g, x), f("phi", f("inverse", g), x)),
    }
    for what, (got, want) in checks.items():
        np.testing.assert_allclose(got, want, rtol=0, atol=tol, err_msg=f"{stem} {backend}: {what}")
