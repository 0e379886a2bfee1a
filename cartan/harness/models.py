"""Dynamics models for the harness: a plain MLP baseline and the paper's symmetric Delta F.

Both models predict the state change ``delta = x' - x`` and expose the same interface
(mbrl-lib style: a bare network inside a wrapper that owns the input/output handling):

* ``fit_normalization(x, u, x_next)``: fit the input/target normalization on training data;
* ``prepare(x, u, x_next) -> (inputs, targets)``: the network's normalized inputs and
  normalized targets, the space the training loss (MSE) lives in;
* ``forward(x, u) -> delta`` and ``predict_next(x, u) = x + delta``.

``BaselineModel`` feeds ``concat(x, u)`` to the network and reads the delta straight off it.

``SymmetricModel`` wraps any cartan-generated torch module (``generated/<stem>_torch.py``): the
network sees only ``canonicalize(x, u) = (rho(x), psi_{gamma(x)}(u))`` and predicts
``delta_bar`` in the frame of the cross-section; the returned delta is
``reconstruct(x, delta_bar) = phi_{gamma(x)}^-1(delta_bar + phi_{gamma(x)}(x)) - x``, the paper's
Delta F (Section 3, eq. delta-F). Its normalization statistics are computed in reduced
coordinates (on ``canonicalize`` outputs, and on ``reduce_delta(x, x' - x)`` for targets), so
the normalization is itself a function of invariants and the model stays exactly
G-equivariant: ``F(phi_g x, psi_g u) = phi_g F(x, u)`` for every g.

Weights: PyTorch's default ``nn.Linear`` initialization; pass ``generator=torch.Generator()``
seeded by the caller to draw it without the global RNG (the experiment runner always does).

Activation: SiLU by default (``activation="relu"`` is available; the paper's d3rlpy models used
ReLU). Nothing here is environment-specific: sizes come from the generated module's
``STATE_NAMES``, ``CONTROL_NAMES`` and ``REDUCED_NAMES``.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from pathlib import Path
from types import ModuleType

import torch
from torch import nn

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

_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}
_MIN_STD = 1e-6  # a dimension whose spread is below this is left unscaled (e.g. constant goals)


class MLP(nn.Module):
    """``hidden_layers`` hidden layers of ``width`` units with SiLU (or ReLU/tanh) between them."""

    def __init__(self, in_dim: int, out_dim: int, hidden_layers: int, width: int,
                 activation: str = "silu"):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; valid: {', '.join(_ACTIVATIONS)}")
        layers: list[nn.Module] = []
        d = in_dim
        for _ in range(hidden_layers):
            layers += [nn.Linear(d, width), _ACTIVATIONS[activation]()]
            d = width
        layers.append(nn.Linear(d, out_dim))
        self.layers = nn.Sequential(*layers)
        self.in_dim, self.out_dim = in_dim, out_dim

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """PyTorch's default ``nn.Linear`` initialization, drawn from ``generator`` (no global RNG
        when a generator is given)."""
        for layer in self.layers:
            if isinstance(layer, nn.Linear):
                nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
                bound = 1.0 / math.sqrt(layer.in_features)
                nn.init.uniform_(layer.bias, -bound, bound, generator=generator)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.layers(z)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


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


def _std(a: torch.Tensor) -> torch.Tensor:
    s = a.std(dim=0, unbiased=False)
    return torch.where(s < _MIN_STD, torch.ones_like(s), s)


class DynamicsModel(nn.Module):
    """Shared machinery: the network, normalization buffers, ``forward`` and ``predict_next``.

    Subclasses define ``_features(x, u)`` (un-normalized network input), ``_target(x, x_next)``
    (un-normalized training target) and ``_to_delta(x, out)`` (network output, un-normalized,
    to the state change).
    """

    kind = "model"

    def __init__(self, in_dim: int, out_dim: int, n: int, m: int, hidden_layers: int, width: int,
                 activation: str = "silu", generator: torch.Generator | None = None):
        super().__init__()
        self.n, self.m = n, m
        self.hidden_layers, self.width, self.activation = hidden_layers, width, activation
        self.net = MLP(in_dim, out_dim, hidden_layers, width, activation)
        if generator is not None:
            self.net.reset_parameters(generator)
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        self.register_buffer("out_mean", torch.zeros(out_dim))
        self.register_buffer("out_std", torch.ones(out_dim))

    # --- subclass hooks ------------------------------------------------------------------
    def _features(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _target(self, x: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _to_delta(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    # --- public interface ----------------------------------------------------------------
    def _cast(self, *arrays):
        ref = self.in_mean
        return tuple(torch.as_tensor(a, dtype=ref.dtype, device=ref.device) for a in arrays)

    @torch.no_grad()
    def fit_normalization(self, x, u, x_next) -> "DynamicsModel":
        """Fit input and target mean/std on training data (stored as buffers)."""
        x, u, x_next = self._cast(x, u, x_next)
        f = self._features(x, u)
        t = self._target(x, x_next)
        self.in_mean.copy_(f.mean(dim=0))
        self.in_std.copy_(_std(f))
        self.out_mean.copy_(t.mean(dim=0))
        self.out_std.copy_(_std(t))
        return self

    @torch.no_grad()
    def prepare(self, x, u, x_next) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized network inputs and normalized targets for a batch of transitions."""
        x, u, x_next = self._cast(x, u, x_next)
        z = (self._features(x, u) - self.in_mean) / self.in_std
        t = (self._target(x, x_next) - self.out_mean) / self.out_std
        return z, t

    def loss(self, x, u, x_next) -> torch.Tensor:
        """MSE between the network's output and the normalized target (the training loss)."""
        z, t = self.prepare(x, u, x_next)
        return torch.mean((self.net(z) - t) ** 2)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Predicted state change ``delta = x' - x``; x (..., n), u (..., m) -> (..., n)."""
        z = (self._features(x, u) - self.in_mean) / self.in_std
        out = self.net(z) * self.out_std + self.out_mean
        return self._to_delta(x, out)

    def predict_next(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + self.forward(x, u)

    def describe(self) -> dict:
        return {"kind": self.kind, "in_dim": self.net.in_dim, "out_dim": self.net.out_dim,
                "hidden_layers": self.hidden_layers, "width": self.width,
                "activation": self.activation, "parameters": count_parameters(self)}


class BaselineModel(DynamicsModel):
    """MLP on ``concat(x, u)`` predicting ``x' - x``; normalization on raw inputs and deltas."""

    kind = "baseline"

    def __init__(self, n: int, m: int, hidden_layers: int, width: int, activation: str = "silu",
                 generator: torch.Generator | None = None):
        super().__init__(n + m, n, n, m, hidden_layers, width, activation, generator)

    def _features(self, x, u):
        return torch.cat([x, u], dim=-1)

    def _target(self, x, x_next):
        return x_next - x

    def _to_delta(self, x, out):
        return out


class SymmetricModel(DynamicsModel):
    """The paper's Delta F on a cartan-generated frame module (any module, any sizes).

    Network input: ``concat(canonicalize(x, u))`` (len(REDUCED_NAMES) + m); network output:
    ``delta_bar`` (n); returned delta: ``frame.reconstruct(x, delta_bar)``. Targets:
    ``frame.reduce_delta(x, x' - x)``.
    """

    kind = "symmetric"

    def __init__(self, frame_module, hidden_layers: int, width: int, activation: str = "silu",
                 generator: torch.Generator | None = None):
        frame = load_frame_module(frame_module)
        for attr in ("STATE_NAMES", "CONTROL_NAMES", "REDUCED_NAMES", "canonicalize",
                     "reconstruct", "reduce_delta"):
            if not hasattr(frame, attr):
                raise TypeError(f"{getattr(frame, '__name__', frame)!r} is not a cartan-generated "
                                f"torch module (no {attr})")
        n, m, k = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES), len(frame.REDUCED_NAMES)
        super().__init__(k + m, n, n, m, hidden_layers, width, activation, generator)
        self.frame = frame
        self.frame_name = getattr(frame, "__name__", "frame")

    def _features(self, x, u):
        reduced, control = self.frame.canonicalize(x, u)
        return torch.cat([reduced, control], dim=-1)

    def _target(self, x, x_next):
        return self.frame.reduce_delta(x, x_next - x)

    def _to_delta(self, x, out):
        return self.frame.reconstruct(x, out)

    def describe(self) -> dict:
        d = super().describe()
        d["frame"] = self.frame_name
        return d


# ---------------------------------------------------------------------------------------------
# equivariance
# ---------------------------------------------------------------------------------------------


def sample_group(frame_module, batch: int, generator: torch.Generator, scale: float = 1.0,
                 dtype=torch.float64) -> torch.Tensor:
    """Random group elements per ``PARAM_KINDS``: angle ~ U(-pi, pi), real ~ N(0, scale^2),
    positive ~ exp(U(-1, 1)). Returns (batch, len(PARAM_NAMES))."""
    frame = load_frame_module(frame_module)
    cols = []
    for kind in frame.PARAM_KINDS:
        r = torch.rand(batch, generator=generator, dtype=dtype)
        if kind == "angle":
            cols.append((2 * r - 1) * math.pi)
        elif kind == "positive":
            cols.append(torch.exp(2 * r - 1))
        else:
            cols.append(torch.randn(batch, generator=generator, dtype=dtype) * scale)
    return torch.stack(cols, dim=-1)


@torch.no_grad()
def equivariance_error(model: DynamicsModel, frame_module, x, u, generator: torch.Generator,
                       n_group: int = 8, scale: float = 1.0) -> dict:
    """|F(phi_g x, psi_g u) - phi_g F(x, u)| (max over state dims) for ``n_group`` random g per
    sample, F = ``model.predict_next``. Returns ``{"mean", "max", "relative"}`` over all (g, x),
    ``relative`` = mean error / mean |phi_g F(x, u)|. Computed in the model's dtype."""
    frame = load_frame_module(frame_module)
    x, u = model._cast(x, u)
    fx = model.predict_next(x, u)
    errs, mags = [], []
    for _ in range(n_group):
        g = sample_group(frame, x.shape[0], generator, scale, dtype=x.dtype)
        gx, gu = frame.phi(g, x), frame.psi(g, u)
        lhs = model.predict_next(gx, gu)
        rhs = frame.phi(g, fx)
        errs.append((lhs - rhs).abs().amax(dim=-1))
        mags.append(rhs.abs().amax(dim=-1))
    e = torch.cat(errs)
    mag = torch.cat(mags).mean().clamp_min(1e-300)
    return {"mean": float(e.mean()), "max": float(e.max()), "relative": float(e.mean() / mag)}
