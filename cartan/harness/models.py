"""The harness's dynamics models: :mod:`cartan.nn` under the names the harness has always used.

``BaselineModel`` is :class:`cartan.nn.PlainDynamics`, ``SymmetricModel`` builds a
:class:`cartan.nn.EquivariantDynamics`, ``DynamicsModel`` is :class:`cartan.nn.Dynamics`.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from types import ModuleType

from cartan import nn as _nn
from cartan.nn import MLP, count_parameters, sample_group

DynamicsModel = _nn.Dynamics
BaselineModel = _nn.PlainDynamics

__all__ = [
    "MLP",
    "DynamicsModel",
    "BaselineModel",
    "SymmetricModel",
    "load_frame_module",
    "sample_group",
    "equivariance_error",
    "count_parameters",
]


def load_frame_module(name_or_path: str | ModuleType) -> ModuleType:
    """A generated torch module, by module name (``generated.parking_torch``) or file path.

    A module name that is not importable is also looked up as a file (``generated/<x>.py``)
    under the current folder and the repository root."""
    if isinstance(name_or_path, ModuleType):
        return name_or_path
    text = str(name_or_path)
    if text.endswith(".py") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.exists():
            raise FileNotFoundError(f"generated module {path} does not exist")
        modname = f"_cartan_frame_{path.stem}"
        spec = importlib.util.spec_from_file_location(modname, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    try:
        return importlib.import_module(text)
    except ModuleNotFoundError:
        # not importable (repo root not on sys.path): look for the file under the current
        # folder and the repository root, e.g. generated/parking_torch.py
        rel = Path(*text.split(".")).with_suffix(".py")
        for root in (Path.cwd(), Path(__file__).resolve().parents[2]):
            if (root / rel).exists():
                return load_frame_module(str(root / rel))
        raise


class SymmetricModel(_nn.EquivariantDynamics):
    def __init__(self, frame_module, hidden_layers: int, width: int, activation: str = "silu",
                 generator=None):
        super().__init__(load_frame_module(frame_module), hidden_layers, width, activation,
                         generator)


def equivariance_error(model, frame_module, x, u, generator, n_group: int = 8,
                       scale: float = 1.0) -> dict:
    return _nn.equivariance_error(model, load_frame_module(frame_module), x, u, generator,
                                  n_group, scale)
