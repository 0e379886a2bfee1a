"""The contract every generated frame module satisfies: :class:`Frame`.

Code generation owns this contract: ``codegen`` emits exactly these names into each
``<stem>_numpy.py`` / ``<stem>_torch.py``, and the test suite checks every module in
``generated/`` against it. Everything downstream (``cartan.load_frame``, the models, the
harness, the benchmarks) relies on these names only.

All functions are batch-first: ``...`` is any batch shape, broadcast between arguments;
``n``, ``m``, ``r``, ``k`` are the lengths of STATE_NAMES, CONTROL_NAMES, PARAM_NAMES and
REDUCED_NAMES. The numpy module works on numpy arrays (and array-likes), the torch module on
tensors only (dtype, device and autograd of the inputs are kept). Every function checks the
last-axis width of its inputs (ValueError naming the function, the shape and the components);
those derived from gamma (gamma, gamma_inv, rho, canonicalize, reconstruct, reduce_delta) give
NaN on the singular set listed in the module docstring.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

FUNCTIONS = ("gamma", "gamma_inv", "rho", "phi", "phi_inv", "psi", "compose", "inverse",
             "canonicalize", "reconstruct", "reduce_delta", "sample_group")
NAMES = ("STATE_NAMES", "CONTROL_NAMES", "PARAM_NAMES", "PARAM_KINDS", "REDUCED_NAMES")
IDENTITY = ("SPEC", "SPEC_SHA256", "BACKEND")


@runtime_checkable
class Frame(Protocol):
    """A generated moving-frame module (numpy or torch backend)."""

    STATE_NAMES: tuple[str, ...]
    CONTROL_NAMES: tuple[str, ...]
    PARAM_NAMES: tuple[str, ...]
    PARAM_KINDS: tuple[str, ...]  # "real", "angle" (radians), "positive" or "quaternion", per entry;
    # a unit quaternion q is four consecutive entries q_w, q_x, q_y, q_z, each of kind "quaternion"
    REDUCED_NAMES: tuple[str, ...]
    SPEC: str  # the spec's name relative to its project (deterministic, no absolute path)
    SPEC_SHA256: str  # sha256 of the spec's content, included block files too
    BACKEND: str  # "numpy" or "torch"

    def gamma(self, state: Any) -> Any:
        """state (..., n) -> group (..., r): the element moving ``state`` onto the cross-section."""

    def gamma_inv(self, state: Any) -> Any:
        """state (..., n) -> group (..., r)."""

    def rho(self, state: Any) -> Any:
        """state (..., n) -> reduced (..., k): the invariants phi^b_{gamma(x)}(x)."""

    def phi(self, group: Any, state: Any) -> Any:
        """group (..., r), state (..., n) -> state (..., n)."""

    def phi_inv(self, group: Any, state: Any) -> Any:
        """group (..., r), state (..., n) -> state (..., n): the action of g^-1."""

    def psi(self, group: Any, control: Any) -> Any:
        """group (..., r), control (..., m) -> control (..., m)."""

    def compose(self, group1: Any, group2: Any) -> Any:
        """group1 (..., r), group2 (..., r) -> group (..., r): g1 * g2."""

    def inverse(self, group: Any) -> Any:
        """group (..., r) -> group (..., r)."""

    def canonicalize(self, state: Any, control: Any) -> tuple[Any, Any]:
        """state (..., n), control (..., m) -> (reduced (..., k), control (..., m))."""

    def reconstruct(self, state: Any, delta_bar: Any) -> Any:
        """state (..., n), delta_bar (..., n) -> delta (..., n): the paper's Delta F."""

    def reduce_delta(self, state: Any, delta: Any) -> Any:
        """state (..., n), delta (..., n) -> delta_bar (..., n): inverse of ``reconstruct``."""

    def sample_group(self, n: int, *args: Any, **kwargs: Any) -> Any:
        """n random group elements (n, r), in PARAM_NAMES order, by PARAM_KINDS: angle U(-pi, pi),
        real N(0, scale^2), positive exp(U(-1, 1)), quaternion (four columns) uniform on SO(3)
        with w >= 0. numpy: ``sample_group(n, rng=None, scale=1.0)``
        (float64; ``rng`` a numpy.random.Generator); torch: ``sample_group(n, generator=None,
        scale=1.0, dtype=None, device=None)``. ``scale``: one number or one per parameter."""


def missing(module: Any) -> list[str]:
    """The contract's names that ``module`` lacks (empty when it satisfies :class:`Frame`)."""
    return [name for name in NAMES + IDENTITY + FUNCTIONS if not hasattr(module, name)]
