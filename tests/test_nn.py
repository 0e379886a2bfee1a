"""cartan.nn: the public model API (save/load with the frame's identity, pickling, equivariance)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

import cartan
import fake_frame
from cartan import nn as cnn
from conftest import load_generated


def _data(n_state, n_control, n=200, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, n_state))
    u = rng.uniform(-1, 1, size=(n, n_control))
    w = rng.normal(size=(n_state + n_control, n_state)) * 0.2
    return x, u, x + np.tanh(np.concatenate([x, u], axis=1) @ w)


def _trained(model, data):
    """Non-trivial normalization and weights (a few updates), in float64."""
    model = model.double().fit_normalization(*data)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(5):
        opt.zero_grad()
        model.loss(*data).backward()
        opt.step()
    return model


def _same_predictions(a, b, data):
    x, u = data[:2]  # numpy arrays: cast to the model's dtype
    with torch.no_grad():
        torch.testing.assert_close(a.predict_next(x, u), b.predict_next(x, u), rtol=0, atol=0)
        assert a.predict_next(x, u).dtype == a.in_mean.dtype


def test_plain_model_round_trip(tmp_path):
    data = _data(3, 2)
    model = _trained(cnn.PlainDynamics(3, 2, 2, 16, activation="tanh",
                                       generator=torch.Generator().manual_seed(0)), data)
    path = model.save(tmp_path / "plain.pt")
    back = cnn.load(path)
    assert type(back) is cnn.PlainDynamics and back.config() == model.config()
    assert back.activation == "tanh" and back.in_mean.dtype == torch.float64
    for (k, a), b in zip(model.state_dict().items(), back.state_dict().values()):
        assert torch.equal(a, b), k
    _same_predictions(model, back, data)
    assert isinstance(cnn.PlainDynamics.load(path), cnn.PlainDynamics)
    with pytest.raises(cartan.CartanError, match="holds a PlainDynamics, not a EquivariantDynamics"):
        cnn.EquivariantDynamics.load(path)
    with pytest.raises(cartan.CartanError, match="has no frame"):
        cnn.load(path, frame="specs/car.yaml")


def test_equivariant_model_round_trip_and_frame_identity(tmp_path):
    reacher = load_generated("reacher", "torch")
    data = _data(len(reacher.STATE_NAMES), len(reacher.CONTROL_NAMES))
    model = _trained(cnn.EquivariantDynamics(reacher, 1, 16), data)
    path = model.save(tmp_path / "eq.pt")
    back = cnn.EquivariantDynamics.load(path, frame=reacher)
    assert back.frame is reacher and back.config() == model.config()
    _same_predictions(model, back, data)
    with pytest.raises(cartan.CartanError, match="pass frame="):
        cnn.load(path)
    other = load_generated("reacher_v5", "torch")  # same sizes, another spec
    with pytest.raises(cartan.CartanError) as err:
        cnn.load(path, frame=other)
    assert "trained on the frame of" in str(err.value) and "pass the frame the model" in str(err.value)


def test_frame_identity_is_the_spec_hash(tmp_path):
    """Two files of the same spec content are the same frame; another spec's is refused."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = fake_frame.write(tmp_path / "a", sha="a" * 64)
    model = cnn.EquivariantDynamics(str(first), 1, 8)
    assert cnn.frame_identity(model.frame) == {"spec": "specs/line.yaml", "sha256": "a" * 64}
    path = model.save(tmp_path / "m.pt")
    copy = fake_frame.write(tmp_path / "b", sha="a" * 64)
    copy.write_text(copy.read_text() + "# another build of the same spec\n")
    assert cnn.load(path, frame=copy).frame.SPEC_SHA256 == "a" * 64
    with pytest.raises(cartan.CartanError, match="sha256 aaaaaaaaaaaa"):
        cnn.load(path, frame=fake_frame.write(tmp_path, "other_torch", sha="b" * 64))


def test_torch_save_of_the_whole_model(tmp_path):
    frame_file = fake_frame.write(tmp_path)
    data = _data(2, 1)
    model = _trained(cnn.EquivariantDynamics(frame_file, 2, 8), data)
    torch.save(model, tmp_path / "whole.pt")
    back = torch.load(tmp_path / "whole.pt", weights_only=False)
    assert back.frame is model.frame  # re-loaded through cartan.load_frame: the same module
    _same_predictions(model, back, data)
    # a generated module too (and a copy survives pickling in one piece: multiprocessing)
    reacher = load_generated("reacher", "torch")
    data = _data(len(reacher.STATE_NAMES), len(reacher.CONTROL_NAMES))
    eq = _trained(cnn.EquivariantDynamics(reacher, 1, 8), data)
    copy = pickle.loads(pickle.dumps(eq))
    assert copy.frame is reacher
    _same_predictions(eq, copy, data)
    # the frame file changed to another spec after saving: refused on load
    fake_frame.write(tmp_path, sha="c" * 64)
    with pytest.raises(cartan.CartanError, match="trained on the frame of"):
        torch.load(tmp_path / "whole.pt", weights_only=False)


def test_equivariant_on_the_hand_written_frame(tmp_path):
    """Translations along p: F(p + t, v, a) = F(p, v, a) + (t, 0) (independent of cartan)."""
    frame = cartan.load_frame(fake_frame.write(tmp_path))
    data = _data(2, 1, seed=3)
    model = _trained(cnn.EquivariantDynamics(frame, 2, 16), data)
    x, u = (torch.as_tensor(v) for v in data[:2])
    t = torch.linspace(-50, 50, len(x), dtype=torch.float64)[:, None]
    with torch.no_grad():
        moved = model.predict_next(x + torch.cat([t, 0 * t], 1), u)
        expected = model.predict_next(x, u) + torch.cat([t, 0 * t], 1)
    torch.testing.assert_close(moved, expected, rtol=0, atol=1e-12)
    err = cnn.equivariance_error(model, frame, x[:32], u[:32], torch.Generator().manual_seed(0))
    assert err["max"] < 1e-12


@pytest.mark.parametrize("case", ["not-a-file", "garbage", "plain-dict", "unknown-class"])
def test_bad_model_files(tmp_path, case):
    path = tmp_path / "m.pt"
    if case == "garbage":
        path.write_bytes(b"not a torch file")
    elif case == "plain-dict":
        torch.save({"weights": torch.zeros(2)}, path)
    elif case == "unknown-class":
        torch.save({"format": cnn.FORMAT, "class": "Transformer", "frame": None, "config": {},
                    "state_dict": {}}, path)
    with pytest.raises(cartan.CartanError) as err:
        cnn.load(path)
    assert str(path) in str(err.value)


def test_module_without_the_models_names_is_refused():
    with pytest.raises(cartan.CartanError, match="math is not a cartan torch frame module: it "
                                                  "lacks STATE_NAMES, CONTROL_NAMES"):
        cnn.EquivariantDynamics(math, 1, 8)


def test_save_is_atomic(tmp_path, monkeypatch):
    model = cnn.PlainDynamics(2, 1, 1, 4)
    path = model.save(tmp_path / "m.pt")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        cnn.PlainDynamics(2, 1, 1, 8).save(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]
