"""The harness's dynamics models, training loop and metric (cartan.harness.models / train).

Equivariance is checked in float64 on states that satisfy each spec's constraints (unit
heading / cos-sin pairs), built by hand here so the test needs no sympy derivation.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch

from cartan.errors import CartanError
from cartan import load_frame
from cartan.harness.models import (BaselineModel, MLP, SymmetricModel, equivariance_error,
                                   sample_group)
from cartan.harness.train import observation_error, train

from conftest import GEN_DIR

# (stem, index pairs that are (cos, sin) of one angle)
FRAMES = {
    "parking": [(4, 5), (10, 11)],
    "reacher": [(0, 2), (1, 3)],
}


def frame(stem):
    return load_frame(GEN_DIR / f"{stem}_torch.py")


def states(stem, rng, n):
    mod = frame(stem)
    x = rng.normal(size=(n, len(mod.STATE_NAMES)))
    for c, s in FRAMES[stem]:
        a = rng.uniform(-np.pi, np.pi, n)
        x[:, c], x[:, s] = np.cos(a), np.sin(a)
    return x


def synthetic(stem, rng, n):
    """(x, u, x_next) with some smooth, non-trivial next states (not equivariant on purpose)."""
    mod = frame(stem)
    x = states(stem, rng, n)
    u = rng.uniform(-1, 1, size=(n, len(mod.CONTROL_NAMES)))
    k = x.shape[1]
    w = np.random.default_rng(1).normal(size=(k + u.shape[1], k)) * 0.1
    x_next = x + np.tanh(np.concatenate([x, u], axis=1) @ w)
    return x, u, x_next


def make(kind, stem, depth=1, width=32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    mod = frame(stem)
    if kind == "baseline":
        return BaselineModel(len(mod.STATE_NAMES), len(mod.CONTROL_NAMES), depth, width,
                             generator=gen)
    return SymmetricModel(mod, depth, width, generator=gen)


# --------------------------------------------------------------------------------------------


def test_mlp_shapes_and_activation():
    net = MLP(5, 3, 2, 16)
    assert net(torch.zeros(7, 5)).shape == (7, 3)
    assert sum(isinstance(m, torch.nn.SiLU) for m in net.modules()) == 2
    relu = MLP(5, 3, 1, 16, activation="relu")
    assert any(isinstance(m, torch.nn.ReLU) for m in relu.modules())
    with pytest.raises(ValueError):
        MLP(5, 3, 1, 16, activation="nope")


@pytest.mark.parametrize("stem", sorted(FRAMES))
def test_output_shapes(stem):
    rng = np.random.default_rng(0)
    mod = frame(stem)
    n, m, k = len(mod.STATE_NAMES), len(mod.CONTROL_NAMES), len(mod.REDUCED_NAMES)
    x = torch.as_tensor(states(stem, rng, 7), dtype=torch.float32)
    u = torch.zeros(7, m)
    base, sym = make("baseline", stem), make("symmetric", stem)
    assert base.net.in_dim == n + m and base.net.out_dim == n
    assert sym.net.in_dim == k + m and sym.net.out_dim == n
    for model in (base, sym):
        assert model(x, u).shape == (7, n)
        assert model.predict_next(x, u).shape == (7, n)
        # any batch shape
        assert model(x.reshape(7, 1, n), u.reshape(7, 1, m)).shape == (7, 1, n)


def test_symmetric_model_accepts_module_name_path_and_spec(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(GEN_DIR.parent))  # `generated` importable, as in a checkout
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path))
    by_name = SymmetricModel("generated.reacher_torch", 1, 8)
    by_path = SymmetricModel(str(GEN_DIR / "reacher_torch.py"), 1, 8)
    by_spec = SymmetricModel(GEN_DIR.parent / "specs" / "reacher.yaml", 1, 8)
    assert by_name.net.in_dim == by_path.net.in_dim == by_spec.net.in_dim == 8
    assert by_spec.frame.SPEC_SHA256 == by_path.frame.SPEC_SHA256
    with pytest.raises(CartanError):
        SymmetricModel(math, 1, 8)


@pytest.mark.parametrize("kind", ["baseline", "symmetric"])
def test_tiny_overfit(kind):
    rng = np.random.default_rng(0)
    data = synthetic("reacher", rng, 64)
    model = make(kind, "reacher", depth=2, width=64)
    hist = train(model, data, data, updates=400, batch_size=64, lr=3e-3, weight_decay=0.0,
                 eval_every=400, generator=torch.Generator().manual_seed(0))
    assert hist.val_error[-1] < 0.1 * hist.val_error[0], hist.val_error
    assert hist.train_loss[-1] < 0.2


@pytest.mark.parametrize("stem", sorted(FRAMES))
def test_symmetric_model_is_equivariant_baseline_is_not(stem):
    rng = np.random.default_rng(3)
    x, u, xn = synthetic(stem, rng, 200)
    mod = frame(stem)
    errs = {}
    for kind in ("baseline", "symmetric"):
        model = make(kind, stem, depth=2, width=32).double()
        model.fit_normalization(x, u, xn)  # non-trivial statistics
        with torch.no_grad():  # and non-trivial output layer
            for p in model.net.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1),
                                         dtype=p.dtype))
        errs[kind] = equivariance_error(model, mod, x[:64], u[:64],
                                        torch.Generator().manual_seed(0), n_group=6)
    assert errs["symmetric"]["max"] < 1e-10, errs
    assert errs["baseline"]["mean"] > 1e-2, errs


def test_group_sampler_kinds():
    fake = types.ModuleType("fake")
    fake.PARAM_KINDS = ("angle", "real", "positive")
    g = sample_group(fake, 4000, torch.Generator().manual_seed(0), scale=2.0)
    assert g.shape == (4000, 3) and g.dtype == torch.float64
    assert g[:, 0].abs().max() <= math.pi and g[:, 0].abs().max() > 3.0
    assert abs(float(g[:, 1].std()) - 2.0) < 0.15
    assert float(g[:, 2].min()) >= math.exp(-1) - 1e-12 and float(g[:, 2].max()) <= math.e + 1e-12
    fake.PARAM_KINDS = ("real",) + ("quaternion",) * 4  # a unit quaternion: 4 columns, w >= 0
    g = sample_group(fake, 4000, torch.Generator().manual_seed(0), scale=2.0)
    q = g[:, 1:]
    assert g.shape == (4000, 5) and abs(float(g[:, 0].std()) - 2.0) < 0.15
    torch.testing.assert_close(q.norm(dim=1), torch.ones(4000, dtype=torch.float64))
    assert float(q[:, 0].min()) >= 0 and float((q**2).mean(0).sub(0.25).abs().max()) < 0.02


@pytest.mark.parametrize("stem", sorted(FRAMES))
def test_normalization_in_reduced_coordinates(stem):
    rng = np.random.default_rng(5)
    x, u, xn = synthetic(stem, rng, 300)
    mod = frame(stem)
    model = make("symmetric", stem).double()
    model.fit_normalization(x, u, xn)
    xt, ut, xnt = (torch.as_tensor(a) for a in (x, u, xn))
    red, ctl = mod.canonicalize(xt, ut)
    feats = torch.cat([red, ctl], dim=-1)
    target = mod.reduce_delta(xt, xnt - xt)
    torch.testing.assert_close(model.in_mean, feats.mean(0))
    torch.testing.assert_close(model.out_mean, target.mean(0))
    expected_std = target.std(0, unbiased=False)
    expected_std = torch.where(expected_std < 1e-6, torch.ones_like(expected_std), expected_std)
    torch.testing.assert_close(model.out_std, expected_std)
    # the buffers travel with the state dict
    assert {"in_mean", "in_std", "out_mean", "out_std"} <= set(model.state_dict())
    # ... and keep the model equivariant under group moves far outside the training data
    err = equivariance_error(model, mod, x[:50], u[:50], torch.Generator().manual_seed(2),
                             n_group=4, scale=10.0)
    assert err["max"] < 1e-9, err

    # negative control: normalizing the *raw* delta after reconstruct breaks the symmetry
    raw = xnt - xt
    mu, sd = raw.mean(0), raw.std(0, unbiased=False).clamp_min(1e-6)

    class RawNormalized(SymmetricModel):
        def _to_delta(self, x, out):
            return mod.reconstruct(x, out) * sd + mu

    wrong = RawNormalized(mod, 1, 32, generator=torch.Generator().manual_seed(0)).double()
    wrong.fit_normalization(x, u, xn)
    bad = equivariance_error(wrong, mod, x[:50], u[:50], torch.Generator().manual_seed(2), 4)
    assert bad["mean"] > 1e-3, bad


@pytest.mark.parametrize("kind", ["baseline", "symmetric"])
def test_training_is_deterministic(kind):
    rng = np.random.default_rng(0)
    data = synthetic("parking", rng, 300)
    test = synthetic("parking", rng, 100)

    def run(init_seed, batch_seed):
        model = make(kind, "parking", depth=2, width=32, seed=init_seed)
        hist = train(model, data, test, updates=60, batch_size=32, eval_every=20,
                     generator=torch.Generator().manual_seed(batch_seed))
        return model, hist

    m1, h1 = run(0, 0)
    m2, h2 = run(0, 0)
    assert h1.val_error == h2.val_error
    assert math.isnan(h1.train_loss[0]) and h1.train_loss[1:] == h2.train_loss[1:]
    for (k, a), b in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.equal(a, b), k
    m3, h3 = run(1, 0)  # other init
    m4, h4 = run(0, 1)  # other minibatch order
    for other, hist in ((m3, h3), (m4, h4)):
        assert hist.val_error != h1.val_error
        assert not torch.equal(other.net.layers[0].weight, m1.net.layers[0].weight)
    assert h1.updates == [0, 20, 40, 60]


def _subnormals(t: torch.Tensor) -> int:
    return int(((t.abs() < torch.finfo(t.dtype).tiny) & (t != 0)).sum())


@pytest.fixture
def one_thread():
    """The flush-to-zero mode is per thread: keep torch's work on this one."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _subnormal_probe() -> float:
    return float(torch.tensor([1e-40]) * 1.0)  # a float32 subnormal, or 0 when flushed


def test_train_flushes_subnormals_only_when_asked_and_only_while_it_trains(one_thread):
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU has no flush-to-zero mode (torch.set_flush_denormal)")
    rng = np.random.default_rng(0)
    data, val = synthetic("parking", rng, 100), synthetic("parking", rng, 40)

    def probes(**config):
        seen = []
        train(make("baseline", "parking"), data, val, updates=40, eval_every=20,
              callback=lambda step, err: seen.append(_subnormal_probe()), **config)
        return seen

    assert _subnormal_probe() != 0.0
    assert probes(flush_denormals=True) == [0.0, 0.0, 0.0]  # updates 0, 20, 40
    assert _subnormal_probe() != 0.0  # IEEE again on return
    assert all(v != 0.0 for v in probes())  # the default: IEEE arithmetic throughout

    def fail(step, err):
        raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        train(make("baseline", "parking"), data, val, updates=40, eval_every=20, callback=fail,
              flush_denormals=True)
    assert _subnormal_probe() != 0.0  # and on an exception


def test_flushed_subnormal_weights_that_read_a_constant_input_change_no_number(one_thread):
    """Parking's case in small: an input constant in the data normalizes to exactly zero, and
    the weights that read it are subnormal (a long run's weight decay leaves them there). With
    IEEE arithmetic they stay subnormal, flushed they become zero; every validation error,
    training loss and prediction is the same (benchmarks/denormals.py shows that a whole long
    run need not be: there the twins drift apart in rounding after 24,008 updates)."""
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU has no flush-to-zero mode (torch.set_flush_denormal)")
    rng = np.random.default_rng(0)
    data, val = synthetic("parking", rng, 200), synthetic("parking", rng, 50)
    for a in (data[0], data[2], val[0], val[2]):
        a[:, 6:8] = 0.5  # state components 6 and 7 constant (x and x_next)

    def run(flush: bool):
        model = make("baseline", "parking", depth=1, width=16)
        with torch.no_grad():
            model.net.layers[0].weight[:, 6:8] = 1e-40
        hist = train(model, data, val, updates=300, batch_size=32, eval_every=50,
                     generator=torch.Generator().manual_seed(0), flush_denormals=flush)
        return model, hist

    ieee, h_ieee = run(False)
    flushed, h_flushed = run(True)
    assert _subnormals(ieee.net.layers[0].weight) == 2 * 16  # the premise: IEEE kept them
    assert _subnormals(flushed.net.layers[0].weight) == 0
    assert h_ieee.val_error == h_flushed.val_error
    assert h_ieee.train_loss[1:] == h_flushed.train_loss[1:]
    x, u = (torch.as_tensor(a[:20], dtype=torch.float32) for a in val[:2])
    with torch.no_grad():
        assert torch.equal(ieee.predict_next(x, u), flushed.predict_next(x, u))


def test_observation_error_matches_hand_computation():
    rng = np.random.default_rng(0)
    n, m, N = 5, 2, 40
    x, u = rng.normal(size=(N, n)), rng.normal(size=(N, m))
    xn = x + rng.normal(size=(N, n))
    model = BaselineModel(n, m, 1, 8).double()
    c = rng.normal(size=n)
    with torch.no_grad():  # the network outputs 0, so the predicted delta is out_mean = c
        last = model.net.layers[-1]
        last.weight.zero_()
        last.bias.zero_()
        model.out_mean.copy_(torch.as_tensor(c))
    expected = np.mean(np.sum((x + c - xn) ** 2, axis=1))
    assert observation_error(model, x, u, xn) == pytest.approx(expected, rel=1e-12)
    assert observation_error(model, x, u, xn, batch=7) == pytest.approx(expected, rel=1e-12)
    # by hand, one transition
    one = float(np.sum((x[0] + c - xn[0]) ** 2))
    assert observation_error(model, x[:1], u[:1], xn[:1]) == pytest.approx(one, rel=1e-12)
