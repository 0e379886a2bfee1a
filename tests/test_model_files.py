"""A model file is data (issue 21, items 1, 4 and 5): ``cartan.nn.load`` checks its configuration
against the class (keys, types, bounds) and its weights against the configuration and a stored
checksum before building anything; every bad file gets one line naming it, never a RuntimeError,
TypeError or KeyError, and a small file cannot ask for a large model."""

from __future__ import annotations

import io
import os
import time

import pytest
import torch

import cartan
from cartan import nn as cnn
from conftest import ROOT

FRAME = ROOT / "generated" / "point_mass_torch.py"


def _models():
    frame = cartan.load_frame(FRAME)
    n, m = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES)
    g = torch.Generator().manual_seed(0)
    return {
        "PlainDynamics": cnn.PlainDynamics(n, m, 1, 8, generator=g),
        "EquivariantDynamics": cnn.EquivariantDynamics(frame, 1, 8, generator=g),
        "ProbabilisticEnsemble": cnn.ProbabilisticEnsemble(n, m, 1, 8, members=2, generator=g),
        "EquivariantEnsemble": cnn.EquivariantEnsemble(frame, 1, 8, members=2, generator=g),
    }


def _payload(model, tmp_path):
    path = tmp_path / "model.pt"
    model.save(path)
    return torch.load(path, weights_only=True)


def _forge(tmp_path, payload, checksum=True):
    """Write ``payload`` as a model file, with a valid checksum unless told otherwise: the checks
    below must refuse a file whose checksum is right (made by hand, not damaged)."""
    payload = dict(payload)
    if checksum:
        try:
            payload["sha256"] = cnn.content_digest(payload["class"], payload["config"],
                                                   payload["frame"], payload["state_dict"])
        except Exception:  # a payload the digest cannot even read: keep the old checksum
            pass
    path = tmp_path / "forged.pt"
    torch.save(payload, path)
    return path


def _set(key, value):
    def edit(p):
        p["config"] = {**p["config"], key: value}
    return edit


def _drop(key):
    def edit(p):
        p["config"] = {k: v for k, v in p["config"].items() if k != key}
    return edit


def _state(edit_state):
    def edit(p):
        state = dict(p["state_dict"])
        edit_state(state)
        p["state_dict"] = state
    return edit


def _first(state):
    """The first weight matrix (2-d or more) of the network."""
    return next(k for k in sorted(state) if k.startswith("net.") and state[k].dim() >= 2)


# name -> (payload edit, what the message must say); applied to every model class
HOSTILE = {
    "unknown-key": (_set("dropout", 0.1), "config key 'dropout' is not an argument of"),
    "missing-width": (_drop("width"), "config lacks width"),
    "width-a-string": (_set("width", "64"), "config key 'width' is '64'; expected a whole number"),
    "width-a-float": (_set("width", 8.0), "config key 'width' is 8.0"),
    "width-a-bool": (_set("width", True), "config key 'width' is True"),
    "width-negative": (_set("width", -1), "config key 'width' is -1"),
    "width-200000": (_set("width", 200_000), "config key 'width' is 200000; expected a whole number from 1 to 65536"),
    "depth-10000": (_set("hidden_layers", 10_000), "config key 'hidden_layers' is 10000"),
    "huge-but-each-in-range": (lambda p: p["config"].update(width=65_536, hidden_layers=64),
                               "parameters; a cartan model has at most 100000000"),
    "width-other-than-the-weights": (_set("width", 9), "state_dict does not match config"),
    "depth-other-than-the-weights": (_set("hidden_layers", 2), "state_dict does not match config"),
    "activation-unknown": (_set("activation", "gelu"), "config key 'activation' is 'gelu'; expected one of"),
    "activation-a-number": (_set("activation", 3), "config key 'activation' is 3"),
    "config-a-list": (lambda p: p.update(config=[1, 2]), "config is a list; expected a mapping"),
    "class-a-list": (lambda p: p.update({"class": ["PlainDynamics"]}), "unknown model class"),
    "format-missing": (lambda p: p.pop("format"), "is not a cartan model file (format None"),
    "state-dict-a-list": (lambda p: p.update(state_dict=[1]), "state_dict is not a mapping of names to tensors"),
    "extra-tensor": (_state(lambda s: s.update(extra=torch.zeros(2))), "state_dict does not match config"),
    "missing-tensor": (_state(lambda s: s.pop(_first(s))), "state_dict does not match config"),
    "tensor-reshaped": (_state(lambda s: s.update({_first(s): s[_first(s)].reshape(-1)})),
                        "state_dict does not match config"),
    "integer-weights": (_state(lambda s: s.update({k: v.to(torch.int64) for k, v in s.items()})),
                        "dtype torch.int64; expected one of float32, float64"),
    "mixed-dtypes": (_state(lambda s: s.update({_first(s): s[_first(s)].double()})), "dtype torch.float32, torch.float64"),
    "nan-weight": (_state(lambda s: s[_first(s)].view(-1).__setitem__(0, float("nan"))), "holds non-finite values"),
}
FRAME_HOSTILE = {
    "frame-record-a-string": (lambda p: p.update(frame="specs/point_mass.yaml"), "frame is not a frame identity"),
    "frame-record-other-keys": (lambda p: p.update(frame={"spec": "x"}), "frame is not a frame identity"),
}
PLAIN_HOSTILE_ANGLES = {
    "angles-beyond-the-state": (_set("angles", [7]), "'angles' is a list ([7]); expected a list of distinct state indices"),
    "angles-repeated": (_set("angles", [1, 1]), "expected a list of distinct state indices"),
    "angles-a-number": (_set("angles", 1), "'angles' is 1"),
    "angles-of-bools": (_set("angles", [True]), "expected a list of distinct state indices"),
}
PLAIN_HOSTILE = {**PLAIN_HOSTILE_ANGLES,
    "n-other-than-the-weights": (_set("n", 5), "state_dict does not match config"),
    "n-zero": (_set("n", 0), "config key 'n' is 0; expected a whole number from 1"),
    "frame-record-on-a-plain-model": (lambda p: p.update(frame={"spec": "x", "sha256": "0"}), "has no frame"),
}
CLASSES = ("PlainDynamics", "EquivariantDynamics", "ProbabilisticEnsemble", "EquivariantEnsemble")
CASES = [(cls, case) for cls in CLASSES
         for case in sorted(HOSTILE) + sorted(FRAME_HOSTILE if cls.startswith("Equivariant") else PLAIN_HOSTILE)]


@pytest.fixture(scope="module")
def models():
    return _models()


@pytest.mark.parametrize("cls,case", CASES, ids=[f"{c}-{k}" for c, k in CASES])
def test_a_bad_model_file_is_refused_in_one_line_before_anything_is_built(tmp_path, models, cls, case):
    edit, message = {**HOSTILE, **FRAME_HOSTILE, **PLAIN_HOSTILE}[case]
    payload = _payload(models[cls], tmp_path)
    edit(payload)
    path = _forge(tmp_path, payload)
    frame = FRAME if cls.startswith("Equivariant") else None
    start = time.perf_counter()
    with pytest.raises(cartan.CartanError) as err:
        cnn.load(path, frame=frame)
    msg = str(err.value)
    assert message in msg and str(path) in msg and "\n" not in msg, msg
    assert time.perf_counter() - start < 60  # refused, not built (a 160 GB model would not be)


def test_every_constructor_argument_has_a_config_rule():
    """A new argument of a model class must come with its check (else load cannot validate it)."""
    for cls in CLASSES:
        assert set(cnn._config_keys(getattr(cnn, cls))) <= set(cnn._CONFIG_RULES), cls


def test_plain_models_with_angles_round_trip(tmp_path):
    model = cnn.PlainDynamics(4, 2, 1, 8, angles=(1, 3))
    model.save(tmp_path / "a.pt")
    back = cnn.load(tmp_path / "a.pt")
    assert back.angles == (1, 3) and back.config() == model.config()
    ens = cnn.ProbabilisticEnsemble(4, 2, 1, 8, members=2, angles=(0,))
    ens.save(tmp_path / "e.pt")
    assert cnn.load(tmp_path / "e.pt").angles == (0,)


def test_a_small_file_cannot_ask_for_a_large_model(tmp_path, models):
    """Issue 21's case: a 9.8 KB file asking for width 200,000 (160 GB) and, within each bound,
    a file whose weights are not the ones its configuration implies."""
    payload = _payload(models["PlainDynamics"], tmp_path)
    for config in ({"width": 200_000}, {"width": 60_000, "hidden_layers": 3}):
        p = dict(payload, config={**payload["config"], **config})
        path = _forge(tmp_path, p)
        assert os.path.getsize(path) < 20_000
        with pytest.raises(cartan.CartanError, match="expected a whole number from 1 to 65536|"
                                                     "parameters; a cartan model has at most"):
            cnn.load(path)


def test_flipped_bytes_are_refused_or_change_nothing(tmp_path, models):
    """Flip bytes of a saved model (every 9th byte of the file, and every byte of one weight
    matrix): the file is refused (one line, naming it) or loads to exactly the saved model (the
    byte was zip padding or a version string); a flipped weight is always refused."""
    model = models["PlainDynamics"]
    path = tmp_path / "model.pt"
    model.save(path)
    original = path.read_bytes()
    reference = model.state_dict()
    weight = reference[next(k for k in sorted(reference) if reference[k].dim() == 2)].numpy().tobytes()
    assert original.count(weight) == 1, "the weights are stored as raw bytes in the file"
    start = original.find(weight)
    span = range(start, start + len(weight))
    positions = sorted(set(range(0, len(original), 9)) | set(span))
    flipped = tmp_path / "flipped.pt"
    outcome = {}
    for i in positions:
        data = bytearray(original)
        data[i] ^= 0xFF
        flipped.write_bytes(bytes(data))
        try:
            back = cnn.load(flipped)
        except cartan.CartanError as exc:
            assert "\n" not in str(exc) and str(flipped) in str(exc), str(exc)
            outcome[i] = "refused"
            continue
        assert type(back) is type(model) and back.config() == model.config(), i
        state = back.state_dict()
        assert state.keys() == reference.keys() and all(torch.equal(state[k], reference[k]) for k in state), i
        outcome[i] = "unchanged"
    assert all(outcome[i] == "refused" for i in span)
    assert sum(v == "refused" for v in outcome.values()) > len(span)  # not only the weights


def test_a_model_needing_a_frame_says_how_to_pass_it(tmp_path, models):
    path = tmp_path / "model.pt"
    models["EquivariantDynamics"].save(path)
    with pytest.raises(cartan.CartanError, match=r"pass frame= \(that spec, .*\): cartan.nn.load\(path, frame=...\)") as err:
        cnn.load(path)
    assert "specs/point_mass.yaml" in str(err.value)
    assert cnn.load(path, frame=ROOT / "specs" / "point_mass.yaml").config() == models["EquivariantDynamics"].config()


def test_a_model_file_that_would_run_code_is_refused_in_one_line(tmp_path):
    class Payload:
        def __reduce__(self):
            return (os.system, ("touch PAYLOAD_RAN",))

    path = tmp_path / "evil.pt"
    torch.save({"format": cnn.FORMAT, "x": Payload()}, path)
    with pytest.raises(cartan.CartanError) as err:
        cnn.load(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and "would run code" in msg and "system" in msg
    assert "weights_only` set to `False`" not in msg  # torch's advice to run it is not passed on
    assert not (tmp_path / "PAYLOAD_RAN").exists()


@pytest.mark.parametrize("content", [b"", b"not a torch file", b"PK\x03\x04" + b"\0" * 50])
def test_unreadable_model_files_are_one_line(tmp_path, content):
    path = tmp_path / "m.pt"
    path.write_bytes(content)
    with pytest.raises(cartan.CartanError) as err:
        cnn.load(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_files_written_before_the_checksum_still_load(tmp_path, models):
    """Format cartan.nn/1 (the committed models of docs/results) has no checksum: read as before."""
    model = models["PlainDynamics"]
    payload = _payload(model, tmp_path)
    payload["format"] = "cartan.nn/1"
    del payload["sha256"]
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    (tmp_path / "old.pt").write_bytes(buffer.getvalue())
    back = cnn.load(tmp_path / "old.pt")
    assert all(torch.equal(a, b) for a, b in zip(back.state_dict().values(), model.state_dict().values()))
    committed = sorted((ROOT / "docs" / "results" / "reacher" / "models").glob("baseline_d1_s0.pt"))
    assert committed and isinstance(cnn.load(committed[0]), cnn.PlainDynamics)
