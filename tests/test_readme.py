"""The README's "Your own system" walkthrough runs as written: its spec, its `cartan derive`
command and its Python block, extracted from README.md and executed in a temporary folder."""

from __future__ import annotations

import re
import shlex

import numpy as np
import pytest
import torch

from cartan import cli
from cartan import nn as cnn
from conftest import ROOT

FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def _section(title: str) -> list[tuple[str, str]]:
    text = (ROOT / "README.md").read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return FENCE.findall(text[start:end if end > 0 else None])


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small networks: threads only contend on a busy machine
    yield
    torch.set_num_threads(threads)


def test_your_own_system_walkthrough(tmp_path, monkeypatch, one_thread, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    blocks = _section("Your own system")
    (spec,) = [body for lang, body in blocks if lang == "yaml"]
    (shell,) = [body for lang, body in blocks if lang == ""]
    (code,) = [body for lang, body in blocks if lang == "python"]
    assert len([line for line in code.splitlines() if line.strip()]) <= 16
    name = spec.splitlines()[0].removeprefix("# ").strip()
    (tmp_path / name).write_text(spec)
    for line in shell.splitlines():
        argv = shlex.split(line, comments=True)
        assert argv[0] == "cartan"
        assert cli.main(argv[1:]) == 0
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    # it prints the fit's loss and the equivariance check, and the numbers are the model's
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    found = re.fullmatch(r"training loss (\S+), equivariance error (\S+)", printed)
    assert found, printed
    assert float(found.group(1)) == pytest.approx(float(scope["loss"]), rel=0.06)
    assert float(found.group(2)) < 1e-4
    assert float(found.group(1)) < 0.1  # it learned: the normalized loss starts near 1

    model, x, u, x_next = (scope[k] for k in ("model", "x", "u", "x_next"))
    assert isinstance(model, cnn.EquivariantDynamics) and (tmp_path / "rover.pt").is_file()
    assert model.frame.SPEC == name  # the frame of the spec, loaded back through the cache
    xt, ut = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(u, dtype=torch.float32)
    with torch.no_grad():
        pred = model.predict_next(xt, ut).numpy()
    # it learned the rover: far better than predicting no motion
    err = np.mean(np.sum((pred - x_next) ** 2, axis=1))
    still = np.mean(np.sum((x - x_next) ** 2, axis=1))
    assert err < 0.1 * still, (err, still)
    # and it is equivariant under random moves and turns of the plane
    eq = cnn.equivariance_error(model, model.frame, x[:256], u[:256],
                                torch.Generator().manual_seed(0))
    assert eq["max"] < 1e-4, eq
