"""cartan.nn's probabilistic ensembles, checked against independent truth.

* equivariance of the symmetric ensemble's mean AND covariance under random group elements
  (the generated sampler), with the Jacobian of phi_g taken by torch autograd in the test;
* the mixture moments against a hand computation on 2-member toys (baseline: weights set by
  hand; symmetric, on the car: the rotation by the heading written out by hand);
* the batched members against a per-member loop written here; members' independence;
* the Gaussian NLL loss and its soft log-variance bounds; training decreases it;
* save/load and pickling bit for bit.
"""

from __future__ import annotations

import math
import pickle
import types

import numpy as np
import pytest
import torch
import cartan
from cartan import nn as cnn
from conftest import load_generated

# (stem, index pairs that are (cos, sin) of one heading)
HEADINGS = {"car": [(4, 5)], "parking": [(4, 5), (10, 11)]}


def states(stem, rng, n):
    frame = load_generated(stem, "torch")
    x = rng.normal(size=(n, len(frame.STATE_NAMES))) * 3
    for c, s in HEADINGS[stem]:
        a = rng.uniform(-np.pi, np.pi, n)
        x[:, c], x[:, s] = np.cos(a), np.sin(a)
    return x


def synthetic(stem, rng, n):
    """(x, u, x_next): smooth, non-trivial next states (not equivariant on purpose)."""
    frame = load_generated(stem, "torch")
    x = states(stem, rng, n)
    u = rng.uniform(-1, 1, size=(n, len(frame.CONTROL_NAMES)))
    w = np.random.default_rng(1).normal(size=(x.shape[1] + u.shape[1], x.shape[1])) * 0.1
    return x, u, x + np.tanh(np.concatenate([x, u], axis=1) @ w)


def trained(model, data, steps=30, seed=0):
    """float64, fitted normalization, a few Adam steps on per-member minibatches."""
    model = model.double().fit_normalization(*data)
    z, t = model.prepare(*data)
    opt = torch.optim.Adam(model.parameters_to_train(), lr=1e-2)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, z.shape[0], (model.members, 64), generator=gen)
        loss = model.training_loss(z[idx], t[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


def phi_jacobian(frame, g, x):
    """D[b] = d phi(g[b], x) / d x at x[b], by reverse-mode autograd, one sample at a time."""
    return torch.stack([torch.autograd.functional.jacobian(lambda s: frame.phi(gb, s), xb)
                        for gb, xb in zip(g, x)])


@pytest.mark.parametrize("stem", sorted(HEADINGS))
def test_symmetric_ensemble_mean_and_covariance_are_equivariant(stem):
    frame = load_generated(stem, "torch")
    rng = np.random.default_rng(0)
    data = synthetic(stem, rng, 400)
    model = trained(cnn.EquivariantEnsemble(frame, 2, 32, generator=torch.Generator().manual_seed(0)), data)
    x, u = (torch.as_tensor(a[:40]) for a in data[:2])
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        mean, cov = model.predict_distribution(x, u)
        assert torch.linalg.eigvalsh(cov).min() > 0  # a covariance, positive definite
        worst_mean = worst_cov = 0.0
        for _ in range(3):
            g = frame.sample_group(len(x), gen, scale=5.0, dtype=torch.float64)
            gx, gu = frame.phi(g, x), frame.psi(g, u)
            mean_g, cov_g = model.predict_distribution(gx, gu)
            # mean: F(phi_g x, psi_g u) = phi_g F(x, u), F = x + delta
            expected = frame.phi(g, x + mean)
            worst_mean = max(worst_mean, float((gx + mean_g - expected).abs().max()))
            # covariance: pushed forward by phi_g (its Jacobian at the predicted next state)
            d = phi_jacobian(frame, g, x + mean)
            expected_cov = d @ cov @ d.transpose(-1, -2)
            rel = (cov_g - expected_cov).abs().max() / expected_cov.abs().max()
            worst_cov = max(worst_cov, float(rel))
            # forward is the distribution's mean
            torch.testing.assert_close(model(gx, gu), mean_g, rtol=0, atol=0)
    assert worst_mean < 1e-9 and worst_cov < 1e-9, (worst_mean, worst_cov)


def test_baseline_ensemble_is_not_equivariant():
    """Negative control: the same check fails for the ensemble on concat(x, u)."""
    frame = load_generated("car", "torch")
    data = synthetic("car", np.random.default_rng(0), 400)
    model = trained(cnn.ProbabilisticEnsemble(6, 2, 2, 32, generator=torch.Generator().manual_seed(0)), data)
    x, u = (torch.as_tensor(a[:40]) for a in data[:2])
    g = frame.sample_group(len(x), torch.Generator().manual_seed(1), scale=5.0, dtype=torch.float64)
    with torch.no_grad():
        mean, cov = model.predict_distribution(x, u)
        mean_g, cov_g = model.predict_distribution(frame.phi(g, x), frame.psi(g, u))
        d = phi_jacobian(frame, g, x + mean)
    assert float((frame.phi(g, x) + mean_g - frame.phi(g, x + mean)).abs().max()) > 1e-2
    assert float((cov_g - d @ cov @ d.transpose(-1, -2)).abs().max()) > 1e-4


def _set_linear_members(model, weights, biases):
    """A hidden_layers=0 ensemble: member i's output is z @ weights[i] + biases[i]."""
    with torch.no_grad():
        model.net.body.weights[0].copy_(torch.as_tensor(weights))
        model.net.body.biases[0].copy_(torch.as_tensor(biases))
        model.net.max_logvar.fill_(60.0)  # bounds far away: logvar = raw to ~1e-26
        model.net.min_logvar.fill_(-60.0)


def test_mixture_moments_by_hand():
    """2 members, n = 2, m = 1, linear members, normalization set by hand."""
    model = cnn.ProbabilisticEnsemble(2, 1, 0, 8, members=2).double()
    # output columns: mean_1, mean_2, raw logvar_1, raw logvar_2; input z = (x1, x2, u)
    w = np.zeros((2, 3, 4))
    b = np.zeros((2, 4))
    w[0, 0, 0], w[0, 2, 1], b[0] = 1.0, 2.0, [0.0, 0.0, math.log(0.5), math.log(0.25)]
    w[1, 1, 0], w[1, 2, 1], b[1] = -1.0, 1.0, [1.0, 0.0, math.log(1.5), math.log(0.75)]
    _set_linear_members(model, w, b)
    model.out_mean.copy_(torch.tensor([0.5, -1.0], dtype=torch.float64))
    model.out_std.copy_(torch.tensor([2.0, 3.0], dtype=torch.float64))
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u = torch.tensor([[1.0]], dtype=torch.float64)
    # normalized member outputs at z = (1, 2, 1): member 1 mean (1, 2), member 2 (1 - 2, 1) = (-1, 1)
    # un-normalized: mean * std + out_mean; var = exp(raw) * std^2
    m1 = np.array([1 * 2 + 0.5, 2 * 3 - 1.0])  # (2.5, 5)
    m2 = np.array([-1 * 2 + 0.5, 1 * 3 - 1.0])  # (-1.5, 2)
    v1 = np.array([0.5 * 4, 0.25 * 9])
    v2 = np.array([1.5 * 4, 0.75 * 9])
    mu = (m1 + m2) / 2
    expected_cov = np.diag((v1 + v2) / 2) + (np.outer(m1 - mu, m1 - mu) + np.outer(m2 - mu, m2 - mu)) / 2
    with torch.no_grad():
        mean, cov = model.predict_distribution(x, u)
        delta = model(x, u)
    np.testing.assert_allclose(mean[0].numpy(), mu, rtol=1e-12)
    np.testing.assert_allclose(delta[0].numpy(), mu, rtol=1e-12)
    np.testing.assert_allclose(cov[0].numpy(), expected_cov, rtol=1e-12)
    np.testing.assert_allclose(expected_cov, [[8.0, 3.0], [3.0, 6.75]], rtol=1e-12)


def _rotation_blocks(h):
    """The car's reconstruct as a matrix, by hand: each pair (y, z), (v_y, v_z), (h_y, h_z)
    rotated by the heading (h_y, h_z)."""
    c, s = float(h[0]), float(h[1])
    r = np.array([[c, -s], [s, c]])
    return np.kron(np.eye(3), r)


def test_symmetric_mixture_on_the_car_by_hand():
    frame = load_generated("car", "torch")
    model = cnn.EquivariantEnsemble(frame, 0, 8, members=2).double()
    # z = (rho_1, rho_2, accel, steer) (identity normalization); 6 means, 6 raw logvars
    rng = np.random.default_rng(3)
    w = rng.normal(size=(2, 4, 12))
    b = rng.normal(size=(2, 12)) * 0.5
    _set_linear_members(model, w, b)
    a = 0.7
    x = torch.tensor([[3.0, -2.0, 1.0, 0.5, math.cos(a), math.sin(a)]], dtype=torch.float64)
    u = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    # rho for the car: the velocity in the car's frame (R(-a) v), by hand
    v = np.array([1.0, 0.5])
    rho = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]]) @ v
    z = np.concatenate([rho, [0.3, -0.2]])
    outs = [z @ w[i] + b[i] for i in range(2)]
    means = [o[:6] for o in outs]
    variances = [np.exp(o[6:]) for o in outs]
    mu_bar = (means[0] + means[1]) / 2
    sig_bar = np.diag((variances[0] + variances[1]) / 2) + sum(
        np.outer(m - mu_bar, m - mu_bar) for m in means) / 2
    rot = _rotation_blocks((math.cos(a), math.sin(a)))
    # the mixture of the two members' transported Gaussians (state coordinates), by hand
    state_means = [rot @ m for m in means]
    state_mu = (state_means[0] + state_means[1]) / 2
    state_cov = sum(rot @ np.diag(vv) @ rot.T for vv in variances) / 2 + sum(
        np.outer(m - state_mu, m - state_mu) for m in state_means) / 2
    with torch.no_grad():
        mean, cov = model.predict_distribution(x, u)
    np.testing.assert_allclose(mean[0].numpy(), rot @ mu_bar, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(mean[0].numpy(), state_mu, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(cov[0].numpy(), rot @ sig_bar @ rot.T, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(cov[0].numpy(), state_cov, rtol=1e-12, atol=1e-13)


def test_reconstruct_jacobian_against_autograd():
    """Forward-mode Jacobian vs reverse-mode per sample, on batched inputs of shape (2, 3, n)."""
    frame = load_generated("parking", "torch")
    x = torch.as_tensor(states("parking", np.random.default_rng(2), 6)).reshape(2, 3, 24)
    db = torch.randn(2, 3, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    jac = cnn.reconstruct_jacobian(frame, x, db)
    assert jac.shape == (2, 3, 24, 24)
    for i in range(2):
        for j in range(3):
            ref = torch.autograd.functional.jacobian(lambda d: frame.reconstruct(x[i, j], d), db[i, j])
            torch.testing.assert_close(jac[i, j], ref, rtol=0, atol=1e-14)
    # a batch large enough for the generated code's block-by-block path (> 4096 rows)
    big = torch.as_tensor(states("car", np.random.default_rng(3), 1000))
    dbig = torch.randn(1000, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    car = load_generated("car", "torch")
    whole = cnn.reconstruct_jacobian(car, big, dbig)
    parts = torch.cat([cnn.reconstruct_jacobian(car, big[i:i + 100], dbig[i:i + 100])
                       for i in range(0, 1000, 100)])
    torch.testing.assert_close(whole, parts, rtol=0, atol=0)


def test_batched_members_equal_a_loop_of_mlps():
    model = cnn.ProbabilisticEnsemble(3, 2, 2, 16, members=3, generator=torch.Generator().manual_seed(4)).double()
    body = model.net.body
    z = torch.randn(3, 10, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(5))

    def member(i, rows):
        h = rows
        for k, (w, b) in enumerate(zip(body.weights, body.biases)):
            h = h @ w[i] + b[i]
            if k < len(body.weights) - 1:
                h = torch.relu(h)
        return h

    with torch.no_grad():
        out = body(z)  # each member its own rows
        shared = body(z[0])  # every member the same rows
        for i in range(3):
            torch.testing.assert_close(out[i], member(i, z[i]), rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(shared[i], member(i, z[0]), rtol=1e-13, atol=1e-13)
    # default init as one nn.Linear per member: uniform in +-1/sqrt(fan_in)
    for w in body.weights:
        bound = 1 / math.sqrt(w.shape[1])
        assert 0.8 * bound < float(w.detach().abs().max()) <= bound


def test_members_train_on_their_own_rows():
    """The gradient reaching member 0 does not depend on member 1's rows."""
    model = cnn.ProbabilisticEnsemble(3, 1, 1, 8, members=2, generator=torch.Generator().manual_seed(0)).double()
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(2, 20, 4, dtype=torch.float64, generator=gen)
    t = torch.randn(2, 20, 3, dtype=torch.float64, generator=gen)

    def grads(zz, tt):
        model.zero_grad()
        model.training_loss(zz, tt).backward()
        return [w.grad.clone() for w in model.net.body.weights]

    first = grads(z, t)
    z2, t2 = z.clone(), t.clone()
    z2[1] += 1.0
    t2[1] -= 2.0
    second = grads(z2, t2)
    for a, b in zip(first, second):
        torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
        assert not torch.equal(a[1], b[1])


def test_training_loss_is_the_gaussian_nll():
    """By hand: mean over members and rows of sum_d (mu - t)^2 exp(-logvar) + logvar, logvar
    soft-bounded by max - softplus(max - raw), then min + softplus(. - min), plus 0.01 (sum max
    - sum min)."""
    model = cnn.ProbabilisticEnsemble(2, 1, 1, 8, members=3, generator=torch.Generator().manual_seed(0)).double()
    with torch.no_grad():
        model.net.max_logvar.copy_(torch.tensor([0.3, 0.6], dtype=torch.float64))
        model.net.min_logvar.copy_(torch.tensor([-4.0, -3.0], dtype=torch.float64))
    gen = torch.Generator().manual_seed(2)
    z = torch.randn(3, 7, 3, dtype=torch.float64, generator=gen) * 3
    t = torch.randn(3, 7, 2, dtype=torch.float64, generator=gen)
    out = model.net.body(z)
    mu, raw = out[..., :2], out[..., 2:]
    hi, lo = torch.tensor([0.3, 0.6], dtype=torch.float64), torch.tensor([-4.0, -3.0], dtype=torch.float64)
    logvar = hi - torch.log1p(torch.exp(hi - raw))
    logvar = lo + torch.log1p(torch.exp(logvar - lo))
    expected = ((mu - t) ** 2 * torch.exp(-logvar) + logvar).sum(-1).mean() + 0.01 * (0.9 + 7.0)
    torch.testing.assert_close(model.training_loss(z, t), expected, rtol=1e-13, atol=1e-13)
    # the bounds hold for any raw output (the upper one softly: the second softplus can add
    # at most log(1 + exp(min - max)) above max)
    with torch.no_grad():
        model.net.body.biases[-1][:, 2:] = torch.tensor([1e3, -1e3], dtype=torch.float64)
        _, lv = model.net(z)
    assert float(lv[..., 0].max()) <= 0.3 + math.log1p(math.exp(-4.3)) + 1e-12
    assert float(lv[..., 0].min()) > 0.3 - 1e-9  # saturated at the upper bound
    assert -3.0 <= float(lv[..., 1].min()) < -3.0 + 1e-9  # saturated at the lower bound


@pytest.mark.parametrize("kind", ["baseline", "symmetric"])
def test_training_decreases_the_loss(kind):
    data = synthetic("car", np.random.default_rng(7), 500)
    make = (lambda g: cnn.ProbabilisticEnsemble(6, 2, 2, 32, generator=g)) if kind == "baseline" \
        else (lambda g: cnn.EquivariantEnsemble(load_generated("car", "torch"), 2, 32, generator=g))
    model = make(torch.Generator().manual_seed(0)).double().fit_normalization(*data)
    z, t = model.prepare(*data)
    before = float(model.training_loss(z, t))
    trained(model, data, steps=200)
    after = float(model.training_loss(z, t))
    assert after < before - 1.0, (before, after)
    # the variance learned something too: the bound penalty's max_logvar moved
    assert not torch.allclose(model.net.max_logvar, torch.full_like(model.net.max_logvar, 0.5))


def test_deterministic_models_keep_the_mse():
    model = cnn.PlainDynamics(6, 2, 1, 16, generator=torch.Generator().manual_seed(0)).double()
    data = synthetic("car", np.random.default_rng(7), 50)
    model.fit_normalization(*data)
    z, t = model.prepare(*data)
    assert model.members == 1
    torch.testing.assert_close(model.training_loss(z, t), torch.mean((model.net(z) - t) ** 2))
    torch.testing.assert_close(model.loss(*data), model.training_loss(z, t))
    assert [p.data_ptr() for p in model.parameters_to_train()] == [p.data_ptr() for p in model.net.parameters()]


def _same_outputs(a, b, x, u):
    with torch.no_grad():
        for fa, fb in zip(a.predict_distribution(x, u), b.predict_distribution(x, u)):
            torch.testing.assert_close(fa, fb, rtol=0, atol=0)
        torch.testing.assert_close(a(x, u), b(x, u), rtol=0, atol=0)


def test_ensembles_round_trip(tmp_path):
    car = load_generated("car", "torch")
    data = synthetic("car", np.random.default_rng(8), 200)
    x, u = (torch.as_tensor(a) for a in data[:2])
    plain = trained(cnn.ProbabilisticEnsemble(6, 2, 1, 16, members=4, activation="tanh",
                                              generator=torch.Generator().manual_seed(0)), data)
    back = cnn.load(plain.save(tmp_path / "pe.pt"))
    assert type(back) is cnn.ProbabilisticEnsemble and back.config() == plain.config()
    assert back.members == 4 and back.activation == "tanh"
    _same_outputs(plain, back, x, u)
    eq = trained(cnn.EquivariantEnsemble(car, 2, 16, generator=torch.Generator().manual_seed(0)), data)
    path = eq.save(tmp_path / "ee.pt")
    back = cnn.EquivariantEnsemble.load(path, frame=car)
    assert back.frame is car and back.config() == eq.config()
    _same_outputs(eq, back, x, u)
    with pytest.raises(cartan.CartanError, match="pass frame="):
        cnn.load(path)
    with pytest.raises(cartan.CartanError, match="trained on the frame of specs/car.yaml"):
        cnn.load(path, frame=load_generated("unicycle", "torch"))
    with pytest.raises(cartan.CartanError, match="holds a EquivariantEnsemble, not a ProbabilisticEnsemble"):
        cnn.ProbabilisticEnsemble.load(path, frame=car)
    copy = pickle.loads(pickle.dumps(eq))  # torch.save(model) / multiprocessing
    assert copy.frame is car
    _same_outputs(eq, copy, x, u)


def test_bad_ensemble_arguments():
    with pytest.raises(ValueError, match="members must be a positive integer"):
        cnn.ProbabilisticEnsemble(2, 1, 1, 8, members=0)
    with pytest.raises(ValueError, match="unknown activation 'gelu'"):
        cnn.ProbabilisticEnsemble(2, 1, 1, 8, activation="gelu")
    assert cnn.ProbabilisticEnsemble(2, 1, 1, 8).describe()["members"] == 3
    assert cnn.PlainDynamics(2, 1, 1, 8).describe()["members"] == 1


def _sinh_frame():
    """A hand-written frame with a NON-affine action: R acts on (p, v) by p -> sinh(asinh(p) + t)
    (a translation of asinh p), v unchanged; control a unchanged. gamma(x) = -asinh(p)
    (cross-section p = 0), rho = v. Everything written from these formulas, not by cartan."""
    f = types.ModuleType("sinh_frame")
    f.STATE_NAMES, f.CONTROL_NAMES, f.REDUCED_NAMES = ("p", "v"), ("a",), ("v",)
    f.PARAM_NAMES, f.PARAM_KINDS = ("t",), ("real",)

    def phi(g, x):
        return torch.stack([torch.sinh(torch.asinh(x[..., 0]) + g[..., 0]), x[..., 1] + 0 * g[..., 0]], -1)

    def reconstruct(x, db):  # phi_{gamma^-1}(db + phi_gamma(x)) - x, phi_gamma(x) = (0, v)
        p = x[..., 0]
        return torch.stack([torch.sinh(torch.asinh(db[..., 0]) + torch.asinh(p)) - p, db[..., 1]], -1)

    def reduce_delta(x, d):  # phi_gamma(x + d) - phi_gamma(x)
        p = x[..., 0]
        return torch.stack([torch.sinh(torch.asinh(p + d[..., 0]) - torch.asinh(p)), d[..., 1]], -1)

    f.phi, f.reconstruct, f.reduce_delta = phi, reconstruct, reduce_delta
    f.psi = lambda g, u: u
    f.canonicalize = lambda x, u: (x[..., 1:], u)
    return f


def test_non_affine_action_mean_equivariant_covariance_pushed_forward():
    """For a non-affine action the mean stays exactly equivariant and the covariance is the
    push-forward by phi_g linearized at the predicted next state (not at x)."""
    frame = _sinh_frame()
    rng = np.random.default_rng(5)
    x = np.stack([rng.normal(size=300) * 2, rng.normal(size=300)], 1)
    u = rng.uniform(-1, 1, size=(300, 1))
    xn = x + np.stack([0.3 * np.tanh(x[:, 1] + u[:, 0]) * (1 + x[:, 0] ** 2) ** 0.5, 0.1 * u[:, 0]], 1)
    model = trained(cnn.EquivariantEnsemble(frame, 1, 16, generator=torch.Generator().manual_seed(0)),
                    (x, u, xn))
    xt, ut = torch.as_tensor(x[:30]), torch.as_tensor(u[:30])
    g = torch.randn(30, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        mean, cov = model.predict_distribution(xt, ut)
        mean_g, cov_g = model.predict_distribution(frame.phi(g, xt), ut)
    torch.testing.assert_close(frame.phi(g, xt) + mean_g, frame.phi(g, xt + mean), rtol=1e-12, atol=1e-12)
    d_next = phi_jacobian(frame, g, xt + mean)
    torch.testing.assert_close(cov_g, d_next @ cov @ d_next.transpose(-1, -2), rtol=1e-9, atol=1e-14)
    d_here = phi_jacobian(frame, g, xt)
    assert float((cov_g - d_here @ cov @ d_here.transpose(-1, -2)).abs().max()) > 1e-6
    # and the Jacobian of reconstruct is not constant in delta_bar here
    j0 = cnn.reconstruct_jacobian(frame, xt, torch.zeros_like(xt))
    j1 = cnn.reconstruct_jacobian(frame, xt, torch.ones_like(xt))
    assert float((j0 - j1).abs().max()) > 1e-2
