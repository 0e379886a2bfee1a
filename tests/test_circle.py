"""One angle rule everywhere (issue 21, item 3): angle components of predictions wrapped to
(-pi, pi], differences taken on the circle (cartan.circle), in the models, the metrics,
augmentation, rollouts, planning and check-symmetry.

The cases are the issue's: a Swimmer-like spec (a body pose (x, y, rot) with ``rot`` an angle
state, joint angles and velocities) and the unicycle with an angle heading, with states at the
seam pi and steps that cross it. An exactly equivariant model reported an equivariance error of
2.45e-2 there (1 in 256 samples off by 2 pi); augmentation gave 0.7% of the moved transitions a
2 pi jump in their delta.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import cartan
from cartan import circle
from cartan import nn as cnn
from cartan.harness import metrics
from cartan.harness.plan import rollout_returns
from cartan.spec import load

ROOT = Path(__file__).resolve().parents[1]
SWIMMER = """\
name: swimmer_like
description: >
  A planar swimmer as gymnasium's Swimmer-v5 observes it with its position: body position (x, y),
  body orientation rot (an angle), two joint angles, body velocity (vx, vy) in the world frame,
  the body's turn rate and the joints' rates. SE(2) moves and turns the body and its velocity.
state: [x, y, {name: rot, kind: angle}, q1, q2, vx, vy, w, dq1, dq2]
control: [a1, a2]
group:
  name: SE(2)
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
    - {name: alpha, kind: angle}
action:
  state:
    x: cos(alpha)*x - sin(alpha)*y + tx
    y: sin(alpha)*x + cos(alpha)*y + ty
    rot: rot + alpha
    q1: q1
    q2: q2
    vx: cos(alpha)*vx - sin(alpha)*vy
    vy: sin(alpha)*vx + cos(alpha)*vy
    w: w
    dq1: dq1
    dq2: dq2
cross_section:
  normalize: {x: 0, y: 0, rot: 0}
"""
ROT = 2  # rot's index


@pytest.fixture(scope="module")
def swimmer(tmp_path_factory):
    path = tmp_path_factory.mktemp("swimmer") / "swimmer_like.yaml"
    path.write_text(SWIMMER)
    return cartan.load_frame(path, "torch"), cartan.load_frame(path, "numpy")


def near_seam(rng, n, width=0.05):
    """Swimmer states with rot within ``width`` of pi (both sides of the seam)."""
    x = rng.normal(0.0, 1.0, (n, 10))
    x[:, ROT] = circle.wrap(np.pi + rng.uniform(-width, width, n))
    return x


# ------------------------------------------------------------------------------ the helper

def test_wrap_lands_in_minus_pi_to_pi_and_keeps_the_point():
    d = np.concatenate([np.linspace(-20, 20, 4001), [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 1e-300]])
    for w in (circle.wrap(d), circle.wrap(torch.from_numpy(d)).numpy()):
        assert np.all(w > -np.pi) and np.all(w <= np.pi)
        assert np.allclose(np.cos(w), np.cos(d), atol=1e-12) and np.allclose(np.sin(w), np.sin(d), atol=1e-12)
    inside = d[(d > -np.pi) & (d <= np.pi)]
    assert np.array_equal(circle.wrap(inside), inside)  # a value in range is itself, bit for bit
    assert circle.wrap(np.array([-np.pi]))[0] == np.pi


def test_no_angles_changes_nothing():
    """Specs without angle states compute exactly what they did: the very same object back."""
    a = np.arange(6.0).reshape(2, 3)
    t = torch.arange(6.0).reshape(2, 3)
    assert circle.on_circle(a, ()) is a and circle.on_circle(t, ()) is t
    assert np.array_equal(circle.difference(a, a / 2, ()), a - a / 2)


def test_state_angles_are_the_specs_angle_states(swimmer):
    """Read off every shipped module (numpy and torch) and the swimmer: the spec's ``kind: angle``
    states, nothing else; the shipped experiment specs (parking, reacher, ant) have none."""
    seen = 0
    for spec in sorted((ROOT / "specs").glob("*.yaml")):
        expected_names = [a.name for a in load(spec).angles]
        for backend in ("numpy", "torch"):
            module = ROOT / f"generated/{spec.stem}_{backend}.py"
            frame = cartan.load_frame(module, backend)
            expected = tuple(frame.STATE_NAMES.index(a) for a in expected_names)
            assert circle.state_angles(frame) == expected, (spec.name, backend)
        seen += bool(expected_names)
    assert seen >= 2
    for stem in ("parking", "parking_joint", "reacher", "reacher_v5", "ant"):
        assert circle.state_angles(cartan.load_frame(ROOT / f"generated/{stem}_torch.py")) == ()
    assert all(circle.state_angles(f) == (ROT,) for f in swimmer)


# ------------------------------------------------------------------------------ the models

def _model(frame, seed=0):
    model = cnn.EquivariantDynamics(frame, 2, 32, generator=torch.Generator().manual_seed(seed)).double()
    model.out_std.fill_(0.3)  # deltas of a few tenths: the rot deltas cross the seam
    return model


def test_exactly_equivariant_model_reports_equivariance_error_near_zero(swimmer):
    """States within 0.05 of pi, predicted turns of a few tenths: the symmetric model is exactly
    equivariant, so the error is rounding only (it was about 1e-2 with angles subtracted as
    plain numbers, a few samples off by 2 pi)."""
    frame = swimmer[0]
    rng = np.random.default_rng(0)
    x, u = near_seam(rng, 256), rng.uniform(-1, 1, (256, 2))
    model = _model(frame)
    turn = model(torch.from_numpy(x), torch.from_numpy(u))[:, ROT]
    assert ((torch.from_numpy(x[:, ROT]) + turn).abs() > np.pi).sum() > 20  # predicted across the seam
    err = cnn.equivariance_error(model, frame, x, u, torch.Generator().manual_seed(1), n_group=8)
    assert err["max"] < 1e-12, err
    # the harness's metric (within the data's range and wide) too
    both = metrics.equivariance_errors(model, frame, x, u, torch.Generator().manual_seed(2))
    assert both["in_range"]["max"] < 1e-12 and both["wide"]["max"] < 1e-12, both


def test_predictions_are_wrapped(swimmer):
    frame = swimmer[0]
    rng = np.random.default_rng(1)
    x, u = near_seam(rng, 128), rng.uniform(-1, 1, (128, 2))
    pred = _model(frame).predict_next(x, u)
    assert torch.all(pred[:, ROT] > -math.pi) and torch.all(pred[:, ROT] <= math.pi)
    plain = cnn.PlainDynamics(10, 2, 1, 8, angles=(ROT,)).double()
    plain.out_std.fill_(0.3)
    pred = plain.predict_next(x, u)
    assert torch.all(pred[:, ROT] > -math.pi) and torch.all(pred[:, ROT] <= math.pi)


def _crossing_transitions(rng, n):
    """Swimmer transitions at the seam whose rot turns by up to 0.3 either way (wrapped, as an
    environment observing an angle in (-pi, pi] records them)."""
    x = near_seam(rng, n)
    turn = rng.uniform(-0.3, 0.3, n)
    x_next = x + rng.normal(0.0, 0.1, x.shape)
    x_next[:, ROT] = circle.wrap(x[:, ROT] + turn)
    return x, rng.uniform(-1, 1, (n, 2)), x_next, turn


def test_augmented_transitions_never_carry_a_2pi_jump(swimmer):
    """transform_batch moves the delta on the circle: the moved rot delta is the original turn
    (SE(2) turns both ends by alpha), never turn +- 2 pi; the other components are
    phi(g, x') - phi(g, x) exactly."""
    frame = swimmer[0]
    rng = np.random.default_rng(2)
    x, u, x_next, turn = _crossing_transitions(rng, 4096)
    assert np.any(np.abs(x_next[:, ROT] - x[:, ROT]) > np.pi)  # the data crosses the seam
    g = cnn.sample_group(frame, len(x), torch.Generator().manual_seed(3), scale=1.0)
    gx, gu, gxn = cnn.transform_batch(frame, g, x, u, x_next)
    moved = (gxn - gx).numpy()
    assert np.abs(moved[:, ROT] - turn).max() < 1e-12
    others = [i for i in range(10) if i != ROT]
    direct = (frame.phi(g, torch.from_numpy(x_next)) - frame.phi(g, torch.from_numpy(x))).numpy()
    assert np.array_equal(moved[:, others], direct[:, others])
    assert torch.equal(gx, frame.phi(g, torch.from_numpy(x)))


def test_plain_targets_are_taken_on_the_circle(swimmer):
    rng = np.random.default_rng(4)
    x, u, x_next, turn = _crossing_transitions(rng, 512)
    plain = cnn.PlainDynamics(10, 2, 1, 8, angles=(ROT,)).double()
    assert np.abs(plain._target(torch.from_numpy(x), torch.from_numpy(x_next))[:, ROT].numpy() - turn).max() < 1e-12
    model = _model(swimmer[0])  # the symmetric model's target: reduce_delta wraps it
    assert np.abs(model._target(torch.from_numpy(x), torch.from_numpy(x_next))[:, ROT].numpy() - turn).max() < 1e-12


def test_plain_model_file_keeps_its_angles(tmp_path):
    model = cnn.PlainDynamics(10, 2, 1, 8, angles=(ROT,))
    back = cnn.load(model.save(tmp_path / "m.pt"))
    assert back.angles == (ROT,)
    assert "angles" not in cnn.PlainDynamics(10, 2, 1, 8).config()  # no key without angles
    with pytest.raises(ValueError, match="angles must be state indices"):
        cnn.PlainDynamics(3, 2, 1, 8, angles=(3,))


# ------------------------------------------------------------------------------ metrics, rollouts, planning

DT = 0.5


class Unicycle(torch.nn.Module):
    """The exact unicycle step (x, y, theta) with controls (speed, turn rate), as a model: its
    delta is the true one, the turn w * dt (never the wrapped jump)."""

    angles = (2,)

    def __init__(self):
        super().__init__()
        self.register_buffer("in_mean", torch.zeros(1, dtype=torch.float64))

    def forward(self, x, u):
        theta = x[..., 2]
        return torch.stack([u[..., 0] * torch.cos(theta) * DT, u[..., 0] * torch.sin(theta) * DT,
                            u[..., 1] * DT], dim=-1)


def _episodes(rng, episodes=16, steps=12):
    """Recorded episodes from the seam, turning fast, headings recorded in (-pi, pi]."""
    rows = []
    for e in range(episodes):
        s = np.array([*rng.normal(0, 1, 2), circle.wrap(np.pi + rng.uniform(-0.2, 0.2))])
        for _ in range(steps):
            u = np.array([rng.uniform(-1, 1), rng.uniform(-2, 2)])
            nxt = s + np.array([u[0] * np.cos(s[2]) * DT, u[0] * np.sin(s[2]) * DT, u[1] * DT])
            nxt[2] = circle.wrap(nxt[2])
            rows.append((s, u, nxt, e))
            s = nxt
    x, u, xn, ep = (np.array(c) for c in zip(*rows))
    return x, u, xn, ep


def test_exact_model_has_zero_error_in_every_metric():
    """The exact step has no error: one-step, per component, open-loop rollouts (whose states
    cross the seam) all ~0 (with angles as plain numbers each crossing counted (2 pi)^2)."""
    x, u, xn, ep = _episodes(np.random.default_rng(5))
    assert np.any(np.abs(xn[:, 2] - x[:, 2]) > np.pi)
    model = Unicycle()
    assert metrics.one_step_error(model, x, u, xn) < 1e-24
    assert np.all(metrics.per_component_error(model, x, u, xn) < 1e-24)
    rollout = metrics.rollout_error(model, x, u, xn, ep, horizons=(1, 5, 10))
    assert all(v < 1e-20 for v in rollout.values()), rollout
    from cartan.harness.train import observation_error

    assert observation_error(model, x, u, xn) < 1e-24


def test_gaussian_nll_takes_the_delta_on_the_circle(swimmer):
    """The NLL of crossing transitions equals that of the same transitions recorded unwrapped."""
    rng = np.random.default_rng(6)
    x, u, x_next, turn = _crossing_transitions(rng, 64)
    unwrapped = x_next.copy()
    unwrapped[:, ROT] = x[:, ROT] + turn
    ens = cnn.ProbabilisticEnsemble(10, 2, 1, 8, members=2, angles=(ROT,)).double()
    assert abs(metrics.gaussian_nll(ens, x, u, x_next) - metrics.gaussian_nll(ens, x, u, unwrapped)) < 1e-9


def test_planner_rewards_see_wrapped_predictions():
    seen = []

    def reward(x, u, x_next):
        seen.append(x_next[:, 2].clone())
        return torch.zeros(x.shape[0], dtype=x.dtype)

    actions = torch.stack([torch.full((32, 6), 1.0), torch.full((32, 6), 2.0)], dim=-1).double()
    rollout_returns(Unicycle(), reward, torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64), actions)
    turned = torch.stack(seen)
    assert torch.all(turned > -math.pi) and torch.all(turned <= math.pi)
    assert torch.allclose(turned[:, 0], torch.from_numpy(circle.wrap(3.0 + np.arange(1, 7) * 1.0)))
