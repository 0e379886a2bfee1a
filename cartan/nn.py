"""Learned dynamics models on a cartan frame: the paper's equivariant Delta F and a plain baseline,
each as one deterministic network or as a probabilistic ensemble.

Every model predicts the state change ``delta = x' - x`` and shares one interface (mbrl-lib
style: a bare network inside a wrapper that owns the input/output handling)::

    model = cartan.nn.EquivariantDynamics("specs/car.yaml", hidden_layers=2, width=64)
    model.fit_normalization(x, u, x_next)    # input/target mean and std from training data
    z, t = model.prepare(x, u, x_next)       # normalized network inputs and targets
    loss = model.training_loss(z[idx], t[idx])  # idx (B,), or (members, B) for an ensemble
    x_pred = model.predict_next(x, u)        # x + delta
    model.save("car.pt")
    model = cartan.nn.load("car.pt", frame="specs/car.yaml")

Four models, two inputs times two likelihoods:

==========================  ===============================  ===========================
network input               deterministic (MSE)              ensemble (Gaussian NLL)
==========================  ===============================  ===========================
``concat(x, u)``            :class:`PlainDynamics`           :class:`ProbabilisticEnsemble`
``canonicalize(x, u)``      :class:`EquivariantDynamics`     :class:`EquivariantEnsemble`
==========================  ===============================  ===========================

The equivariant models wrap a torch frame module (anything :func:`cartan.load_frame` accepts,
or a module object): the network sees only ``canonicalize(x, u) = (rho(x), psi_{gamma(x)}(u))``
and predicts ``delta_bar`` in the frame of the cross-section; the returned delta is
``reconstruct(x, delta_bar) = phi_{gamma(x)}^-1(delta_bar + phi_{gamma(x)}(x)) - x``, the
paper's Delta F (Section 3, eq. delta-F). Their normalization statistics are computed in
reduced coordinates (on ``canonicalize`` outputs, and on ``reduce_delta(x, x' - x)`` for
targets), so the normalization is itself a function of invariants and the model stays exactly
G-equivariant: ``F(phi_g x, psi_g u) = phi_g F(x, u)`` for every g.

Ensembles (the paper's authors' d3rlpy ``ProbabilisticEnsembleDynamics``, after PETS): ``members``
independent MLPs with ReLU, batched in one network (weights with a leading member axis, one
``baddbmm`` per layer, no Python loop over members; benchmarks/results/ensemble_step.md has what
an update costs next to the deterministic model's and a loop's). Each member outputs a
mean and a log-variance per output dimension (normalized units); the log-variance is kept
between learnable soft bounds, ``logvar = max - softplus(max - raw)`` then ``min +
softplus(logvar - min)`` (``max_logvar`` starts at 0.5, ``min_logvar`` at -10), and the loss
adds ``0.01 (sum max_logvar - sum min_logvar)`` so the bounds tighten to the data.
``forward(x, u)`` is the ensemble's mean delta (a drop-in for every deterministic consumer);
``predict_distribution(x, u)`` gives the mixture's mean and covariance in state coordinates.

:class:`EquivariantEnsemble` forms the mixture in the reduced frame, where the members live
(mean of the members' ``delta_bar``; covariance: mean of their diagonal covariances plus the
covariance of their means), and maps it to state coordinates once: mean ``reconstruct(x,
mean delta_bar)``, covariance ``J Sigma_bar J^T`` with ``J = d reconstruct(x, delta_bar) /
d delta_bar`` at the mean (forward-mode autograd through the generated code, exact). The mean is
therefore exactly equivariant for every action, and the covariance transforms as
``Sigma(phi_g x, psi_g u) = D Sigma(x, u) D^T`` with ``D`` the Jacobian of ``phi_g`` at the
predicted next state. For an affine action (every shipped spec: ``reconstruct`` is linear in
``delta_bar``) ``J`` does not depend on ``delta_bar``, so this is exactly the mixture of the
members' transported Gaussians: mean of the reconstructed member deltas, mean of ``J diag(var_i)
J^T`` plus the covariance of the reconstructed means.

Training hook, the same for all four: ``prepare(x, u, x_next) -> (z, t)`` on the whole training
set once, then per update ``training_loss(z_batch, t_batch)`` with ``z_batch = z[idx]``; for a
model with ``members > 1`` ``idx`` is ``(members, B)`` (each member its own minibatch), else
``(B,)``. Optimize ``model.parameters_to_train()`` (= ``model.net.parameters()``; for an
ensemble it includes the log-variance bounds).

Saving: :meth:`Dynamics.save` stores the weights, the normalization, the configuration, the
frame's identity (its spec name and the spec's content hash, ``SPEC``/``SPEC_SHA256``; a hash of
the module's source for a module without them) and a sha256 of all of it; :func:`load` checks the
file as data (configuration against the class, bounded; weights against the configuration and the
checksum) before building anything, rebuilds the model and refuses a frame of a different spec. ``torch.save(model)`` works too: the frame is pickled as a reference
(its file, else its module name) and re-loaded, and checked, when unpickled.

Weights: PyTorch's default ``nn.Linear`` initialization (each ensemble member's drawn like one
``nn.Linear``); pass ``generator=torch.Generator()`` seeded by the caller to draw it without the
global RNG. Activation: SiLU by default for the deterministic models, ReLU for the ensembles (the
paper's d3rlpy models used ReLU); ``relu``, ``silu`` and ``tanh`` are available for all.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import io
import json
import math
import numbers
import os
import pickle
import re
import stat
from pathlib import Path
from types import ModuleType

import torch
import torch.autograd.forward_ad as fwAD
from torch import nn
from torch.nn import functional as tnf

from . import __version__, circle
from .errors import CartanError
from .files import write_atomic
from .loader import load_frame

__all__ = [
    "MLP",
    "EnsembleMLP",
    "Dynamics",
    "PlainDynamics",
    "EquivariantDynamics",
    "ProbabilisticEnsemble",
    "EquivariantEnsemble",
    "load",
    "frame_identity",
    "reconstruct_jacobian",
    "group_scale",
    "sample_group",
    "transform_batch",
    "equivariance_error",
    "count_parameters",
    "content_digest",
]

FORMAT = "cartan.nn/2"  # written; read: READ_FORMATS
READ_FORMATS = ("cartan.nn/1", FORMAT)  # /1: files from before the checksum (no sha256)
_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}
_MIN_STD = 1e-6  # a dimension whose spread is below this is left unscaled (e.g. constant goals)
_MODEL_NAMES = ("STATE_NAMES", "CONTROL_NAMES", "REDUCED_NAMES", "canonicalize", "reconstruct",
                "reduce_delta")  # what EquivariantDynamics uses of a frame module
MAX_LOGVAR_INIT, MIN_LOGVAR_INIT = 0.5, -10.0  # PETS' initial soft bounds (normalized units)
LOGVAR_BOUND_WEIGHT = 0.01  # weight of sum(max_logvar) - sum(min_logvar) in the ensemble loss


def _check_activation(activation: str) -> None:
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; valid: {', '.join(_ACTIVATIONS)}")


class MLP(nn.Module):
    """``hidden_layers`` hidden layers of ``width`` units with SiLU (or ReLU/tanh) between them."""

    def __init__(self, in_dim: int, out_dim: int, hidden_layers: int, width: int,
                 activation: str = "silu"):
        super().__init__()
        _check_activation(activation)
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


class EnsembleMLP(nn.Module):
    """``members`` independent MLPs computed together: layer l holds ``weight_l`` (members, in,
    out) and ``bias_l`` (members, out), and runs as one batched matrix product.

    ``forward(z)``: z (B, in_dim) (every member sees the same rows) or (members, B, in_dim) (each
    member its own rows) -> (members, B, out_dim).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_layers: int, width: int, members: int,
                 activation: str = "relu"):
        super().__init__()
        _check_activation(activation)
        if int(members) < 1:
            raise ValueError(f"members must be a positive integer, got {members}")
        dims = [in_dim] + [width] * hidden_layers + [out_dim]
        self.weights = nn.ParameterList(nn.Parameter(torch.empty(members, a, b))
                                        for a, b in zip(dims[:-1], dims[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.empty(members, b)) for b in dims[1:])
        self.activation = _ACTIVATIONS[activation]()
        self.in_dim, self.out_dim, self.members = in_dim, out_dim, int(members)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Each member's layer as PyTorch's default ``nn.Linear``: weight and bias uniform in
        +-1/sqrt(fan_in) (what kaiming_uniform(a=sqrt(5)) gives), drawn from ``generator``."""
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.uniform_(-bound, bound, generator=generator)
            b.uniform_(-bound, bound, generator=generator)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        h = z
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if h.dim() == 2:  # shared input rows: broadcast over members
                h = torch.matmul(h, w) + b.unsqueeze(1)
            else:
                h = torch.baddbmm(b.unsqueeze(1), h, w)
            if i < last:
                h = self.activation(h)
        return h


class _GaussianEnsembleNet(nn.Module):
    """:class:`EnsembleMLP` with 2 * out_dim outputs read as (mean, raw log-variance), and the
    learnable soft bounds ``max_logvar``, ``min_logvar`` (out_dim,) on the log-variance.

    ``forward(z)`` -> (mean, logvar), each (members, B, out_dim), normalized units.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_layers: int, width: int, members: int,
                 activation: str):
        super().__init__()
        self.body = EnsembleMLP(in_dim, 2 * out_dim, hidden_layers, width, members, activation)
        self.max_logvar = nn.Parameter(torch.full((out_dim,), MAX_LOGVAR_INIT))
        self.min_logvar = nn.Parameter(torch.full((out_dim,), MIN_LOGVAR_INIT))
        self.in_dim, self.out_dim, self.members = in_dim, out_dim, members

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        self.body.reset_parameters(generator)
        with torch.no_grad():
            self.max_logvar.fill_(MAX_LOGVAR_INIT)
            self.min_logvar.fill_(MIN_LOGVAR_INIT)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.body(z).split(self.out_dim, dim=-1)
        logvar = self.max_logvar - tnf.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + tnf.softplus(logvar - self.min_logvar)
        return mean, logvar

    def bound_penalty(self) -> torch.Tensor:
        return LOGVAR_BOUND_WEIGHT * (self.max_logvar.sum() - self.min_logvar.sum())


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _std(a: torch.Tensor) -> torch.Tensor:
    s = a.std(dim=0, unbiased=False)
    return torch.where(s < _MIN_STD, torch.ones_like(s), s)


class Dynamics(nn.Module):
    """Shared machinery: the network, normalization buffers, ``forward``, ``predict_next``,
    ``prepare``, ``training_loss``, ``loss`` and ``save``.

    Subclasses define ``_features(x, u)`` (un-normalized network input), ``_target(x, x_next)``
    (un-normalized training target), ``_to_delta(x, out)`` (network output, un-normalized, to
    the state change) and ``config()`` (the constructor's keyword arguments but the frame).
    ``members`` is 1 for a deterministic model (``net`` an :class:`MLP`).

    ``angles``: the indices of the state's angle components (:mod:`cartan.circle`): an
    equivariant model's are its frame's, a plain model's are given (``angles=``). Their
    predictions are wrapped to (-pi, pi] and their deltas taken on the circle.
    """

    kind = "model"
    members = 1
    angles: tuple = ()

    def __init__(self, in_dim: int, out_dim: int, n: int, m: int, hidden_layers: int, width: int,
                 activation: str = "silu", generator: torch.Generator | None = None):
        super().__init__()
        self.n, self.m = n, m
        self.hidden_layers, self.width, self.activation = hidden_layers, width, activation
        self.net = self._build_net(in_dim, out_dim)
        if generator is not None:
            self.net.reset_parameters(generator)
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        self.register_buffer("out_mean", torch.zeros(out_dim))
        self.register_buffer("out_std", torch.ones(out_dim))

    def _build_net(self, in_dim: int, out_dim: int) -> nn.Module:
        return MLP(in_dim, out_dim, self.hidden_layers, self.width, self.activation)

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

    def parameters_to_train(self) -> list[nn.Parameter]:
        """What the optimizer updates: ``self.net``'s parameters (for an ensemble these include
        the log-variance bounds); the normalization buffers are not parameters."""
        return list(self.net.parameters())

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
        """Normalized network inputs z (N, in_dim) and normalized targets t (N, out_dim) for a
        batch of transitions x (N, n), u (N, m), x_next (N, n)."""
        x, u, x_next = self._cast(x, u, x_next)
        z = (self._features(x, u) - self.in_mean) / self.in_std
        t = (self._target(x, x_next) - self.out_mean) / self.out_std
        return z, t

    def training_loss(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The scalar training loss on prepared rows: the MSE between ``net(z)`` and ``t``,
        z (B, in_dim), t (B, out_dim) (a leading member axis of length 1 is accepted)."""
        return torch.mean((self.net(z) - t) ** 2)

    def loss(self, x, u, x_next) -> torch.Tensor:
        """``training_loss`` on the transitions (x, u, x_next), every member on the same rows."""
        z, t = self.prepare(x, u, x_next)
        return self.training_loss(z, t)

    def forward(self, x, u) -> torch.Tensor:
        """Predicted state change ``delta = x' - x``; x (..., n), u (..., m) -> (..., n)."""
        x, u = self._cast(x, u)
        z = (self._features(x, u) - self.in_mean) / self.in_std
        out = self.net(z) * self.out_std + self.out_mean
        return self._to_delta(x, out)

    def predict_next(self, x, u) -> torch.Tensor:
        """Predicted next state ``x + delta``, angle components wrapped to (-pi, pi]."""
        x, u = self._cast(x, u)
        return circle.on_circle(x + self.forward(x, u), self.angles)

    def describe(self) -> dict:
        return {"kind": self.kind, "in_dim": self.net.in_dim, "out_dim": self.net.out_dim,
                "hidden_layers": self.hidden_layers, "width": self.width,
                "activation": self.activation, "members": self.members,
                "parameters": count_parameters(self)}

    # --- saving ----------------------------------------------------------------------------
    def _frame_identity(self) -> dict | None:
        return None

    def save(self, path: str | os.PathLike) -> Path:
        """Write weights, normalization, configuration, frame identity and their checksum
        (``sha256``, :func:`content_digest`) to ``path`` (atomically; read it back with :func:`load`)."""
        saved_as = next(c.__name__ for c in type(self).__mro__ if c.__name__ in _CLASSES)
        config, frame = self.config(), self._frame_identity()
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        payload = {"format": FORMAT, "cartan": __version__, "class": saved_as, "config": config,
                   "frame": frame, "state_dict": state,
                   "sha256": content_digest(saved_as, config, frame, state)}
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


class _Plain:
    """Input ``concat(x, u)``, target ``x' - x`` (angle components on the circle), output read
    as the delta (mixin)."""

    def _features(self, x, u):
        return torch.cat([x, u], dim=-1)

    def _target(self, x, x_next):
        return circle.difference(x_next, x, self.angles)

    def _set_angles(self, angles, n: int) -> None:
        angles = tuple(sorted({int(i) for i in angles}))
        if any(not 0 <= i < n for i in angles):
            raise ValueError(f"angles must be state indices 0..{n - 1}, got {list(angles)}")
        self.angles = angles

    def _angle_config(self) -> dict:
        return {"angles": list(self.angles)} if self.angles else {}

    def _to_delta(self, x, out):
        return out


class PlainDynamics(_Plain, Dynamics):
    """MLP on ``concat(x, u)`` predicting ``x' - x``; normalization on raw inputs and deltas.
    ``angles``: indices of angle-valued state components (their deltas on the circle)."""

    kind = "baseline"

    def __init__(self, n: int, m: int, hidden_layers: int, width: int, activation: str = "silu",
                 generator: torch.Generator | None = None, angles=()):
        super().__init__(n + m, n, n, m, hidden_layers, width, activation, generator)
        self._set_angles(angles, n)

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "hidden_layers": self.hidden_layers,
                "width": self.width, "activation": self.activation, **self._angle_config()}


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


class _OnFrame:
    """Input ``concat(canonicalize(x, u))``, target ``reduce_delta(x, x' - x)``, output
    ``reconstruct(x, out)``; the frame's identity, and pickling by reference (mixin)."""

    def _set_frame(self, frame: ModuleType) -> None:
        self.frame = frame
        self.frame_name = frame.__name__
        self.angles = circle.state_angles(frame)

    def _features(self, x, u):
        reduced, control = self.frame.canonicalize(x, u)
        return torch.cat([reduced, control], dim=-1)

    def _target(self, x, x_next):
        return self.frame.reduce_delta(x, x_next - x)

    def _to_delta(self, x, out):
        return self.frame.reconstruct(x, out)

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


def _frame_sizes(frame: ModuleType) -> tuple[int, int, int]:
    return len(frame.STATE_NAMES), len(frame.CONTROL_NAMES), len(frame.REDUCED_NAMES)


class EquivariantDynamics(_OnFrame, Dynamics):
    """The paper's Delta F on a cartan torch frame (any spec, any sizes).

    Network input: ``concat(canonicalize(x, u))`` (len(REDUCED_NAMES) + m); network output:
    ``delta_bar`` (n); returned delta: ``frame.reconstruct(x, delta_bar)``. Targets:
    ``frame.reduce_delta(x, x' - x)``.
    """

    kind = "symmetric"

    def __init__(self, frame, hidden_layers: int, width: int, activation: str = "silu",
                 generator: torch.Generator | None = None):
        frame = _frame_module(frame)
        n, m, k = _frame_sizes(frame)
        super().__init__(k + m, n, n, m, hidden_layers, width, activation, generator)
        self._set_frame(frame)

    def config(self) -> dict:
        return {"hidden_layers": self.hidden_layers, "width": self.width,
                "activation": self.activation}


def _check_identity(expected: dict, frame: ModuleType, where) -> None:
    got = frame_identity(frame)
    if got["sha256"] != expected["sha256"]:
        raise CartanError(
            f"error: the model was trained on the frame of {expected['spec']} (sha256 "
            f"{expected['sha256'][:12]}...), but {where} is the frame of {got['spec']} "
            f"(sha256 {got['sha256'][:12]}...); pass the frame the model was trained on")


# ---------------------------------------------------------------------------------------------
# probabilistic ensembles
# ---------------------------------------------------------------------------------------------


class _Ensemble(Dynamics):
    """A probabilistic ensemble of ``members`` Gaussian MLPs (see the module docstring)."""

    def __init__(self, in_dim, out_dim, n, m, hidden_layers, width, members, activation,
                 generator):
        if int(members) != members or members < 1:
            raise ValueError(f"members must be a positive integer, got {members}")
        self.members = int(members)  # a plain attribute: set before nn.Module's __init__ is fine
        super().__init__(in_dim, out_dim, n, m, hidden_layers, width, activation, generator)

    def _build_net(self, in_dim: int, out_dim: int) -> nn.Module:
        return _GaussianEnsembleNet(in_dim, out_dim, self.hidden_layers, self.width,
                                    self.members, self.activation)

    def training_loss(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Mean over members and rows of each member's Gaussian NLL (normalized units, constants
        dropped): ``sum over dims of (mu - t)^2 exp(-logvar) + logvar``, plus the log-variance
        bound penalty. z (members, B, in_dim), t (members, B, out_dim): member i trains on row
        block i; z (B, in_dim), t (B, out_dim): every member on the same rows."""
        mean, logvar = self.net(z)
        if t.dim() == 2:
            t = t.unsqueeze(0)
        nll = ((mean - t) ** 2 * torch.exp(-logvar) + logvar).sum(dim=-1)
        return nll.mean() + self.net.bound_penalty()

    def member_outputs(self, x, u) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's predicted mean and variance of the network's target, un-normalized
        (raw delta for the plain form, delta_bar for the equivariant form): x (..., n),
        u (..., m) -> (mean (members, ..., out), var (members, ..., out))."""
        x, u = self._cast(x, u)
        z = (self._features(x, u) - self.in_mean) / self.in_std
        batch = z.shape[:-1]
        mean, logvar = self.net(z.reshape(-1, z.shape[-1]))
        shape = (self.members,) + batch + (mean.shape[-1],)
        mean = mean.reshape(shape) * self.out_std + self.out_mean
        var = torch.exp(logvar).reshape(shape) * self.out_std ** 2
        return mean, var

    def _reduced_moments(self, x, u):
        """Mixture mean (..., out) and covariance (..., out, out) of the network's target."""
        mean, var = self.member_outputs(x, u)
        mu = mean.mean(dim=0)
        dev = mean - mu
        cov = torch.diag_embed(var.mean(dim=0)) + torch.einsum("k...i,k...j->...ij", dev, dev) / self.members
        return mu, cov

    def forward(self, x, u) -> torch.Tensor:
        """The ensemble's mean delta; x (..., n), u (..., m) -> (..., n)."""
        x, u = self._cast(x, u)
        mean, _ = self.member_outputs(x, u)
        return self._to_delta(x, mean.mean(dim=0))


class ProbabilisticEnsemble(_Plain, _Ensemble):
    """The baseline as the paper's authors trained it: ``members`` Gaussian MLPs on ``concat(x,
    u)``, each predicting a mean and a diagonal variance of ``x' - x``."""

    kind = "ensemble"

    def __init__(self, n: int, m: int, hidden_layers: int, width: int, members: int = 3,
                 activation: str = "relu", generator: torch.Generator | None = None, angles=()):
        super().__init__(n + m, n, n, m, hidden_layers, width, members, activation, generator)
        self._set_angles(angles, n)

    def predict_distribution(self, x, u) -> tuple[torch.Tensor, torch.Tensor]:
        """Mixture moments over members of the predicted delta: mean (..., n) = mean of the
        members' means; cov (..., n, n) = mean of their (diagonal) covariances + the covariance
        of their means (population, divided by ``members``)."""
        return self._reduced_moments(x, u)

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "hidden_layers": self.hidden_layers,
                "width": self.width, "members": self.members, "activation": self.activation,
                **self._angle_config()}


def reconstruct_jacobian(frame: ModuleType, x: torch.Tensor, delta_bar: torch.Tensor) -> torch.Tensor:
    """``J = d frame.reconstruct(x, delta_bar) / d delta_bar``: x (..., n), delta_bar (..., n) ->
    (..., n, n), J[..., i, j] = d delta_i / d delta_bar_j. Exact (forward-mode autograd, all n
    directions in one call on n copies of each row); not differentiable itself."""
    n = x.shape[-1]
    batch = torch.broadcast_shapes(x.shape[:-1], delta_bar.shape[:-1])
    xs = x.detach().expand(batch + (n,)).unsqueeze(-2).expand(batch + (n, n)).contiguous()
    ds = delta_bar.detach().expand(batch + (n,)).unsqueeze(-2).expand(batch + (n, n)).contiguous()
    eye = torch.eye(n, dtype=ds.dtype, device=ds.device).expand(batch + (n, n)).contiguous()
    with torch.no_grad(), fwAD.dual_level():
        out = frame.reconstruct(xs, fwAD.make_dual(ds, eye))
        tangent = fwAD.unpack_dual(out).tangent
    if tangent is None:  # reconstruct does not depend on delta_bar: impossible for a frame
        return torch.zeros(batch + (n, n), dtype=ds.dtype, device=ds.device)
    return tangent.transpose(-1, -2)  # row j of tangent is the column J[:, j]


class EquivariantEnsemble(_OnFrame, _Ensemble):
    """The symmetric form of the ensemble: ``members`` Gaussian MLPs on ``canonicalize(x, u)``,
    each predicting a mean and a diagonal variance of ``delta_bar`` in the reduced frame; the
    mixture is transported to state coordinates by the frame (see the module docstring)."""

    kind = "symmetric-ensemble"

    def __init__(self, frame, hidden_layers: int, width: int, members: int = 3,
                 activation: str = "relu", generator: torch.Generator | None = None):
        frame = _frame_module(frame)
        n, m, k = _frame_sizes(frame)
        super().__init__(k + m, n, n, m, hidden_layers, width, members, activation, generator)
        self._set_frame(frame)

    def predict_distribution(self, x, u) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean delta (..., n) = ``reconstruct(x, mu_bar)`` and covariance (..., n, n) = ``J
        Sigma_bar J^T``, with mu_bar, Sigma_bar the mixture moments of the members' delta_bar
        (mean of their diagonal covariances + covariance of their means) and J the Jacobian of
        ``reconstruct`` in delta_bar at mu_bar. Gradients flow through mu_bar and Sigma_bar, not
        through J (computed detached)."""
        x, u = self._cast(x, u)
        mu, cov = self._reduced_moments(x, u)
        jac = reconstruct_jacobian(self.frame, x, mu)
        return self.frame.reconstruct(x, mu), jac @ cov @ jac.transpose(-1, -2)

    def config(self) -> dict:
        return {"hidden_layers": self.hidden_layers, "width": self.width,
                "members": self.members, "activation": self.activation}


_CLASSES = {cls.__name__: cls for cls in (PlainDynamics, EquivariantDynamics,
                                          ProbabilisticEnsemble, EquivariantEnsemble)}

# What a model file may ask for: checked before anything is built. A file's weights must also be
# exactly the tensors its configuration implies, so a small file cannot ask for a large model.
MAX_SIZE = 100_000  # state and control components (a spec has at most 1,000 in all)
MAX_HIDDEN_LAYERS = 64
MAX_WIDTH = 65_536
MAX_MEMBERS = 256
MAX_PARAMETERS = 100_000_000  # 400 MB in float32; the largest shipped model has about 1.6 million
MAX_FILE_BYTES = 8 * MAX_PARAMETERS + (64 << 20)
_RANGES = {"n": (1, MAX_SIZE), "m": (0, MAX_SIZE), "hidden_layers": (0, MAX_HIDDEN_LAYERS),
           "width": (1, MAX_WIDTH), "members": (1, MAX_MEMBERS)}
_DTYPES = (torch.float32, torch.float64)


def _config_keys(cls) -> dict[str, bool]:
    """{constructor argument: required} of a model class, but the frame and the generator."""
    params = inspect.signature(cls.__init__).parameters
    return {k: p.default is inspect.Parameter.empty for k, p in params.items()
            if k not in ("self", "frame", "generator")}


def content_digest(cls_name: str, config: dict, frame: dict | None, state_dict: dict) -> str:
    """sha256 of a model file's content: its class, configuration, frame identity and every
    tensor of its state dict (name, dtype, shape and bytes, in name order). Stored by
    :meth:`Dynamics.save` as ``sha256`` and checked by :func:`load`."""
    h = hashlib.sha256(json.dumps({"class": cls_name, "config": config, "frame": frame},
                                  sort_keys=True).encode())
    for key in sorted(state_dict):
        t = state_dict[key].detach().cpu().contiguous()
        h.update(f"\0{key}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _read_payload(path) -> dict:
    """The dict in a model file, read without running anything (``weights_only``); one line
    naming the file for anything else."""
    where = os.fspath(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise CartanError(f"error: model file {where} does not exist") from None
    except OSError as exc:
        raise CartanError(f"error: cannot read the model file {where} ({exc.strerror or exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise CartanError(f"error: {where} is not a regular file; expected a cartan model file (.pt)")
    if info.st_size == 0:
        raise CartanError(f"error: {where} is empty; expected a cartan model file (.pt)")
    if info.st_size > MAX_FILE_BYTES:
        raise CartanError(f"error: {where} is {info.st_size} bytes; a cartan model file has at most "
                          f"{MAX_FILE_BYTES} (at most {MAX_PARAMETERS} parameters)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        found = re.search(r"GLOBAL (\S+)", text)
        if found or "Weights only load failed" in text:
            what = f" ({found.group(1)})" if found else ""
            raise CartanError(f"error: {where} is not a cartan model file: it holds a pickled object "
                              f"that would run code when loaded{what}, and cartan never loads "
                              f"such a file") from None
        raise CartanError(f"error: {where} is not a cartan model file ({_first_line(text)})") from None
    except Exception as exc:  # a damaged zip, a truncated file, another format: all the same to a user
        raise CartanError(f"error: {where} is not a readable cartan model file "
                          f"({type(exc).__name__}: {_first_line(str(exc))})") from None


def _first_line(text: str, limit: int = 160) -> str:
    line = next((t.strip() for t in text.splitlines() if t.strip()), "no detail")
    line = _printable(line)
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _printable(text: str) -> str:
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in str(text))


def _check_config(where: str, name: str, cls, config) -> dict:
    """The configuration of a model file, checked against its class's constructor: every key
    one it takes, every required one present, each of its type and within its bounds."""
    keys = _config_keys(cls)
    expected = ", ".join(keys)
    if not isinstance(config, dict):
        raise CartanError(f"error: {where}: config is a {type(config).__name__}; expected a mapping "
                          f"with the keys {expected} of {name}")
    for key in config:
        if key not in keys:
            raise CartanError(f"error: {where}: config key {_printable(repr(key))[:80]} is not an "
                              f"argument of {name}; expected {expected}")
    missing = [k for k, required in keys.items() if required and k not in config]
    if missing:
        raise CartanError(f"error: {where}: config lacks {', '.join(missing)}; {name} takes {expected}")
    for key, value in config.items():
        expected = _CONFIG_RULES[key](value, config)
        if expected:
            shown = _printable(repr(value))[:80] if not isinstance(value, (list, dict)) else \
                f"a {type(value).__name__} ({_printable(repr(value))[:60]})"
            raise CartanError(f"error: {where}: config key {key!r} is {shown}; expected {expected}")
    return config


def _whole(key):
    low, high = _RANGES[key]

    def rule(value, config):
        ok = isinstance(value, int) and not isinstance(value, bool) and low <= value <= high
        return None if ok else f"a whole number from {low} to {high}"
    return rule


def _activation_rule(value, config):
    return None if isinstance(value, str) and value in _ACTIVATIONS else f"one of {', '.join(_ACTIVATIONS)}"


def _angles_rule(value, config):
    n = config.get("n") if isinstance(config.get("n"), int) else MAX_SIZE
    ok = (isinstance(value, (list, tuple)) and len(value) <= n
          and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in value)
          and len(set(value)) == len(value))
    return None if ok else f"a list of distinct state indices from 0 to {n - 1}"


# one rule per constructor argument a model file's config may hold (tests/test_model_files.py
# checks that every class's arguments have one)
_CONFIG_RULES = {**{key: _whole(key) for key in _RANGES}, "activation": _activation_rule,
                 "angles": _angles_rule}


def _check_identity_record(where: str, saved) -> dict:
    if (not isinstance(saved, dict) or set(saved) != {"spec", "sha256"}
            or not all(isinstance(v, str) and len(v) <= 4096 for v in saved.values())):
        raise CartanError(f"error: {where}: frame is not a frame identity; expected "
                          f"{{'spec': <name>, 'sha256': <hex digest>}}")
    return saved


def _check_state_dict(where: str, state) -> dict:
    if not isinstance(state, dict) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CartanError(f"error: {where}: state_dict is not a mapping of names to tensors")
    dtypes = {v.dtype for v in state.values()}
    if len(dtypes) != 1 or not dtypes <= set(_DTYPES):
        raise CartanError(f"error: {where}: state_dict holds tensors of dtype "
                          f"{', '.join(sorted(map(str, dtypes)))}; expected one of float32, float64")
    for key, v in state.items():
        if not bool(torch.isfinite(v).all()):
            raise CartanError(f"error: {where}: state_dict[{key!r}] holds non-finite values")
    return state


def load(path: str | os.PathLike, frame=None) -> Dynamics:
    """A model written by :meth:`Dynamics.save`. An equivariant model needs its ``frame`` (a
    spec, a generated file, a module name or a module) and refuses one of another spec.

    A model file is data: it is read without running anything (``torch.load(weights_only=True)``);
    its configuration is checked against its class (keys, types, bounds: :data:`MAX_WIDTH`,
    :data:`MAX_HIDDEN_LAYERS`, :data:`MAX_MEMBERS`, :data:`MAX_PARAMETERS`) and its weights against
    that configuration (every tensor, its shape and dtype) and against the stored checksum
    (``sha256``, :func:`content_digest`) before the model is built. Anything wrong is a
    :class:`~cartan.errors.CartanError` of one line naming the file."""
    where = os.fspath(path)
    payload = _read_payload(path)
    if not isinstance(payload, dict) or payload.get("format") not in READ_FORMATS:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CartanError(f"error: {where} is not a cartan model file (format "
                          f"{_printable(repr(got))[:60]}; expected {FORMAT})")
    name = payload.get("class")
    cls = _CLASSES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CartanError(f"error: {where} holds an unknown model class {_printable(repr(name))[:80]}; "
                          f"expected one of {', '.join(_CLASSES)}")
    config = _check_config(where, name, cls, payload.get("config"))
    on_frame = issubclass(cls, _OnFrame)
    saved = _check_identity_record(where, payload.get("frame")) if on_frame else payload.get("frame")
    if not on_frame and saved is not None:
        raise CartanError(f"error: {where}: a {name} has no frame, but frame is {_printable(repr(saved))[:80]}")
    state = _check_state_dict(where, payload.get("state_dict"))
    digest = payload.get("sha256")
    if digest is not None or payload["format"] != "cartan.nn/1":  # files before checksums: /1
        if not isinstance(digest, str) or digest != content_digest(name, config, saved, state):
            raise CartanError(f"error: {where}: the content does not match its checksum (sha256): "
                              f"the file is damaged or was edited; use an intact copy or retrain")
    if not on_frame:
        if frame is not None:
            raise CartanError(f"error: {where} holds a {name} model, which has no frame; load it "
                              f"without frame=")
        build = functools.partial(cls, **config)
    else:
        if frame is None:
            raise CartanError(f"error: {where} holds an {name} model trained on the frame of "
                              f"{_printable(saved['spec'])[:200]}; pass frame= (that spec, its "
                              f"generated module or file): cartan.nn.load(path, frame=...)")
        module = _frame_module(frame)
        _check_identity(saved, module, frame if isinstance(frame, (str, os.PathLike)) else module.__name__)
        build = functools.partial(cls, module, **config)
    with torch.device("meta"):  # shapes only: nothing is allocated
        shell = build()
    expected = {k: tuple(v.shape) for k, v in shell.state_dict().items()}
    size = sum(math.prod(s) for s in expected.values())
    if size > MAX_PARAMETERS:
        raise CartanError(f"error: {where}: config asks for {size} parameters; a cartan model has "
                          f"at most {MAX_PARAMETERS}")
    got = {k: tuple(v.shape) for k, v in state.items()}
    if got != expected:
        wrong = sorted(set(got) ^ set(expected)) or sorted(k for k in got if got[k] != expected[k])
        key = wrong[0]
        raise CartanError(f"error: {where}: state_dict does not match config {config}: "
                          f"{_printable(repr(key))[:80]} is {got.get(key, 'missing')}, expected "
                          f"{expected.get(key, 'no such tensor')}")
    model = build()
    model.to(next(iter(state.values())).dtype)  # the dtype it was saved in
    model.load_state_dict(state)
    return model


# ---------------------------------------------------------------------------------------------
# group elements: sampling within the data's range, augmentation, equivariance
# ---------------------------------------------------------------------------------------------


def _as_frame(frame) -> ModuleType:
    return frame if isinstance(frame, ModuleType) else load_frame(frame, "torch")


@torch.no_grad()
def group_scale(frame, x) -> torch.Tensor:
    """Per-parameter scale (r,) for :func:`sample_group` that keeps group elements within the
    data's range: for a "real" parameter, the standard deviation over the states ``x`` (N, n)
    of that column of ``gamma(x)`` (rows where gamma is undefined, NaN, are ignored; 0 for a
    parameter the data never moves); 1.0 for the other kinds (which :func:`sample_group` draws
    without a scale). float64."""
    frame = _as_frame(frame)
    x = torch.as_tensor(x, dtype=torch.float64)
    g = frame.gamma(x.reshape(-1, x.shape[-1]))
    ok = ~torch.isnan(g).any(dim=-1)
    g = g[ok]
    scale = torch.ones(len(frame.PARAM_KINDS), dtype=torch.float64)
    for j, kind in enumerate(frame.PARAM_KINDS):
        if kind == "real":
            scale[j] = g[:, j].std(unbiased=False) if g.shape[0] else 0.0
    return scale


def _scales(frame, scale) -> list[float]:
    r = len(frame.PARAM_KINDS)
    if isinstance(scale, numbers.Real):
        return [float(scale)] * r
    scales = [float(s) for s in (scale.tolist() if isinstance(scale, torch.Tensor) else scale)]
    if len(scales) != r:
        raise ValueError(f"sample_group: scale must be one number or {r} (one per parameter "
                         f"{', '.join(getattr(frame, 'PARAM_NAMES', frame.PARAM_KINDS))}); got {len(scales)}")
    return scales


def sample_group(frame, batch: int, generator: torch.Generator, scale=1.0,
                 dtype=torch.float64) -> torch.Tensor:
    """Random group elements per the frame's ``PARAM_KINDS``: angle ~ U(-pi, pi), real ~
    N(0, scale_j^2), positive ~ exp(U(-1, 1)), a quaternion (four columns) uniform on SO(3) with
    w >= 0. ``scale``: one number or one per parameter (r,) (e.g. :func:`group_scale`; entries
    of other kinds are ignored). Returns (batch, len(PARAM_NAMES))."""
    scales = _scales(frame, scale)
    cols = []
    while len(cols) < len(frame.PARAM_KINDS):
        j = len(cols)
        kind = frame.PARAM_KINDS[j]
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
            cols.append(torch.randn(batch, generator=generator, dtype=dtype) * scales[j])
    return torch.stack(cols, dim=-1)


def transform_batch(frame, g, x, u, x_next) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A batch of transitions moved by group elements (augmentation): g (B, r), x (B, n),
    u (B, m), x_next (B, n) -> (phi(g, x), psi(g, u), phi(g, x) + delta'), tensors in x's
    dtype, with the moved delta ``delta' = phi(g, x_next) - phi(g, x)`` taken on the circle
    in the angle components (:mod:`cartan.circle`): phi wraps each moved angle to (-pi, pi], so
    a transition that the move carries across the seam would otherwise gain a 2 pi jump. The
    moved next state's angles are then the moved state's plus a turn in (-pi, pi] (not
    wrapped themselves: ``x_next' - x'`` is the moved delta exactly)."""
    frame = _as_frame(frame)
    x = torch.as_tensor(x)
    dtype = x.dtype if x.dtype.is_floating_point else torch.float64
    g, x, u, x_next = (torch.as_tensor(a, dtype=dtype) for a in (g, x, u, x_next))
    moved, moved_next = frame.phi(g, x), frame.phi(g, x_next)
    angles = circle.state_angles(frame)
    if angles:
        moved_next = moved + circle.difference(moved_next, moved, angles)
    return moved, frame.psi(g, u), moved_next


@torch.no_grad()
def equivariance_error(model: Dynamics, frame, x, u, generator: torch.Generator,
                       n_group: int = 8, scale=1.0) -> dict:
    """|F(phi_g x, psi_g u) - phi_g F(x, u)| (max over state dims) for ``n_group`` random g per
    sample, F = ``model.predict_next``, g drawn from ``frame`` (a module, or anything
    :func:`cartan.load_frame` accepts) with ``scale`` (one number, or per parameter as
    :func:`group_scale` gives). Angle components are compared on the circle (the frame's
    angles, :mod:`cartan.circle`): a heading predicted as pi - 1e-9 by one side and -pi + 1e-9
    by the other differs by 2e-9. Returns ``{"mean", "max", "relative"}`` over all (g, x),
    ``relative`` = mean error / mean |phi_g F(x, u)|. Computed in the model's dtype."""
    frame = _as_frame(frame)
    angles = circle.state_angles(frame)
    x, u = model._cast(x, u)
    fx = model.predict_next(x, u)
    errs, mags = [], []
    for _ in range(n_group):
        g = sample_group(frame, x.shape[0], generator, scale, dtype=x.dtype)
        gx, gu = frame.phi(g, x), frame.psi(g, u)
        lhs = model.predict_next(gx, gu)
        rhs = frame.phi(g, fx)
        errs.append(circle.difference(lhs, rhs, angles).abs().amax(dim=-1))
        mags.append(rhs.abs().amax(dim=-1))
    e = torch.cat(errs)
    mag = torch.cat(mags).mean().clamp_min(1e-300)
    return {"mean": float(e.mean()), "max": float(e.max()), "relative": float(e.mean() / mag)}
