"""cartan.harness.metrics and the group helpers of cartan.nn, against hand-derived truth.

A tiny linear system x' = a x + B u with a known model (exact, or with a known constant bias)
gives the one-step, per-component and rollout errors in closed form; the rollout is also
compared with a hand-written loop over starts. The NLL is checked against
torch.distributions.MultivariateNormal. group_scale, the per-parameter sample_group and
transform_batch are checked on the car (hand-written gamma and kinematics).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from cartan import nn as cnn
from cartan.harness import metrics
from conftest import load_generated

A = 0.9  # x' = A x + B u, state (2,), control (1,)
B = np.array([0.5, -1.0])


class LinearModel(nn.Module):
    """A known model: delta = (A - 1) x + B u + bias (what metrics needs: forward, in_mean)."""

    def __init__(self, bias=(0.0, 0.0)):
        super().__init__()
        self.register_buffer("in_mean", torch.zeros(3, dtype=torch.float64))
        self.bias = torch.tensor(bias, dtype=torch.float64)

    def forward(self, x, u):
        return (A - 1) * x + u * torch.as_tensor(B) + self.bias


def episodes(lengths, seed=0):
    """Rows of consecutive episodes of the linear system (x, u, x_next, episode)."""
    rng = np.random.default_rng(seed)
    xs, us, xns, eps = [], [], [], []
    for e, n in enumerate(lengths):
        x = rng.normal(size=2)
        for _ in range(n):
            u = rng.uniform(-1, 1, size=1)
            xn = A * x + B * u[0]
            xs.append(x), us.append(u), xns.append(xn), eps.append(e)
            x = xn
    return np.array(xs), np.array(us), np.array(xns), np.array(eps)


def hand_rollout(model, x, u, x_next, episode, h):
    """A plain loop over every start of every episode (independent of metrics)."""
    errs = []
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        for i in range(len(rows) - h + 1):
            s = torch.as_tensor(x[rows[i]])
            for k in range(h):
                s = s + model(s, torch.as_tensor(u[rows[i + k]]))
            errs.append(float(((s.numpy() - x_next[rows[i + h - 1]]) ** 2).sum()))
    return float(np.mean(errs)) if errs else math.nan


def test_one_step_and_per_component_errors():
    x, u, xn, _ = episodes([30, 20])
    assert metrics.one_step_error(LinearModel(), x, u, xn) < 1e-28
    bias = (0.1, -0.3)
    model = LinearModel(bias)
    np.testing.assert_allclose(metrics.per_component_error(model, x, u, xn), [0.01, 0.09], rtol=1e-10)
    assert metrics.one_step_error(model, x, u, xn) == pytest.approx(0.1, rel=1e-10)
    with pytest.raises(ValueError, match="no transitions"):
        metrics.one_step_error(model, x[:0], u[:0], xn[:0])


def test_rollout_error_exact_biased_and_by_a_loop():
    lengths = [30, 12, 4, 26]
    x, u, xn, ep = episodes(lengths)
    exact = metrics.rollout_error(LinearModel(), x, u, xn, ep, horizons=(1, 5, 10, 25))
    assert max(exact.values()) < 1e-26, exact
    b = np.array([0.1, -0.3])
    model = LinearModel(tuple(b))
    got = metrics.rollout_error(model, x, u, xn, ep, horizons=(1, 5, 10, 25, 31))
    for h in (1, 5, 10, 25):
        # error after h steps: sum_{k<h} A^k b, the same from every start
        e = b * (1 - A ** h) / (1 - A)
        assert got[h] == pytest.approx(float((e ** 2).sum()), rel=1e-9), h
    assert math.isnan(got[31])  # no episode has 31 steps
    # a model whose error depends on the state: against a loop over starts
    def curved(x_, u_):
        return (A - 1) * x_ + u_ * torch.as_tensor(B) + 0.05 * torch.sin(3 * x_)

    curved.in_mean = torch.zeros(3, dtype=torch.float64)
    got = metrics.rollout_error(curved, x, u, xn, ep, horizons=(5, 10, 25))
    for h in (5, 10, 25):
        assert got[h] == pytest.approx(hand_rollout(curved, x, u, xn, ep, h), rel=1e-12), h


def test_rollout_error_row_order_and_breaks():
    """Episodes interleaved in the table give the same result; a row whose x is not its
    predecessor's x_next starts a new run (no rollout across the gap)."""
    x, u, xn, ep = episodes([15, 15])
    b = (0.2, 0.0)
    model = LinearModel(b)
    ref = metrics.rollout_error(model, x, u, xn, ep, horizons=(5, 15))
    order = np.argsort(np.tile(np.arange(15), 2), kind="stable")  # rows of the two alternate
    shuffled = metrics.rollout_error(model, x[order], u[order], xn[order], ep[order], horizons=(5, 15))
    assert shuffled == pytest.approx(ref, rel=1e-12)
    # drop row 7 of episode 0: its run splits into 7 and 7 rows, so only episode 1 reaches 15
    keep = np.arange(30) != 7
    broken = metrics.rollout_error(model, x[keep], u[keep], xn[keep], ep[keep], horizons=(7, 8, 15))
    e15 = 0.2 * (1 - A ** 15) / (1 - A)
    assert broken[15] == pytest.approx(e15 ** 2, rel=1e-9)
    e7 = 0.2 * (1 - A ** 7) / (1 - A)
    assert broken[7] == pytest.approx(e7 ** 2, rel=1e-9)  # 1 + 1 + 9 starts, all the same error
    # max_starts: evenly spaced subset (the error is the same from every start here)
    sub = metrics.rollout_error(model, x, u, xn, ep, horizons=(5,), max_starts=3)
    assert sub[5] == pytest.approx(ref[5], rel=1e-12)
    # x_next left out: targets from the next row of the episode (its last transition unused)
    short = metrics.rollout_error(model, x, u, ep, horizons=(5, 14, 15))
    assert short[5] == pytest.approx(ref[5], rel=1e-12) and math.isnan(short[15])
    assert short[14] == pytest.approx(((0.2 * (1 - A ** 14) / (1 - A)) ** 2), rel=1e-9)
    with pytest.raises(ValueError, match="no 1-D episode array"):
        metrics.rollout_error(model, x, u, xn, horizons=(5,))
    with pytest.raises(ValueError, match="horizons must be positive"):
        metrics.rollout_error(model, x, u, xn, ep, horizons=(0,))


def test_gaussian_nll_against_torch_distributions():
    data_rng = np.random.default_rng(4)
    x = data_rng.normal(size=(300, 3))
    u = data_rng.uniform(-1, 1, size=(300, 1))
    xn = x + 0.3 * np.tanh(x[:, [1, 2, 0]] + u) + 0.05 * data_rng.normal(size=x.shape)
    model = cnn.ProbabilisticEnsemble(3, 1, 1, 16, generator=torch.Generator().manual_seed(0)).double()
    model.fit_normalization(x, u, xn)
    got = metrics.gaussian_nll(model, x, u, xn)
    xt, ut, xnt = (torch.as_tensor(a) for a in (x, u, xn))
    with torch.no_grad():
        mean, cov = model.predict_distribution(xt, ut)
        ref = -torch.distributions.MultivariateNormal(mean, covariance_matrix=cov).log_prob(xnt - xt).mean()
    assert got == pytest.approx(float(ref), rel=1e-8)
    with pytest.raises(ValueError, match="PlainDynamics has no predict_distribution"):
        metrics.gaussian_nll(cnn.PlainDynamics(3, 1, 1, 4), x, u, xn)


def car_states(rng, n, spread=20.0):
    x = rng.normal(size=(n, 6))
    x[:, :2] *= spread
    a = rng.uniform(-np.pi, np.pi, n)
    x[:, 4], x[:, 5] = np.cos(a), np.sin(a)
    return x


def test_group_scale_on_the_car():
    car = load_generated("car", "torch")
    x = car_states(np.random.default_rng(0), 2000)
    # gamma(x) by hand: ty = -(h_y y + h_z z), tz = h_z y - h_y z, theta = atan2(-h_z, h_y)
    ty = -(x[:, 4] * x[:, 0] + x[:, 5] * x[:, 1])
    tz = x[:, 5] * x[:, 0] - x[:, 4] * x[:, 1]
    scale = cnn.group_scale(car, x)
    assert scale.shape == (3,) and scale.dtype == torch.float64
    np.testing.assert_allclose(scale.numpy(), [ty.std(), tz.std(), 1.0], rtol=1e-12)
    assert 15 < float(scale[0]) < 25  # about the spread of the positions
    # rows on the singular set (h = 0: gamma NaN) are ignored
    bad = x.copy()
    bad[:10, 4:] = 0.0
    np.testing.assert_allclose(cnn.group_scale(car, bad).numpy(),
                               [ty[10:].std(), tz[10:].std(), 1.0], rtol=1e-12)


def test_sample_group_per_parameter_scale():
    car = load_generated("car", "torch")
    g = cnn.sample_group(car, 20000, torch.Generator().manual_seed(0), scale=torch.tensor([0.5, 30.0, 1.0]))
    assert abs(float(g[:, 0].std()) / 0.5 - 1) < 0.03 and abs(float(g[:, 1].std()) / 30.0 - 1) < 0.03
    assert float(g[:, 2].abs().max()) <= math.pi and float(g[:, 2].std()) == pytest.approx(math.pi / math.sqrt(3), rel=0.03)
    g0 = cnn.sample_group(car, 100, torch.Generator().manual_seed(0), scale=[0.0, 0.0, 7.0])
    assert float(g0[:, :2].abs().max()) == 0.0  # scale 0 keeps a real parameter at the identity
    with pytest.raises(ValueError, match="one per parameter ty, tz, theta"):
        cnn.sample_group(car, 10, torch.Generator(), scale=[1.0, 2.0])


def car_step(x, u, dt=0.1):
    """The paper's kinematic car (Example 1), written by hand: speed along the heading."""
    y, z, vy, vz, hy, hz = x.T
    speed = hy * vy + hz * vz
    theta = np.arctan2(hz, hy) + speed * np.tan(u[:, 1]) * dt
    speed = speed + u[:, 0] * dt
    h = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    p = np.stack([y, z], axis=1) + speed[:, None] * h * dt
    return np.concatenate([p, speed[:, None] * h, h], axis=1)


def test_transform_batch_gives_valid_transitions_of_a_symmetric_system():
    car = load_generated("car", "torch")
    rng = np.random.default_rng(1)
    x = car_states(rng, 200)
    x[:, 2:4] = rng.uniform(0.5, 2, size=(200, 1)) * x[:, 4:6]  # velocity along the heading
    u = rng.uniform(-1, 1, size=(200, 2))
    xn = car_step(x, u)
    g = cnn.sample_group(car, 200, torch.Generator().manual_seed(2), scale=cnn.group_scale(car, x))
    gx, gu, gxn = cnn.transform_batch(car, g, x, u, xn)
    assert gx.dtype == torch.float64 and gx.shape == (200, 6) and gu.shape == (200, 2)
    np.testing.assert_allclose(gxn.numpy(), car_step(gx.numpy(), gu.numpy()), atol=1e-10)
    assert float(np.abs(gx.numpy() - x).max()) > 1.0  # it moved them


def test_equivariance_errors_in_range_and_wide():
    car = load_generated("car", "torch")
    rng = np.random.default_rng(2)
    x = car_states(rng, 300, spread=0.05)  # positions well inside 1: scale 1.0 is wide
    u = rng.uniform(-1, 1, size=(300, 2))
    xn = x + 0.1 * np.tanh(x @ rng.normal(size=(6, 6)) + u @ rng.normal(size=(2, 6)))
    base = cnn.ProbabilisticEnsemble(6, 2, 1, 16, generator=torch.Generator().manual_seed(0)).double()
    base.fit_normalization(x, u, xn)
    sym = cnn.EquivariantEnsemble(car, 1, 16, generator=torch.Generator().manual_seed(0)).double()
    sym.fit_normalization(x, u, xn)
    eb = metrics.equivariance_errors(base, car, x[:100], u[:100], torch.Generator().manual_seed(3), 4)
    es = metrics.equivariance_errors(sym, car, x[:100], u[:100], torch.Generator().manual_seed(3), 4)
    assert set(eb) == {"in_range", "wide"} and set(eb["wide"]) == {"mean", "max", "relative"}
    assert es["in_range"]["max"] < 1e-12 and es["wide"]["max"] < 1e-12
    assert eb["in_range"]["mean"] > 1e-4
    assert eb["wide"]["mean"] > 3 * eb["in_range"]["mean"]  # translations 20x the data's
    gen = torch.Generator().manual_seed(3)
    direct = cnn.equivariance_error(base, car, x[:100], u[:100], gen, 4, scale=cnn.group_scale(car, x[:100]))
    assert direct == eb["in_range"]


def test_covariance_equivariance_error():
    car = load_generated("car", "torch")
    rng = np.random.default_rng(6)
    x = car_states(rng, 200, spread=2.0)
    u = rng.uniform(-1, 1, size=(200, 2))
    xn = x + 0.1 * np.tanh(x @ rng.normal(size=(6, 6)) + u @ rng.normal(size=(2, 6)))
    errs = {}
    for name, model in (("base", cnn.ProbabilisticEnsemble(6, 2, 1, 16, generator=torch.Generator().manual_seed(0))),
                        ("sym", cnn.EquivariantEnsemble(car, 1, 16, generator=torch.Generator().manual_seed(0)))):
        model = model.double().fit_normalization(x, u, xn)
        errs[name] = metrics.covariance_equivariance_error(model, car, x[:50], u[:50],
                                                           torch.Generator().manual_seed(1), 3)
    assert errs["sym"]["max"] < 1e-12, errs
    assert errs["base"]["mean"] > 1e-2, errs
    # the Jacobian of phi_g used there, against reverse-mode autograd
    g = car.sample_group(4, torch.Generator().manual_seed(2), dtype=torch.float64)
    xt = torch.as_tensor(x[:4])
    d = metrics._phi_jacobian(car, g, xt)
    for b in range(4):
        ref = torch.autograd.functional.jacobian(lambda s: car.phi(g[b], s), xt[b])
        torch.testing.assert_close(d[b], ref, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="has no predict_distribution"):
        metrics.covariance_equivariance_error(cnn.PlainDynamics(6, 2, 1, 4), car, x, u, torch.Generator())
