"""Learned dynamics models on a cartan frame: the paper's equivariant Delta F and a plain baseline.

Both models predict the state change ``delta = x' - x`` and share one interface (mbrl-lib style:
a bare network, :class:`MLP`, inside a wrapper that owns the input/output handling)::

    model = cartan.nn.EquivariantDynamics("specs/car.yaml", hidden_layers=2, width=64)
    model.fit_normalization(x, u, x_next)    # input/target mean and std from training data
    loss = model.loss(x, u, x_next)          # the training loss (MSE, normalized space)
    x_pred = model.predict_next(x, u)        # x + delta
    model.save("car.pt")
    model = cartan.nn.load("car.pt", frame="specs/car.yaml")

:class:`PlainDynamics` feeds ``concat(x, u)`` to the network and reads the delta straight off it.

:class:`EquivariantDynamics` wraps a torch frame module (anything :func:`cartan.load_frame`
accepts, or a module object): the network sees only ``canonicalize(x, u) = (rho(x),
psi_{gamma(x)}(u))`` and predicts ``delta_bar`` in the frame of the cross-section; the returned
delta is ``reconstruct(x, delta_bar) = phi_{gamma(x)}^-1(delta_bar + phi_{gamma(x)}(x)) - x``, the
paper's Delta F (Section 3, eq. delta-F). Its normalization statistics are computed in reduced
coordinates (on ``canonicalize`` outputs, and on ``reduce_delta(x, x' - x)`` for targets), so the
normalization is itself a function of invariants and the model stays exactly G-equivariant:
``F(phi_g x, psi_g u) = phi_g F(x, u)`` for every g.

Saving: :meth:`Dynamics.save` stores the weights, the normalization, the configuration and the
frame's identity (its spec name and the spec's content hash, ``SPEC``/``SPEC_SHA256``; a hash of
the module's source for a module without them); :func:`load` rebuilds the model and refuses a
frame of a different spec. ``torch.save(model)`` works too: the frame is pickled as a reference
(its file, else its module name) and re-loaded, and checked, when unpickled.

Weights: PyTorch's default ``nn.Linear`` initialization; pass ``generator=torch.Generator()``
seeded by the caller to draw it without the global RNG. Activation: SiLU by default (``relu``
and ``tanh`` are available; the paper's d3rlpy models used ReLU).
"""

from __future__ import annotations

import hashlib
import inspect
import io
import math
import os
import pickle
from pathlib import Path
from types import ModuleType

import torch
from torch import nn

from . import __version__
from .errors import CartanError
from .files import write_atomic
from .loader import load_frame

__all__ = [
    "MLP",
    "Dynamics",
    "PlainDynamics",
    "EquivariantDynamics",
    "load",
    "frame_identity",
    "sample_group",
    "equivariance_error",
    "count_parameters",
]

FORMAT = "cartan.nn/1"
_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}
_MIN_STD = 1e-6  # a dimension whose spread is below this is left unscaled (e.g. constant goals)
_MODEL_NAMES = ("STATE_NAMES", "CONTROL_NAMES", "REDUCED_NAMES", "canonicalize", "reconstruct",
                "reduce_delta")  # what EquivariantDynamics uses of a frame module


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


def _std(a: torch.Tensor) -> torch.Tensor:
    s = a.std(dim=0, unbiased=False)
    return torch.where(s < _MIN_STD, torch.ones_like(s), s)


class Dynamics(nn.Module):
    """Shared machinery: the network, normalization buffers, ``forward``, ``predict_next``,
    ``loss`` and ``save``.

    Subclasses define ``_features(x, u)`` (un-normalized network input), ``_target(x, x_next)``
    (un-normalized training target), ``_to_delta(x, out)`` (network output, un-normalized, to
    the state change) and ``config()`` (the constructor's keyword arguments but the frame).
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

    def config(self) -> dict:
        raise NotImplementedError

    # --- public interface ----------------------------------------------------------------
    def _cast(self, *arrays):
        ref = self.in_mean
        return tuple(torch.as_tensor(a, dtype=ref.dtype, device=ref.device) for a in arrays)

    @torch.no_grad()
    def fit_normalization(self, x, u, x_next) -> "Dynamics":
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

    def forward(self, x, u) -> torch.Tensor:
        """Predicted state change ``delta = x' - x``; x (..., n), u (..., m) -> (..., n)."""
        x, u = self._cast(x, u)
        z = (self._features(x, u) - self.in_mean) / self.in_std
        out = self.net(z) * self.out_std + self.out_mean
        return self._to_delta(x, out)

    def predict_next(self, x, u) -> torch.Tensor:
        """Predicted next state ``x + delta``."""
        x, u = self._cast(x, u)
        return x + self.forward(x, u)

    def describe(self) -> dict:
        return {"kind": self.kind, "in_dim": self.net.in_dim, "out_dim": self.net.out_dim,
                "hidden_layers": self.hidden_layers, "width": self.width,
                "activation": self.activation, "parameters": count_parameters(self)}

    # --- saving ----------------------------------------------------------------------------
    def _frame_identity(self) -> dict | None:
        return None

    def save(self, path: str | os.PathLike) -> Path:
        """Write weights, normalization, configuration and frame identity to ``path`` (atomically;
        read it back with :func:`load`)."""
        saved_as = next(c.__name__ for c in type(self).__mro__ if c.__name__ in _CLASSES)
        payload = {"format": FORMAT, "cartan": __version__, "class": saved_as,
                   "config": self.config(), "frame": self._frame_identity(),
                   "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()}}
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        return write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, frame=None) -> "Dynamics":
        """:func:`load`, checking that the file holds a ``cls``."""
        model = load(path, frame)
        if not isinstance(model, cls):
            raise CartanError(f"error: {path} holds a {type(model).__name__}, not a {cls.__name__}")
        return model


class PlainDynamics(Dynamics):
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

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "hidden_layers": self.hidden_layers,
                "width": self.width, "activation": self.activation}


def _frame_module(frame) -> ModuleType:
    """A module object is used as given (it must have what the model uses); anything else goes
    through :func:`cartan.load_frame`."""
    if not isinstance(frame, ModuleType):
        return load_frame(frame, "torch")
    lacking = [name for name in _MODEL_NAMES if not hasattr(frame, name)]
    if lacking:
        raise CartanError(f"error: {frame.__name__} is not a cartan torch frame module: it lacks "
                          f"{', '.join(lacking)}")
    return frame


def frame_identity(frame: ModuleType) -> dict:
    """``{"spec", "sha256"}``: the frame's spec name and content hash (``SPEC``, ``SPEC_SHA256``);
    for a module without them, its name and the sha256 of its source."""
    if hasattr(frame, "SPEC_SHA256"):
        return {"spec": frame.SPEC, "sha256": frame.SPEC_SHA256}
    file = getattr(frame, "__file__", None)
    source = Path(file).read_bytes() if file else inspect.getsource(frame).encode()
    return {"spec": frame.__name__, "sha256": hashlib.sha256(source).hexdigest()}


class EquivariantDynamics(Dynamics):
    """The paper's Delta F on a cartan torch frame (any spec, any sizes).

    Network input: ``concat(canonicalize(x, u))`` (len(REDUCED_NAMES) + m); network output:
    ``delta_bar`` (n); returned delta: ``frame.reconstruct(x, delta_bar)``. Targets:
    ``frame.reduce_delta(x, x' - x)``.
    """

    kind = "symmetric"

    def __init__(self, frame, hidden_layers: int, width: int, activation: str = "silu",
                 generator: torch.Generator | None = None):
        frame = _frame_module(frame)
        n, m, k = len(frame.STATE_NAMES), len(frame.CONTROL_NAMES), len(frame.REDUCED_NAMES)
        super().__init__(k + m, n, n, m, hidden_layers, width, activation, generator)
        self.frame = frame
        self.frame_name = frame.__name__

    def _features(self, x, u):
        reduced, control = self.frame.canonicalize(x, u)
        return torch.cat([reduced, control], dim=-1)

    def _target(self, x, x_next):
        return self.frame.reduce_delta(x, x_next - x)

    def _to_delta(self, x, out):
        return self.frame.reconstruct(x, out)

    def config(self) -> dict:
        return {"hidden_layers": self.hidden_layers, "width": self.width,
                "activation": self.activation}

    def _frame_identity(self) -> dict:
        return frame_identity(self.frame)

    def describe(self) -> dict:
        d = super().describe()
        d["frame"] = self.frame_name
        return d

    # pickling (torch.save(model)): the frame travels as a reference and is re-loaded
    def __getstate__(self):
        state = super().__getstate__()
        state["frame"] = getattr(self.frame, "__file__", None) or self.frame.__name__
        state["_frame_identity_saved"] = frame_identity(self.frame)
        return state

    def __setstate__(self, state):
        expected = state.pop("_frame_identity_saved")
        ref = state["frame"]
        state["frame"] = load_frame(ref, "torch")
        super().__setstate__(state)
        _check_identity(expected, self.frame, ref)


def _check_identity(expected: dict, frame: ModuleType, where) -> None:
    got = frame_identity(frame)
    if got["sha256"] != expected["sha256"]:
        raise CartanError(
            f"error: the model was trained on the frame of {expected['spec']} (sha256 "
            f"{expected['sha256'][:12]}...), but {where} is the frame of {got['spec']} "
            f"(sha256 {got['sha256'][:12]}...); pass the frame the model was trained on")


_CLASSES = {cls.__name__: cls for cls in (PlainDynamics, EquivariantDynamics)}


def load(path: str | os.PathLike, frame=None) -> Dynamics:
    """A model written by :meth:`Dynamics.save`. An equivariant model needs its ``frame`` (a
    spec, a generated file, a module name or a module) and refuses one of another spec."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise CartanError(f"error: cannot read a cartan model from {path}: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CartanError(f"error: {path} is not a cartan model file (expected format {FORMAT})")
    cls = _CLASSES.get(payload.get("class"))
    if cls is None:
        raise CartanError(f"error: {path} holds an unknown model class {payload.get('class')!r}; "
                          f"expected one of {', '.join(_CLASSES)}")
    saved = payload["frame"]
    if cls is PlainDynamics:
        if frame is not None:
            raise CartanError(f"error: {path} holds a PlainDynamics model, which has no frame")
        model = PlainDynamics(**payload["config"])
    else:
        if frame is None:
            raise CartanError(f"error: {path} holds an EquivariantDynamics model trained on the "
                              f"frame of {saved['spec']}; pass frame= (that spec, its generated "
                              f"module or file)")
        module = _frame_module(frame)
        _check_identity(saved, module, frame if isinstance(frame, (str, os.PathLike)) else module.__name__)
        model = EquivariantDynamics(module, **payload["config"])
    model.to(payload["state_dict"]["in_mean"].dtype)  # the dtype it was saved in
    model.load_state_dict(payload["state_dict"])
    return model


# ---------------------------------------------------------------------------------------------
# equivariance
# ---------------------------------------------------------------------------------------------


def sample_group(frame, batch: int, generator: torch.Generator, scale: float = 1.0,
                 dtype=torch.float64) -> torch.Tensor:
    """Random group elements per the frame's ``PARAM_KINDS``: angle ~ U(-pi, pi), real ~
    N(0, scale^2), positive ~ exp(U(-1, 1)), a quaternion (four columns) uniform on SO(3) with
    w >= 0. Returns (batch, len(PARAM_NAMES))."""
    cols = []
    while len(cols) < len(frame.PARAM_KINDS):
        kind = frame.PARAM_KINDS[len(cols)]
        if kind == "quaternion":
            q = torch.randn(batch, 4, generator=generator, dtype=dtype)
            q = q / q.norm(dim=1, keepdim=True)
            cols += torch.where(q[:, :1] < 0, -q, q).unbind(-1)
            continue
        r = torch.rand(batch, generator=generator, dtype=dtype)
        if kind == "angle":
            cols.append((2 * r - 1) * math.pi)
        elif kind == "positive":
            cols.append(torch.exp(2 * r - 1))
        else:
            cols.append(torch.randn(batch, generator=generator, dtype=dtype) * scale)
    return torch.stack(cols, dim=-1)


@torch.no_grad()
def equivariance_error(model: Dynamics, frame, x, u, generator: torch.Generator,
                       n_group: int = 8, scale: float = 1.0) -> dict:
    """|F(phi_g x, psi_g u) - phi_g F(x, u)| (max over state dims) for ``n_group`` random g per
    sample, F = ``model.predict_next``, g drawn from ``frame`` (a module, or anything
    :func:`cartan.load_frame` accepts). Returns ``{"mean", "max", "relative"}`` over all (g, x),
    ``relative`` = mean error / mean |phi_g F(x, u)|. Computed in the model's dtype."""
    if not isinstance(frame, ModuleType):
        frame = load_frame(frame, "torch")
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
