"""Find the symmetry of a simulator (``cartan discover ENV``).

``check-symmetry`` verifies a declared symmetry; :func:`discover` goes the other way: from an
environment whose state can be set (:class:`~cartan.harness.envs.EnvAdapter`'s ``set_state``:
the shipped adapters, and any gymnasium MuJoCo environment that observes its qpos and qvel,
:class:`MujocoAdapter`) it proposes the group, its action on the observation and the controls,
and a cross-section. It uses nothing but ``reset``, ``step``, ``set_state`` (which returns what
the simulator observes once set) and ``admissible``; names come from the environment when it
has them. The search, in order:

1. **States.** ``states`` states from random-policy rollouts (1 to ``rollout_steps`` steps from
   seeded resets), each replaced by what the simulator observes once set to it. Constant
   components and pairs on a circle (x_i**2 + x_j**2 constant: a cos/sin pair) are noted.
2. **Elementary candidates**, each tested on the simulator with finite group elements (step 4):
   the translation of each component (completed by what the simulator moves with it: setting
   Reacher's target x moves the fingertip-minus-target x the other way), the 2 pi shift of
   each component (which finds the angle-valued ones), the rotation of each pair of components
   (a triple's rotations about its axes are three such pairs), the scaling of each component
   and of the whole state and control.
3. **Combinations** (which components turn together, and how fast): every affine vector field
   xi(x) = A x + b on the observation, with a linear field C u on the controls, that commutes
   with the step to first order, d step(x, u) (xi(x), C u) = xi(step(x, u)), and is tangent to
   the states the simulator can be in, (I - P(x)) xi(x) = 0 with P(x) the derivative of
   observe(set(x)). Both conditions are linear in (A, b, C); stacked over ``lie_samples``
   states and controls (derivatives by central differences on the simulator) their null space
   is the Lie algebra of affine symmetries seen from those states. Its basis is brought to
   reduced row echelon form (translations first), each element classified (translation,
   rotation with integer frequencies, scaling), normalized (a rotation by 2 pi is the identity;
   a translation moves its pivot component by 1) and its exponential written in closed form
   with rational coefficients (cos(k theta), sin(k theta), theta, exp(k s)).
4. **Finite test** of every candidate: for each sampled state, a group element of meaningful
   size (angles uniform in (-pi, pi]; translations and scalings log-uniform from 0.1 to
   ``max_scale`` times the data's spread, redrawn until ``admissible``), ``horizon`` steps
   with random controls from x and from phi_g(x) (the latter with psi_g(u)); the **defect** is
   the largest |phi_g(y_k) - y'_k| and set residual |observe(set(phi_g x)) - phi_g x| over
   every state, step and component (angle-valued components compared modulo 2 pi). A
   candidate is kept when its defect is at most ``tol``: the maximum, not a typical value,
   because a symmetry broken only at a boundary (a slider's limit, a wall) breaks only for
   the states and elements that reach it.
5. **The group**: the kept combinations, translations first, then rotations and scalings, each
   added only if it moves the states in a new direction (the action stays free), its
   commutators with those already kept lie in their span (they form a group) and rotations
   commute (cartan's angle parameters must); then random elements of the whole group are
   tested as in step 4. A cross-section is chosen: each translation's pivot component to 0,
   each rotation by an angle-valued component it shifts, else by a circle pair it turns at
   frequency 1 (``{c: 1, s: 0}``), else by a pair it turns at frequency 1 (``{x_j: 0}`` with
   ``x_i > 0``), each scaling by a component of constant sign (to +-1).

:func:`spec_text` writes the result as a cartan spec, :mod:`cartan.harness.discover_report`
the report. The cost is about ``lie_samples * 2 (n + m)`` steps for the derivatives plus a few
steps per elementary candidate (a refused one stops after ``min_states`` states that break it)
and ``states * horizon`` steps per kept candidate: seconds for MuJoCo (about 30,000 steps/s),
about a minute for highway-env's parking (a few hundred steps/s).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from cartan.errors import CartanError
from cartan.harness.envs import ObservationAdapter, set_observed_mujoco_state

__all__ = ["Generator", "Candidate", "Discovery", "MujocoAdapter", "discover", "expm",
           "mujoco_names", "spec_text"]

ANGLE_PERIOD = 2 * np.pi


# --------------------------------------------------------------------------------------------
# Small numerical tools
# --------------------------------------------------------------------------------------------

def expm(m: np.ndarray) -> np.ndarray:
    """exp(m) of a square matrix by scaling and squaring with a degree-20 Taylor series (the
    matrices here are small and of moderate norm; relative error about 1e-15)."""
    m = np.asarray(m, dtype=np.float64)
    norm = float(np.abs(m).sum(axis=1).max()) if m.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = m / 2.0 ** squarings
    out = np.eye(len(m))
    term = np.eye(len(m))
    for k in range(1, 21):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def rational(value: float, tol: float = 1e-7, denominator: int = 64) -> Fraction | None:
    """The fraction with a denominator of at most ``denominator`` within ``tol`` (relative to
    max(1, |value|)) of ``value``, or None."""
    f = Fraction(float(value)).limit_denominator(denominator)
    return f if abs(float(f) - value) <= tol * max(1.0, abs(value)) else None


def rationalize(a: np.ndarray, tol: float = 1e-7, denominator: int = 64) -> np.ndarray | None:
    """``a`` with every entry replaced by its small fraction (as floats), or None if one has
    none."""
    flat = np.asarray(a, dtype=np.float64).reshape(-1)
    out = np.empty_like(flat)
    for i, v in enumerate(flat):
        f = rational(v, tol, denominator)
        if f is None:
            return None
        out[i] = float(f)
    return out.reshape(np.shape(a))


def rref(rows: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The reduced row echelon form of ``rows`` (k, d) with partial pivoting in column order;
    rows that vanish (relative to ``tol``) are dropped."""
    a = np.array(rows, dtype=np.float64)
    out, col = [], 0
    scale = float(np.abs(a).max()) if a.size else 0.0
    r = 0
    k, d = a.shape
    while r < k and col < d:
        pivot = r + int(np.argmax(np.abs(a[r:, col])))
        if abs(a[pivot, col]) <= tol * scale:
            col += 1
            continue
        a[[r, pivot]] = a[[pivot, r]]
        a[r] /= a[r, col]
        for i in range(k):
            if i != r:
                a[i] -= a[i, col] * a[r]
        out.append(col)
        r += 1
        col += 1
    return a[:r]


def _snap(row: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    """``row`` with each entry within ``tol`` of a fraction of denominator at most 64 replaced
    by it (entries below ``tol`` become 0)."""
    out = row.copy()
    for k, v in enumerate(row):
        f = Fraction(float(v)).limit_denominator(64)
        if abs(float(f) - v) <= tol:
            out[k] = float(f)
    return out


def wrap(d: np.ndarray) -> np.ndarray:
    """d modulo 2 pi, in (-pi, pi]."""
    return np.arctan2(np.sin(d), np.cos(d))


# --------------------------------------------------------------------------------------------
# One-parameter groups in closed form
# --------------------------------------------------------------------------------------------

@dataclass
class Generator:
    """A one-parameter group acting affinely on the state and linearly on the control.

    ``hat`` is the (n+1, n+1) augmented generator [[A, b], [0, 0]] (xi(x) = A x + b) and
    ``control`` the (m, m) generator C. ``kind`` is ``translation`` (A = 0; the parameter is
    the shift of component ``pivot``), ``rotation`` (eigenvalues +-i k with integer
    frequencies ``freqs``: a rotation by 2 pi is the identity, up to 2 pi shifts of
    angle-valued components) or ``scaling`` (real eigenvalues, integer ``freqs``). The closed
    form exp(t hat) = sum_f f(t) terms[f] lists (function, matrix) pairs: ``"1"``,
    ``"t"``, ``"cos k"``, ``"sin k"``, ``"exp k"`` (exp(k t)); the same for the control."""

    kind: str
    hat: np.ndarray
    control: np.ndarray
    label: str = ""
    freqs: tuple[int, ...] = ()
    pivot: int | None = None
    terms: dict = field(default_factory=dict)
    control_terms: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.hat) - 1

    def matrix(self, t: float) -> np.ndarray:
        return _evaluate(self.terms, t, self.n + 1)

    def control_matrix(self, t: float) -> np.ndarray:
        return _evaluate(self.control_terms, t, len(self.control))

    def field(self, x: np.ndarray) -> np.ndarray:
        """xi(x) = A x + b at states x (..., n)."""
        return x @ self.hat[:-1, :-1].T + self.hat[:-1, -1]

    def moves_control(self) -> bool:
        return bool(np.any(np.abs(self.control) > 0))


def _basis(name: str, t: float) -> float:
    if name == "1":
        return 1.0
    if name == "t":
        return t
    if name == "t2":
        return t * t / 2.0
    kind, k = name.split()
    k = int(k)
    return {"cos": math.cos, "sin": math.sin, "exp": math.exp}[kind](k * t)


def _evaluate(terms: dict, t: float, size: int) -> np.ndarray:
    out = np.zeros((size, size))
    for name, mat in terms.items():
        out = out + _basis(name, t) * mat
    return out


def _fit_terms(hat: np.ndarray, names: list[str], span: float) -> dict | None:
    """The rational matrices M_f with exp(t hat) = sum_f f(t) M_f for t in [-span, span], or
    None when no such rational combination fits."""
    ts = np.concatenate([np.linspace(-span, span, 4 * len(names) + 5), [0.3183, -1.1127, 2.0441]])
    ts = ts[np.abs(ts) <= span + 1e-12]
    design = np.array([[_basis(f, t) for f in names] for t in ts])
    targets = np.array([expm(t * hat).reshape(-1) for t in ts])
    coef, *_ = np.linalg.lstsq(design, targets, rcond=None)
    if np.max(np.abs(design @ coef - targets)) > 1e-8:
        return None
    size = len(hat)
    terms = {}
    for f, row in zip(names, coef):
        mat = rationalize(row.reshape(size, size), tol=1e-6)
        if mat is None:
            return None
        if np.any(mat != 0) or f == "1":
            terms[f] = mat
    for t in (0.7, -2.3, span):
        if np.max(np.abs(_evaluate(terms, t, size) - expm(t * hat))) > 1e-7 * max(1.0, span):
            return None
    return terms


def translation(n: int, m: int, b: np.ndarray, label: str = "", pivot: int | None = None) -> Generator:
    hat = np.zeros((n + 1, n + 1))
    hat[:-1, -1] = b
    terms = {"1": np.eye(n + 1), "t": hat.copy()}
    return Generator("translation", hat, np.zeros((m, m)), label, (), pivot, terms,
                     {"1": np.eye(m)})


def pair_rotation(n: int, m: int, i: int, j: int, label: str = "") -> Generator:
    hat = np.zeros((n + 1, n + 1))
    hat[i, j], hat[j, i] = -1.0, 1.0
    c = np.zeros((n + 1, n + 1))
    c[i, i] = c[j, j] = 1.0
    s = hat.copy()
    one = np.eye(n + 1) - c
    return Generator("rotation", hat, np.zeros((m, m)), label, (1,), None,
                     {"1": one, "cos 1": c, "sin 1": s}, {"1": np.eye(m)})


def scaling(n: int, m: int, weights: np.ndarray, control_weights: np.ndarray, label: str = "") -> Generator:
    hat = np.zeros((n + 1, n + 1))
    hat[:n, :n] = np.diag(weights)
    terms: dict = {}
    for k in sorted(set(int(w) for w in weights)):
        mat = np.zeros((n + 1, n + 1))
        for i, w in enumerate(weights):
            if int(w) == k:
                mat[i, i] = 1.0
        terms["1" if k == 0 else f"exp {k}"] = mat
    terms["1"] = terms.get("1", np.zeros((n + 1, n + 1)))
    terms["1"][n, n] = 1.0
    cterms: dict = {}
    for k in sorted(set(int(w) for w in control_weights)):
        mat = np.diag([1.0 if int(w) == k else 0.0 for w in control_weights])
        cterms["1" if k == 0 else f"exp {k}"] = mat
    return Generator("scaling", hat, np.diag(control_weights.astype(float)), label,
                     tuple(sorted(set(int(w) for w in weights if w))), None, terms, cterms)


def angle_shift(n: int, m: int, i: int, label: str = "") -> Generator:
    """The shift of component i by 2 pi k: tested at t = k (a discrete candidate)."""
    g = translation(n, m, np.eye(n)[i] * ANGLE_PERIOD, label, i)
    g.kind = "period"
    return g


# --------------------------------------------------------------------------------------------
# Candidates and their finite test
# --------------------------------------------------------------------------------------------

@dataclass
class Candidate:
    """One candidate symmetry and the outcome of its finite test."""

    family: str  # translation | period | rotation | scaling | combination | group
    label: str
    generators: list
    defect: float = float("nan")  # max over states, steps, components (error or set residual)
    error: float = float("nan")  # the largest commutation error alone
    residual: float = float("nan")  # the largest set residual alone
    median: float = float("nan")  # median over states of each state's defect
    broken_fraction: float = float("nan")  # states whose defect exceeds tol
    worst: str = ""  # the component with the largest defect
    states: int = 0  # states tested
    skipped: int = 0  # states without an admissible element (or where a copy crashed)
    kept: bool = False
    reason: str = ""
    infinitesimal: float = float("nan")  # for combinations: the null-space residual

    def as_dict(self) -> dict:
        def num(v):
            return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v

        return {"family": self.family, "label": self.label, "kept": self.kept,
                "reason": self.reason, "defect": num(self.defect), "error": num(self.error),
                "set_residual": num(self.residual), "median_defect": num(self.median),
                "broken_fraction": num(self.broken_fraction), "worst_component": self.worst,
                "states": self.states, "skipped": self.skipped,
                "infinitesimal_residual": num(self.infinitesimal)}


class Simulator:
    """The adapter seen as step-from-a-state: counts steps; never steps from a state it did not
    set."""

    def __init__(self, adapter, seed: int) -> None:
        self.adapter = adapter
        self.steps = 0
        self.sets = 0
        adapter.reset(seed=seed)

    def set(self, x: np.ndarray) -> np.ndarray:
        self.sets += 1
        return np.asarray(self.adapter.set_state(x), dtype=np.float64)

    def rollout(self, x: np.ndarray, controls) -> tuple[np.ndarray, np.ndarray] | None:
        """(observed x once set, the observations after each control), None on a crash."""
        observed = self.set(x)
        out = []
        for u in controls:
            y, _, _ = self.adapter.step(np.asarray(u, dtype=np.float64))
            self.steps += 1
            if any(self.adapter.info.get("crashed", ())):
                return None
            out.append(y)
        return observed, np.array(out)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray | None:
        r = self.rollout(x, [u])
        return None if r is None else r[1][0]


@dataclass
class Settings:
    states: int = 48
    rollout_steps: int = 20
    horizon: int = 2
    tol: float = 1e-6
    seed: int = 0
    max_scale: float = 1000.0
    tries: int = 20
    min_states: int = 3
    elementary_states: int = 16  # the elementary candidates are tested on the first ones only
    elementary: bool = True  # False: only the combinations (the first-order null space)
    lie_samples: int | None = None
    lie_threshold: float = 1e-6  # relative to the largest singular value
    delta: float = 1e-6  # central differences, relative to each component's spread


class Tester:
    """Runs the finite test of :class:`Candidate` objects on sampled states."""

    def __init__(self, sim: Simulator, states: np.ndarray, spread: np.ndarray, names,
                 settings: Settings, rng: np.random.Generator, progress=None) -> None:
        self.sim, self.states, self.spread, self.names = sim, states, spread, tuple(names)
        self.settings, self.rng = settings, rng
        self.angles = np.zeros(states.shape[1], dtype=bool)  # compared modulo 2 pi
        self.adapter = sim.adapter if sim is not None else None

    # -- group elements --------------------------------------------------------------------
    def _scale(self, g: Generator) -> float:
        if g.kind == "translation":
            b = g.hat[:-1, -1]
            moved = np.abs(b) > 0
            s = float(np.max(self.spread[moved] / np.abs(b[moved]))) if moved.any() else 0.0
            return s if s > 0 else 1.0
        return 1.0

    def draw(self, gens: list, attempt: int = 0) -> np.ndarray:
        """One parameter per generator: angles uniform, translations and scalings of
        log-uniform size from 0.1 to max_scale times their scale, random sign. Redraws of an
        element the simulator cannot hold (``attempt`` > 0) narrow the sizes' upper end
        towards 0.1 times the scale over the ``tries``, so that a group with many
        translations (parking's eight) still finds admissible elements, the large ones
        first."""
        out = []
        lo, hi = math.log10(0.1), math.log10(self.settings.max_scale)
        hi = hi - (hi - lo) * min(1.0, attempt / max(1, self.settings.tries - 1))
        for g in gens:
            if g.kind == "rotation":
                out.append(self.rng.uniform(-np.pi, np.pi))
            elif g.kind == "period":
                out.append(float(self.rng.choice([-2, -1, 1, 2])))
            elif g.kind == "scaling":
                out.append(self.rng.uniform(-1.0, 1.0))
            else:
                size = self._scale(g) * 10 ** self.rng.uniform(lo, hi)
                out.append(size * self.rng.choice([-1.0, 1.0]))
        return np.array(out)

    @staticmethod
    def act(gens: list, params: np.ndarray, x: np.ndarray) -> np.ndarray:
        """phi_g(x) for g = exp(t_1 xi_1) ... exp(t_r xi_r) (the last applied first)."""
        y = np.append(np.asarray(x, dtype=np.float64), 1.0)
        for g, t in zip(reversed(gens), reversed(params)):
            y = g.matrix(t) @ y
        return y[:-1]

    @staticmethod
    def act_control(gens: list, params: np.ndarray, u: np.ndarray) -> np.ndarray:
        v = np.asarray(u, dtype=np.float64)
        for g, t in zip(reversed(gens), reversed(params)):
            if g.control_terms and g.moves_control():
                v = g.control_matrix(t) @ v
        return v

    # -- the test ----------------------------------------------------------------------------
    def run(self, cand: Candidate, states: np.ndarray | None = None, early_exit: bool = True) -> Candidate:
        s = self.settings
        states = self.states if states is None else states
        gens = cand.generators
        defects, errors, residuals, per_component = [], [], [], np.zeros(states.shape[1])
        skipped = 0
        angle = self.angles
        for x in states:
            x_moved, params = None, None
            for attempt in range(s.tries):
                p = self.draw(gens, attempt)
                moved = self.act(gens, p, x)
                if np.all(np.isfinite(moved)) and self.adapter.admissible(moved):
                    x_moved, params = moved, p
                    break
            if x_moved is None:
                skipped += 1
                continue
            controls = [self.rng.uniform(self.adapter.action_low, self.adapter.action_high)
                        for _ in range(s.horizon)]
            base = self.sim.rollout(x, controls)
            other = self.sim.rollout(x_moved, [self.act_control(gens, params, u) for u in controls])
            if base is None or other is None:
                skipped += 1
                continue
            expected = np.array([self.act(gens, params, y) for y in base[1]])
            d = expected - other[1]
            r = other[0] - x_moved
            d[:, angle] = wrap(d[:, angle])
            r[angle] = wrap(r[angle])
            d, r = np.abs(d), np.abs(r)
            d[~np.isfinite(d)] = np.inf
            r[~np.isfinite(r)] = np.inf
            comp = np.maximum(d.max(axis=0), r)
            per_component = np.maximum(per_component, comp)
            defects.append(float(comp.max()))
            errors.append(float(d.max()))
            residuals.append(float(r.max()))
            if early_exit and len(defects) >= s.min_states and max(defects) > s.tol:
                break
        cand.states, cand.skipped = len(defects), skipped
        if defects:
            cand.defect, cand.error, cand.residual = max(defects), max(errors), max(residuals)
            cand.median = float(np.median(defects))
            cand.broken_fraction = float(np.mean(np.array(defects) > s.tol))
            cand.worst = self.names[int(np.argmax(per_component))]
        return cand

    def verdict(self, cand: Candidate) -> Candidate:
        """kept/refused and why, from the test's numbers."""
        s = self.settings
        if cand.states == 0:
            cand.kept, cand.reason = False, "no state admitted a group element; nothing tested"
        elif cand.defect <= s.tol:
            cand.kept = True
            cand.reason = f"defect {cand.defect:.1e} <= tol {s.tol:g} on {cand.states} states"
        elif cand.residual > s.tol and cand.residual >= cand.error:
            cand.reason = (f"the simulator cannot hold the moved state: set residual "
                           f"{cand.residual:.2g} in {cand.worst}")
        else:
            cand.reason = f"does not commute with the step: defect {cand.defect:.2g} in {cand.worst}"
            if cand.median <= s.tol:
                cand.reason += (f" (median {cand.median:.1e}: it breaks only for "
                                f"{100 * cand.broken_fraction:.0f}% of the states tested, e.g. "
                                f"at a limit or boundary)")
        return cand


# --------------------------------------------------------------------------------------------
# Sampling and probing
# --------------------------------------------------------------------------------------------

def sample_state(sim: Simulator, rollout_steps: int, rng: np.random.Generator,
                 seed: int) -> np.ndarray | None:
    """One observed state after 1 to ``rollout_steps`` random-policy steps from a reset seeded
    ``seed`` (an episode that ends earlier gives its last state before the end), set and
    observed; None when it is not admissible."""
    adapter = sim.adapter
    x = adapter.reset(seed=seed)
    for _ in range(int(rng.integers(1, rollout_steps + 1))):
        y, terminated, truncated = adapter.step(rng.uniform(adapter.action_low, adapter.action_high))
        sim.steps += 1
        if terminated or truncated or any(adapter.info.get("crashed", ())):
            break
        x = y
    return sim.set(x) if adapter.admissible(x) else None


def circle_pairs(x: np.ndarray, free: np.ndarray) -> list[tuple[int, int, float]]:
    """Pairs (i, j, r2) of non-constant components with x_i**2 + x_j**2 = r2 in every state
    (a cos/sin pair when r2 = 1); each component in one pair at most."""
    used, out = set(), []
    idx = [i for i in range(x.shape[1]) if free[i]]
    for i, j in itertools.combinations(idx, 2):
        if i in used or j in used:
            continue
        s = x[:, i] ** 2 + x[:, j] ** 2
        mean = float(np.mean(s))
        if mean > 0 and float(np.ptp(s)) <= 1e-9 * mean:
            r2 = rational(mean, 1e-9, 64)
            out.append((i, j, float(r2) if r2 is not None else mean))
            used.update((i, j))
    return out


def independent_columns(z: np.ndarray, tol: float = 1e-8) -> np.ndarray:
    """A mask of columns of ``z`` (centered data) such that the kept ones, with a constant,
    span the data's affine hull (greedy Gram-Schmidt in column order)."""
    basis: list[np.ndarray] = []
    keep = np.zeros(z.shape[1], dtype=bool)
    for j in range(z.shape[1]):
        v = z[:, j].copy()
        norm = np.linalg.norm(v)
        if norm == 0:
            continue
        for q in basis:
            v -= (q @ v) * q
        if np.linalg.norm(v) > tol * norm:
            basis.append(v / np.linalg.norm(v))
            keep[j] = True
    return keep


# --------------------------------------------------------------------------------------------
# The Lie algebra of affine symmetries (first order)
# --------------------------------------------------------------------------------------------

@dataclass
class LieResult:
    samples: int
    unknowns: int
    singular_values: np.ndarray  # ascending, the smallest ones
    threshold: float
    nullity: int
    generators: list  # (A, b) rows in x-coordinates, RREF
    residuals: list  # each row's residual |L theta| / |theta| in the standardized system
    seconds: float


def lie_count(settings: Settings, n: int, m: int) -> int:
    """How many states the first-order analysis differentiates at: ``lie_samples``, else 2.5
    times as many equations (2 n per state) as unknowns (n**2 + n + m**2); at least n + 2, so
    that the states span the state space (with fewer, a field that vanishes on them all would
    pass for a symmetry)."""
    default = int(math.ceil(2.5 * (n * n + n + m * m) / (2 * n))) + 4
    return max(settings.lie_samples or default, n + 2)


def _kinked(f1: np.ndarray, f: np.ndarray, f0: np.ndarray) -> bool:
    """Whether the step is not smooth between x - h and x + h (a contact that starts or ends,
    a limit reached, a stiff state): its second difference is not small against its first
    (for a smooth step their ratio is of the order of h); such a state's derivatives are
    dropped. Also True for values that are not finite."""
    if not (np.all(np.isfinite(f1)) and np.all(np.isfinite(f0))):
        return True
    second = np.abs(f1 - 2 * f + f0)
    first = np.abs(f1 - f0)
    return bool(np.any(second > 1e-3 * first + 1e-10 * (1 + np.abs(f))))


def lie_algebra(sim: Simulator, states: np.ndarray, settings: Settings, rng: np.random.Generator,
                mean: np.ndarray, spread: np.ndarray, columns: np.ndarray, bar=None) -> LieResult:
    """The null space of the first-order conditions (module docstring, step 3)."""
    start = time.perf_counter()
    adapter = sim.adapter
    n, m = states.shape[1], adapter.control_dim
    sd = np.where(spread > 0, spread, 1.0)
    half = (adapter.action_high - adapter.action_low) / 2.0
    half = np.where(half > 0, half, 1.0)
    mid = (adapter.action_high + adapter.action_low) / 2.0
    p = int(columns.sum())
    unknowns = n * p + n + m * m
    rows = []
    used = 0
    eye = np.eye(n)
    for x in states:
        u = rng.uniform(adapter.action_low, adapter.action_high)
        # keep the perturbed controls inside the box
        u = mid + 0.98 * (u - mid)
        y = sim.step(x, u)
        if y is None:
            if bar is not None:
                bar.update(1)
            continue
        jx = np.zeros((n, n))
        px = np.zeros((n, n))
        ju = np.zeros((n, m))
        ok = True
        for i in range(n):
            h = settings.delta * sd[i]
            e = np.zeros(n)
            e[i] = h
            f1, f0 = sim.step(x + e, u), sim.step(x - e, u)
            if f1 is None or f0 is None or _kinked(f1, y, f0):
                ok = False
                break
            jx[:, i] = (f1 - f0) / (2 * h)
            px[:, i] = (sim.set(x + e) - sim.set(x - e)) / (2 * h)
        for j in range(m if ok else 0):
            h = settings.delta * half[j]
            e = np.zeros(m)
            e[j] = h
            f1, f0 = sim.step(x, u + e), sim.step(x, u - e)
            if f1 is None or f0 is None or _kinked(f1, y, f0):
                ok = False
                break
            ju[:, j] = (f1 - f0) / (2 * h)
        if bar is not None:
            bar.update(1)
        if not ok or not (np.all(np.isfinite(jx)) and np.all(np.isfinite(ju))):
            continue
        # standardized coordinates z = (x - mean) / sd, w = u / half
        jz = jx * sd[None, :] / sd[:, None]
        pz = px * sd[None, :] / sd[:, None]
        jw = ju * half[None, :] / sd[:, None]
        z = ((x - mean) / sd)[columns]
        zn = ((y - mean) / sd)[columns]
        w = u / half
        tangent = eye - pz
        rows.append(np.hstack([np.kron(z[None, :], jz) - np.kron(zn[None, :], eye), jz - eye,
                               np.kron(w[None, :], jw)]))
        rows.append(np.hstack([np.kron(z[None, :], tangent), tangent, np.zeros((n, m * m))]))
        used += 1
    if not rows:
        raise CartanError(f"cartan: {adapter.name}: no state gave a usable derivative of the step")
    big = np.vstack(rows)
    per = 2 * n  # rows per state
    # the null space from the Gram matrix (an SVD of the stacked rows costs 5-20 times more):
    # its eigenvalues are the squared singular values, exact to about 1e-16 of the largest, far
    # below the gap between the symmetries' (1e-9 relative, the differences' noise) and the
    # rest (1e-4 relative and more, measured on MuJoCo and highway-env). A direction whose
    # residual sits on 3 states or fewer is a symmetry that those states spoil (a contact that
    # switched inside a difference without showing as a kink, in Humanoid-v5): they are
    # dropped, once, and the null space taken again.
    gram = big.T @ big
    ev, vecs = np.linalg.eigh(gram)
    near = vecs[:, : min(len(ev), 12)]
    states_in = len(big) // per
    squares = np.array([np.sum((big[k * per:(k + 1) * per] @ near) ** 2, axis=0)
                        for k in range(states_in)])  # (states, directions)
    outliers = np.zeros(states_in, dtype=bool)
    for d in range(near.shape[1]):  # a direction whose residual sits on 3 states or fewer
        order = np.argsort(squares[:, d])[::-1]
        total = float(squares[:, d].sum())
        if total > 0 and float(squares[order[:3], d].sum()) > 0.9 * total:
            few = order[:3][squares[order[:3], d] > 0.05 * total]
            outliers[few] = True
    if outliers.any() and (~outliers).sum() >= n + 2:
        keep = np.repeat(~outliers, per)
        big = big[keep]
        used -= int(outliers.sum())
        gram = big.T @ big
        ev, vecs = np.linalg.eigh(gram)
    sv = np.sqrt(np.clip(ev[::-1], 0.0, None))
    vt = vecs[:, ::-1].T
    threshold = settings.lie_threshold * float(sv[0])
    null = int(np.sum(sv < threshold))
    basis = vt[len(vt) - null:] if null else np.zeros((0, vt.shape[1]))
    # in the standardized coordinates (where the null vectors are accurate to about 1e-8):
    # reduced row echelon form, translations first, entries below 1e-6 of the pivot are zero
    if null:
        zrows = rref(np.hstack([basis[:, n * p:n * p + n], basis[:, :n * p]]))
        zrows[np.abs(zrows) < 1e-6] = 0.0
        basis = np.hstack([zrows[:, n:], zrows[:, :n], np.zeros((len(zrows), m * m))])
    # back to x-coordinates: xi(x) = A x + b with A = D A_z D^-1 (columns) and b = D b_z - A mean
    gens = []
    for theta in basis:
        az = np.zeros((n, n))
        az[:, columns] = theta[:n * p].reshape(p, n).T
        bz = theta[n * p:n * p + n]
        a = az * sd[:, None] / sd[None, :]
        b = sd * bz - a @ mean
        gens.append(np.concatenate([b, a.reshape(-1, order="F")]))
    # the parts that act on the states, in reduced row echelon form (translations first),
    # entries within 1e-5 of a small fraction snapped to it (the rest is noise of the
    # differences, about 1e-8)
    if gens:
        gens = [_snap(row) for row in rref(np.array(gens))]
    residuals, out = [], []
    lhs_c = np.linalg.pinv(big[:, n * p + n:]) if m else None
    for g in gens:
        b, a = g[:n], g[n:].reshape(n, n, order="F")
        az = a * sd[None, :] / sd[:, None]
        bz = (b + a @ mean) / sd
        theta = np.concatenate([az[:, columns].T.reshape(-1), bz, np.zeros(m * m)])
        # the control part that fits best (least norm), then the residual of the whole
        if m:
            rhs = -big[:, :n * p + n] @ theta[:n * p + n]
            c = lhs_c @ rhs
            theta[n * p + n:] = c
            cw = _snap(c).reshape(m, m, order="F")
        else:
            cw = np.zeros((0, 0))
        residuals.append(float(np.linalg.norm(big @ theta) / max(np.linalg.norm(theta), 1e-300)))
        out.append((a, b, cw * half[:, None] / half[None, :]))
    return LieResult(used, unknowns, sv[::-1][:min(len(sv), 24)].copy(), threshold, null, out,
                     residuals, time.perf_counter() - start)


# --------------------------------------------------------------------------------------------
# From a null-space element to a one-parameter group in closed form
# --------------------------------------------------------------------------------------------

def _integer_ratios(values: np.ndarray, tol: float = 1e-5) -> tuple[np.ndarray, float] | None:
    """(integers k with gcd 1, factor) such that values * factor = k, for positive values whose
    ratios are small fractions; None otherwise."""
    base = float(np.min(values))
    fracs = [rational(v / base, tol, 12) for v in values]
    if any(f is None for f in fracs):
        return None
    lcm = 1
    for f in fracs:
        lcm = lcm * f.denominator // math.gcd(lcm, f.denominator)
    ks = np.array([int(f * lcm) for f in fracs])
    g = 0
    for k in ks:
        g = math.gcd(g, int(k))
    return ks // g, lcm / (g * base)


def make_generator(a: np.ndarray, b: np.ndarray, c: np.ndarray, names, angle_ok: np.ndarray,
                   label: str = "") -> tuple[Generator | None, str]:
    """The one-parameter group of the null-space element (A, b, C), normalized and in closed
    form, or (None, why not)."""
    n, m = len(b), len(c)
    size = max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)))
    if size == 0:
        return None, "acts trivially on the states"
    if float(np.abs(a).max(initial=0.0)) <= 1e-7 * size:
        pivot = int(np.argmax(np.abs(b) > 1e-7 * size))
        direction = rationalize(b / b[pivot], tol=1e-6)
        if direction is None:
            return None, "a translation whose direction is not rational"
        g = translation(n, m, direction, label, pivot)
        cc = rationalize(c / b[pivot], tol=1e-6) if m else np.zeros((0, 0))
        if cc is None:
            return None, "a translation whose control action is not rational"
        if m and np.any(cc):
            g.control = cc
            terms = _fit_terms(cc, ["1", "t", "t2"], 3.0)
            if terms is None:
                return None, "a translation whose control action is not polynomial"
            g.control_terms = terms
        return g, ""
    ev = np.linalg.eigvals(a)
    big = float(np.abs(ev).max())
    hat = np.zeros((n + 1, n + 1))
    hat[:n, :n], hat[:n, n] = a, b
    if big == 0:  # nilpotent with a moving part: a shear
        return None, "a shear (nilpotent, not a translation): not a group cartan solves"
    real, imag = np.abs(ev.real), np.abs(ev.imag)
    if float(real.max()) <= 1e-6 * big:
        kind, values = "rotation", imag[imag > 1e-6 * big]
    elif float(imag.max()) <= 1e-6 * big:
        kind, values = "scaling", real[real > 1e-6 * big]
    else:
        return None, "eigenvalues neither real nor imaginary (a spiral): not a group cartan solves"
    ratios = _integer_ratios(np.unique(np.round(values / values.min(), 9)) * values.min())
    if ratios is None:
        return None, f"a {kind} whose frequencies are not in rational ratios"
    ks, factor = ratios
    hat = hat * factor
    cg = c * factor
    if kind == "rotation":
        names_t = ["1"] + [f"{f} {k}" for k in sorted(set(int(k) for k in ks)) for f in ("cos", "sin")] + ["t"]
        terms = _fit_terms(hat, names_t, np.pi)
        if terms is None:
            return None, "a rotation whose exponential has no rational closed form"
        shift = terms.get("t")
        if shift is not None:
            shifted = [i for i in range(n) if shift[i, n] != 0]
            if np.any(shift[:, :n]) or np.any(shift[n]):
                return None, "a rotation with a screw part (it translates while it turns)"
            if any(not angle_ok[i] or np.any(hat[i, :n]) or np.any(hat[:n, i]) for i in shifted):
                bad = [names[i] for i in shifted if not angle_ok[i]]
                return None, (f"turns and shifts {', '.join(bad) or 'a component'} that is not "
                              f"an angle (its 2 pi shift is not a symmetry)")
            if shift[shifted[0], n] < 0:  # orient: the first shifted angle turns forward
                hat, cg = -hat, -cg
                terms = _fit_terms(hat, names_t, np.pi)
        cterms = {"1": np.eye(m)}
        if m and np.abs(cg).max() > 1e-9:
            cterms = _fit_terms(cg, [t for t in names_t if t != "t"], np.pi)
            if cterms is None:
                return None, "a rotation whose action on the controls has no rational closed form"
        g = Generator("rotation", hat, rationalize(cg, 1e-6) if m else cg, label,
                      tuple(sorted(set(int(k) for k in ks))), None, terms, cterms)
        return g, ""
    # scaling: weights with a sign (exp(k s) for integer k)
    signed = np.linalg.eigvals(hat[:n, :n]).real
    ks = sorted(set(int(round(v)) for v in signed if abs(v) > 1e-6))
    names_s = ["1"] + [f"exp {k}" for k in ks]
    terms = _fit_terms(hat, names_s, 1.0)
    if terms is None:
        return None, "a scaling whose exponential has no rational closed form"
    cterms = {"1": np.eye(m)}
    if m and np.abs(cg).max() > 1e-9:
        cks = sorted(set(int(round(v)) for v in np.linalg.eigvals(cg).real if abs(v) > 1e-6))
        cterms = _fit_terms(cg, ["1"] + [f"exp {k}" for k in cks], 1.0)
        if cterms is None:
            return None, "a scaling whose action on the controls has no rational closed form"
    return Generator("scaling", hat, cg, label, tuple(ks), None, terms, cterms), ""


def describe(g: Generator, names, control_names=()) -> str:
    """A short text: what the one-parameter group moves."""
    n = g.n
    a, b = g.hat[:n, :n], g.hat[:n, n]
    if g.kind == "translation":
        parts = [f"{names[i]} {'+' if b[i] > 0 else '-'}{'' if abs(b[i]) == 1 else _num(abs(b[i]))}t"
                 for i in range(n) if b[i]]
        text = "translate: " + ", ".join(parts)
    elif g.kind == "rotation":
        planes, done = [], set()
        for i in range(n):
            for j in range(n):
                if i < j and (a[i, j] or a[j, i]) and (i, j) not in done:
                    done.add((i, j))
                    planes.append(f"({names[i]}, {names[j]})")
        shifts = [f"{names[i]} + {_coef(b[i])}theta" for i in range(n) if b[i] and not np.any(a[i])]
        text = f"rotate (frequencies {', '.join(map(str, g.freqs))}): " + ", ".join(planes + shifts)
        other = [names[i] for i in range(n) if b[i] and np.any(a[i])]
        if other:
            text += f"; affine in {', '.join(other)}"
    else:
        text = "scale: " + ", ".join(f"{names[i]} exp({_num(a[i, i])}s)" for i in range(n) if a[i, i])
    if g.moves_control():
        moved = [control_names[i] if i < len(control_names) else f"u{i}"
                 for i in range(len(g.control)) if np.any(g.control[i]) or np.any(g.control[:, i])]
        text += "; controls " + ", ".join(moved)
    return text


def _num(v: float) -> str:
    f = Fraction(float(v)).limit_denominator(64)
    return str(f.numerator) if f.denominator == 1 else f"{f.numerator}/{f.denominator}"


# --------------------------------------------------------------------------------------------
# The group: closure, freeness, a cross-section
# --------------------------------------------------------------------------------------------

def _in_span(mat: np.ndarray, basis: list[np.ndarray], tol: float = 1e-8) -> bool:
    if not np.any(np.abs(mat) > tol):
        return True
    if not basis:
        return False
    design = np.array([b.reshape(-1) for b in basis]).T
    coef, *_ = np.linalg.lstsq(design, mat.reshape(-1), rcond=None)
    return float(np.abs(design @ coef - mat.reshape(-1)).max()) <= tol * max(1.0, np.abs(mat).max())


def _stacked(g: Generator) -> np.ndarray:
    """The generator on states and controls as one block-diagonal matrix (for brackets)."""
    n1, m = len(g.hat), len(g.control)
    out = np.zeros((n1 + m, n1 + m))
    out[:n1, :n1] = g.hat
    out[n1:, n1:] = g.control
    return out


def closes(gens: list) -> tuple[bool, str]:
    """Whether the span of ``gens`` is closed under commutators, and rotations commute."""
    mats = [_stacked(g) for g in gens]
    for (i, a), (j, b) in itertools.combinations(enumerate(mats), 2):
        br = a @ b - b @ a
        if gens[i].kind == "rotation" and gens[j].kind == "rotation" and np.abs(br).max() > 1e-8:
            return False, f"does not commute with {gens[i].label or 'a kept rotation'}"
        if not _in_span(br, mats):
            return False, f"its commutator with {gens[i].label} is not in the group"
    return True, ""


def orbit_rank(gens: list, states: np.ndarray, scale: np.ndarray) -> int:
    """The rank of the generators' fields at the states (the orbits' dimension), the median
    over states."""
    if not gens:
        return 0
    ranks = []
    for x in states:
        f = np.array([g.field(x) / scale for g in gens])
        sv = np.linalg.svd(f, compute_uv=False)
        ranks.append(int(np.sum(sv > 1e-6 * max(1.0, sv[0]))))
    return int(np.median(ranks))


@dataclass
class CrossSection:
    normalize: dict  # component index -> value (float)
    where: list  # (component index, ">") strict positivity conditions
    angle_states: list  # component indices declared kind: angle
    choices: list  # one text per generator: how it is normalized


def cross_section(gens: list, states: np.ndarray, circles: list, names) -> tuple[CrossSection | None, str]:
    """One normalization per generator (module docstring, step 5), or (None, why)."""
    n = states.shape[1]
    used: set[int] = set()
    normalize, where, angles, choices = {}, [], [], []
    circle_of = {}
    for i, j, r2 in circles:
        circle_of[(i, j)] = circle_of[(j, i)] = r2
    moved_by_other = {}
    for k, g in enumerate(gens):
        moved_by_other[k] = set()
        for l, h in enumerate(gens):
            if l != k:
                a, b = h.hat[:n, :n], h.hat[:n, n]
                moved_by_other[k] |= {i for i in range(n) if np.any(a[i]) or b[i]}
    for k, g in enumerate(gens):
        if g.kind == "translation":
            p = g.pivot
            if p in used:
                return None, f"two translations pivot on {names[p]}"
            used.add(p)
            normalize[p] = 0.0
            choices.append(f"{names[p]} = 0")
        elif g.kind == "rotation":
            shift = g.terms.get("t")
            options = []
            if shift is not None:
                for i in range(n):
                    if abs(shift[i, n]) == 1 and i not in used:
                        options.append((0, 0.0, ("angle", i)))
            cos1, sin1 = g.terms.get("cos 1"), g.terms.get("sin 1")
            if cos1 is not None:
                for i, j in itertools.combinations(range(n), 2):
                    if i in used or j in used or not _clean_pair(g, i, j):
                        continue
                    radius = float(np.min(np.hypot(states[:, i], states[:, j])))
                    r2 = circle_of.get((i, j))
                    if r2 == 1.0 and not ({i, j} & moved_by_other[k]):
                        options.append((1, -radius, ("circle", i, j)))
                    elif radius > 0:
                        options.append((2, -radius, ("pair", i, j)))
            if not options:
                return None, f"no component to normalize the rotation {g.label} with"
            choice = min(options)[2]
            if choice[0] == "angle":
                i = choice[1]
                used.add(i)
                normalize[i] = 0.0
                angles.append(i)
                choices.append(f"{names[i]} = 0")
            else:
                _, i, j = choice
                used.update((i, j))
                if choice[0] == "circle":
                    normalize[i], normalize[j] = 1.0, 0.0
                    choices.append(f"({names[i]}, {names[j]}) = (1, 0)")
                else:
                    normalize[j] = 0.0
                    where.append(i)
                    choices.append(f"{names[j]} = 0 with {names[i]} > 0")
        else:
            options = []
            for i in range(n):
                row = g.hat[i, :n]
                if i in used or not row[i] or np.any(np.delete(row, i)) or g.hat[i, n]:
                    continue
                signs = np.sign(states[:, i])
                if np.all(signs == signs[0]) and signs[0] != 0:
                    options.append((-float(np.min(np.abs(states[:, i]))), i, float(signs[0])))
            if not options:
                return None, f"no component of constant sign to normalize the scaling {g.label} with"
            _, i, sign = min(options)
            used.add(i)
            normalize[i] = sign
            choices.append(f"{names[i]} = {sign:+g}")
    for k, g in enumerate(gens):  # angle-shifted components are angle states
        shift = g.terms.get("t")
        if g.kind == "rotation" and shift is not None:
            angles.extend(i for i in range(n) if shift[i, n] and i not in angles)
    return CrossSection(normalize, where, sorted(set(angles)), choices), ""


def _clean_pair(g: Generator, i: int, j: int) -> bool:
    """Whether g turns (x_i, x_j) as a plane rotation at frequency 1, depending on nothing else."""
    n1 = len(g.hat)
    cos1, sin1 = g.terms.get("cos 1"), g.terms.get("sin 1")
    if cos1 is None or cos1[i, i] != 1 or cos1[j, j] != 1 or abs(sin1[i, j]) != 1 or sin1[j, i] != -sin1[i, j]:
        return False
    for name, mat in g.terms.items():
        for r in (i, j):
            row = mat[r].copy()
            if name == "cos 1":
                row[r] = 0
            if name == "sin 1":
                row[j if r == i else i] = 0
            if np.any(row[:n1]):
                return False
    return True


# --------------------------------------------------------------------------------------------
# Any gymnasium MuJoCo environment that observes its qpos and qvel
# --------------------------------------------------------------------------------------------

RESERVED = {"sin", "cos", "tan", "exp", "cosh", "sinh", "log", "sqrt", "atan2", "Abs", "pi", "E"}


def identifier(text: str, used: set) -> str:
    """``text`` made a valid, unused spec name (letters, digits, _; a letter first)."""
    import keyword
    import re

    name = re.sub(r"\W", "_", text.encode("ascii", "ignore").decode()) or "c"
    if not name[0].isalpha():
        name = "c_" + name
    if keyword.iskeyword(name) or name in RESERVED:
        name += "_"
    base, k = name, 2
    while name in used:
        name, k = f"{base}_{k}", k + 1
    used.add(name)
    return name


def mujoco_names(model) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """State names (qpos then qvel) and control names from a MuJoCo model's joints and
    actuators: a free joint J gives J_x, J_y, J_z, J_qw, J_qx, J_qy, J_qz and velocities
    J_vx, J_vy, J_vz, J_wx, J_wy, J_wz; a ball joint J_qw.. and J_wx..; a hinge or slide J and
    v_J; an actuator its name, else u_<its joint>."""
    pos = [""] * model.nq
    vel = [""] * model.nv
    for j in range(model.njnt):
        name = model.joint(j).name or f"joint{j}"
        kind, qa, va = int(model.jnt_type[j]), int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        if kind == 0:
            p, v = ["x", "y", "z", "qw", "qx", "qy", "qz"], ["vx", "vy", "vz", "wx", "wy", "wz"]
        elif kind == 1:
            p, v = ["qw", "qx", "qy", "qz"], ["wx", "wy", "wz"]
        else:
            p, v = [None], [None]
        for k, s in enumerate(p):
            pos[qa + k] = name if s is None else f"{name}_{s}"
        for k, s in enumerate(v):
            vel[va + k] = f"v_{name}" if s is None else f"{name}_{s}"
    used: set = set()
    state = tuple(identifier(t or f"x{i}", used) for i, t in enumerate(pos + vel))
    controls = []
    for a in range(model.nu):
        name = model.actuator(a).name
        if not name and int(model.actuator_trntype[a]) == 0:
            name = "u_" + (model.joint(int(model.actuator_trnid[a, 0])).name or f"joint{a}")
        controls.append(identifier(name or f"u{a}", used))
    return state, tuple(controls)


def observation_kwargs(env_id: str) -> dict:
    """The keyword arguments of a gymnasium MuJoCo environment's constructor that make it
    observe qpos followed by qvel: exclude_current_positions_from_observation=False and every
    include_*_in_observation=False it accepts (none for an environment without them)."""
    import importlib
    import inspect

    import gymnasium as gym

    try:
        entry = gym.spec(env_id).entry_point
    except gym.error.Error:
        return {}
    if not isinstance(entry, str) or ":" not in entry:
        return {}
    module, cls = entry.split(":")
    try:
        params = inspect.signature(getattr(importlib.import_module(module), cls).__init__).parameters
    except (ImportError, AttributeError, TypeError, ValueError):
        return {}
    out = {}
    for p in params:
        if p == "exclude_current_positions_from_observation":
            out[p] = False
        elif p.startswith("include_") and p.endswith("_in_observation"):
            out[p] = False
    return out


class MujocoAdapter(ObservationAdapter):
    """``gym:<ID>`` for discovery: a gymnasium MuJoCo environment whose observation is its
    qpos followed by its qvel, with names from its model. ``env_kwargs`` go to ``gym.make``;
    when the environment does not observe qpos and qvel with them, the keyword arguments of
    :func:`observation_kwargs` are added (``added_kwargs`` says which) or a CartanError says
    why the state cannot be set."""

    def __init__(self, env_id: str, env_kwargs: dict | None = None) -> None:
        import gymnasium as gym

        from cartan.harness.config import GYM_PREFIX

        self.name, self.env_id = GYM_PREFIX + env_id, env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.added_kwargs: dict = {}
        env = self._make(self.env_kwargs)
        if not self._observes_state(env):
            extra = {k: v for k, v in observation_kwargs(env_id).items() if k not in self.env_kwargs}
            if extra:
                env.close()
                env = self._make({**self.env_kwargs, **extra})
                self.added_kwargs = extra
        if not self._observes_state(env):
            model = getattr(env.unwrapped, "model", None)
            shape = getattr(env.observation_space, "shape", None)
            env.close()
            what = (f"it observes {shape} numbers, not its qpos and qvel ({model.nq} + {model.nv})"
                    if model is not None else "it is not a MuJoCo environment")
            raise CartanError(f"cartan: cannot set the state of {env_id} from its observation: "
                              f"{what}; cartan discover needs an environment whose observation is "
                              f"its state (qpos followed by qvel for MuJoCo)")
        self.env_kwargs.update(self.added_kwargs)
        self.state_names, self.control_names = mujoco_names(env.unwrapped.model)
        super().__init__()
        self.env = env
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (len(self.control_names),):
            env.close()
            raise CartanError(f"cartan: {env_id} has action space {space}; expected a Box of its "
                              f"{len(self.control_names)} actuators")
        low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            env.close()
            raise CartanError(f"cartan: {env_id} has an unbounded action space {space}")
        self.action_low, self.action_high = low.copy(), high.copy()

    def _make(self, kwargs):
        import gymnasium as gym

        try:
            return gym.make(self.env_id, **kwargs)
        except (gym.error.Error, TypeError, ValueError, ImportError, AttributeError) as exc:
            raise CartanError(f"cartan: cannot make gymnasium environment {self.env_id!r} with "
                              f"{kwargs}: {exc}") from None

    @staticmethod
    def _observes_state(env) -> bool:
        core = env.unwrapped
        model = getattr(core, "model", None)
        if model is None or not hasattr(core, "set_state"):
            return False
        if getattr(env.observation_space, "shape", None) != (model.nq + model.nv,):
            return False
        obs, _ = env.reset(seed=0)
        state = np.concatenate([core.data.qpos, core.data.qvel])
        return bool(np.allclose(np.asarray(obs, np.float64), state, rtol=0, atol=1e-12))

    @property
    def config(self) -> dict:
        return {"env_id": self.env_id, "env_kwargs": self.env_kwargs}

    def _build(self):
        return self._make(self.env_kwargs)

    def set_state(self, x: np.ndarray) -> np.ndarray:
        return set_observed_mujoco_state(self._require_env(), x)


def make_adapter(env: str, env_kwargs: dict | None = None):
    """The adapter ``discover`` runs on: a shipped one by name, else ``gym:<ID>`` as a
    :class:`MujocoAdapter`."""
    from cartan.harness.config import GYM_PREFIX, check_env_name
    from cartan.harness.envs import make_env

    try:
        check_env_name(env)
    except ValueError as exc:
        raise CartanError(f"cartan: {exc}") from None
    if env.startswith(GYM_PREFIX):
        return MujocoAdapter(env[len(GYM_PREFIX):], env_kwargs)
    if env_kwargs:
        raise CartanError(f"cartan: --env-kwargs is for gym:<ID> environments; {env} has its "
                          f"own configuration")
    return make_env(env)


# --------------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------------

@dataclass
class Discovery:
    """Everything :func:`discover` found and tried."""

    env: str
    env_kwargs: dict
    added_kwargs: dict
    state_names: tuple
    control_names: tuple
    settings: Settings
    states: np.ndarray  # the sampled (observed) states
    constant: list  # component indices constant in every state
    circles: list  # (i, j, r2)
    angle_valued: list  # component indices whose 2 pi shift is a symmetry
    candidates: list  # every Candidate tried, in order
    lie: LieResult | None
    group: list  # the Generators of the proposed group, in spec order
    group_test: Candidate | None
    section: CrossSection | None
    notes: list  # plain-text remarks (why a kept generator was left out, ...)
    seconds: float
    steps: int
    sets: int

    @property
    def found(self) -> bool:
        return bool(self.group) and self.section is not None

    def kept_defect(self) -> float:
        """The largest defect among the kept candidates (nan if none)."""
        vals = [c.defect for c in self.candidates if c.kept and math.isfinite(c.defect)]
        return max(vals) if vals else float("nan")

    def refused_defect(self) -> float:
        """The smallest defect among the refused candidates that were tested (nan if none)."""
        vals = [c.defect for c in self.candidates if not c.kept and c.states and math.isfinite(c.defect)]
        return min(vals) if vals else float("nan")


def _bar(progress, total, desc):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="cand" if desc != "states" else "state",
                disable=not progress, leave=False, dynamic_ncols=True)


def discover(adapter, settings: Settings | None = None, progress: bool = True,
             log=None) -> Discovery:
    """Search ``adapter``'s simulator for its symmetry (module docstring); writes nothing."""
    start = time.perf_counter()
    s = settings or Settings()
    say = log or (lambda text: None)
    rng = np.random.default_rng(s.seed)
    sim = Simulator(adapter, s.seed)
    names = tuple(adapter.state_names)
    controls = tuple(adapter.control_names)
    n, m = len(names), len(controls)
    notes: list[str] = []

    # 1. states
    with _bar(progress, s.states, "states") as bar:
        states, attempt = [], 0
        while len(states) < s.states and attempt < 4 * s.states:
            x = sample_state(sim, s.rollout_steps, rng, s.seed + attempt)
            attempt += 1
            if x is not None:
                states.append(x)
                bar.update(1)
    if len(states) < 2:
        raise CartanError(f"cartan: {adapter.name}: fewer than 2 of {attempt} sampled states are "
                          f"admissible; nothing to learn from")
    xs = np.array(states)
    if xs.shape[1] != n:
        raise CartanError(f"cartan: {adapter.name}: its states have {xs.shape[1]} components "
                          f"but it names {n}")
    mean, spread = xs.mean(axis=0), xs.std(axis=0)
    # round-off is no spread (a heading's cos at pi/2 is 6e-17, not 0)
    spread[spread <= 1e-9 * (1 + np.abs(xs).max(axis=0))] = 0.0
    constant = [i for i in range(n) if np.ptp(xs[:, i]) <= 1e-12 * (1 + np.abs(xs[:, i]).max())]
    say(f"{len(xs)} states; constant: {', '.join(names[i] for i in constant) or 'none'}")
    tester = Tester(sim, xs, spread, names, s, rng)
    free = [i for i in range(n) if i not in constant]
    candidates: list[Candidate] = []

    def test(c: Candidate, **kw) -> Candidate:
        tester.verdict(tester.run(c, **kw))
        candidates.append(c)
        return c

    few = xs[: max(2, min(len(xs), s.elementary_states))]

    def test_few(c: Candidate) -> Candidate:
        return test(c, states=few)

    # 2. elementary candidates; the 2 pi shifts first (they say which components are angles)
    pairs = list(itertools.combinations(free, 2)) if s.elementary else []
    total = (2 * len(free) + len(constant) + len(pairs) + len(free) + 1) if s.elementary else n
    with _bar(progress, total, "candidates") as bar:
        angle_ok = np.zeros(n, dtype=bool)
        probe = xs[: min(3, len(xs))]
        completions = [_completed_translation(sim, probe, i, spread, s.delta, names)
                       for i in range(n)]
        for i in free:
            if not completions[i][2]:  # set_state ignores it
                bar.update(1)
                continue
            tester.angles = np.eye(n, dtype=bool)[i]
            c = test_few(Candidate("period", f"shift {names[i]} by 2 pi (is it an angle?)",
                               [angle_shift(n, m, i)]))
            angle_ok[i] = c.kept
            bar.update(1)
        tester.angles = angle_ok
        for i in range(n) if s.elementary else ():
            b, label, _ = completions[i]
            test_few(Candidate("translation", label, [translation(n, m, b, label, i)]))
            bar.update(1)
        for i, j in pairs:
            test_few(Candidate("rotation", f"rotate ({names[i]}, {names[j]})",
                           [pair_rotation(n, m, i, j)]))
            bar.update(1)
        for i in free if s.elementary else ():
            w = np.eye(n)[i]
            test_few(Candidate("scaling", f"scale {names[i]}", [scaling(n, m, w, np.zeros(m))]))
            bar.update(1)
        if s.elementary:
            test_few(Candidate("scaling", "scale every state and control component",
                               [scaling(n, m, np.ones(n), np.ones(m))]))
            bar.update(1)
    say(f"angle-valued components: {', '.join(names[i] for i in range(n) if angle_ok[i]) or 'none'}")

    # 3. combinations: the first-order null space
    # as many perturbed states as derivatives are taken (each its own perturbation, so that
    # they span the state space even when few states were sampled)
    count = lie_count(s, n, m)
    lie_states = _perturbed(sim, xs[np.arange(count) % len(xs)], spread, rng)
    lmean, lspread = lie_states.mean(axis=0), lie_states.std(axis=0)
    lconst = np.ptp(lie_states, axis=0) <= 1e-12 * (1 + np.abs(lie_states).max(axis=0))
    # circles from the perturbed states: they vary every component the simulator holds, so a
    # pair that lies on a circle only because the data never moved it (parking's goal z and
    # heading, each two-valued) does not pass; a cos/sin pair does (set_state projects on it)
    circles = circle_pairs(lie_states, ~lconst)
    say(f"circle pairs: {', '.join(f'({names[i]}, {names[j]})' for i, j, _ in circles) or 'none'}")
    z = (lie_states - lmean) / np.where(lspread > 0, lspread, 1.0)
    z[:, lconst] = 0.0
    columns = independent_columns(z) & ~lconst
    with _bar(progress, count, "derivatives") as bar:
        lie = lie_algebra(sim, lie_states, s, rng, lmean, lspread, columns, bar)
    say(f"first-order null space: {lie.nullity} of {lie.unknowns} unknowns, from {lie.samples} "
        f"states (singular values below {lie.threshold:.1e})")
    combos: list[tuple[Candidate, Generator]] = []
    for (a, b, c), res in zip(lie.generators, lie.residuals):
        g, why = make_generator(a, b, c, names, angle_ok)
        if g is None:
            cand = Candidate("combination", f"null-space element ({why})", [], infinitesimal=res)
            cand.reason = why
            candidates.append(cand)
            continue
        g.label = describe(g, names, controls)
        cand = test(Candidate("combination", g.label, [g], infinitesimal=res))
        combos.append((cand, g))

    # 4. the group
    order = {"translation": 0, "rotation": 1, "scaling": 2}
    kept = [(c, g) for c, g in combos if c.kept]
    kept.sort(key=lambda cg: order[cg[1].kind])
    group: list[Generator] = []
    scale = np.where(spread > 0, spread, 1.0)
    for cand, g in kept:
        trial = group + [g]
        if orbit_rank(trial, xs, scale) < len(trial):
            cand.reason += "; left out: it moves the states along the others (not free)"
            notes.append(f"{g.label}: holds, left out of the group (it adds no new direction)")
            continue
        ok, why = closes(trial)
        if not ok:
            cand.reason += f"; left out: {why}"
            notes.append(f"{g.label}: holds, left out of the group ({why})")
            continue
        group.append(g)
    group_test = None
    section = None
    while group:
        section, why = cross_section(group, xs, circles, names)
        if section is None:
            dropped = group.pop()
            notes.append(f"{dropped.label}: left out ({why})")
            continue
        group_test = test(Candidate("group", "the whole group (random elements of every "
                                    "parameter at once)", list(group)), early_exit=False)
        if group_test.kept:
            break
        dropped = group.pop()
        notes.append(f"{dropped.label}: left out (the whole group with it broke: "
                     f"defect {group_test.defect:.2g})")
        section = None
    if not group:
        section = None
    return Discovery(adapter.name, dict(getattr(adapter, "env_kwargs", {}) or {}),
                     dict(getattr(adapter, "added_kwargs", {}) or {}), names, controls, s, xs,
                     constant, circles, [i for i in range(n) if angle_ok[i]], candidates, lie,
                     group, group_test, section, notes, time.perf_counter() - start, sim.steps,
                     sim.sets)


def _completed_translation(sim: Simulator, probe: np.ndarray, i: int, spread: np.ndarray,
                           delta: float, names) -> tuple[np.ndarray, str, bool]:
    """The translation of component i, completed by what the simulator moves with it (the
    derivative of observe(set(x + t e_i)) at t = 0, when it is the same at every probe state
    and moves i itself by 1); else e_i alone. The third value says whether the simulator holds
    component i at all (False: setting it changes nothing, it follows from the others)."""
    n = probe.shape[1]
    h = delta * (spread[i] if spread[i] > 0 else 1.0)
    e = np.zeros(n)
    e[i] = h
    ds = np.array([(sim.set(x + e) - sim.set(x - e)) / (2 * h) for x in probe])
    d = ds[0]
    label = f"translate {names[i]}"
    if np.max(np.abs(ds - d)) <= 1e-6 and abs(d[i] - 1) <= 1e-6:
        b = rationalize(d, tol=1e-5, denominator=16)
        if b is not None and np.count_nonzero(b) > 1:
            others = [f"{names[j]} {_num(b[j])}" for j in range(n) if j != i and b[j]]
            return b, f"{label} (with {', '.join(others)}, as the simulator moves them)", True
    e_i = np.eye(n)[i]
    if np.max(np.abs(ds[:, i])) <= 1e-6:  # the simulator ignores it: a function of the others
        return e_i, f"{label} (the simulator does not hold it on its own)", False
    return e_i, label, True


def _perturbed(sim: Simulator, xs: np.ndarray, spread: np.ndarray, rng: np.random.Generator,
               tries: int = 5) -> np.ndarray:
    """States for the first-order analysis: each sampled state moved by noise (0.1 of each
    component's spread; 0.1 (1 + |x|) for a component constant in the data) and set, so that
    the states explore every direction the simulator can be moved in (parking's goals always
    point along +-z; a perturbation turns them); the state itself where no perturbed one is
    admissible."""
    size = np.where(spread > 0, 0.1 * spread, 0.1 * (1 + np.abs(xs).max(axis=0)))
    out = []
    for x in xs:
        y = x
        for _ in range(tries):
            trial = x + rng.normal(0.0, 1.0, len(x)) * size
            if sim.adapter.admissible(trial):
                observed = sim.set(trial)
                if np.all(np.isfinite(observed)) and sim.adapter.admissible(observed):
                    y = observed
                    break
        out.append(y)
    return np.array(out)


# --------------------------------------------------------------------------------------------
# The spec
# --------------------------------------------------------------------------------------------

def _param_names(gens: list, taken: set, names) -> list[str]:
    out = []
    rotations = sum(g.kind == "rotation" for g in gens)
    scalings = sum(g.kind == "scaling" for g in gens)
    r = s = 0
    for g in gens:
        if g.kind == "translation":
            base = f"t_{names[g.pivot]}"
        elif g.kind == "rotation":
            r += 1
            base = "theta" if rotations == 1 else f"theta{r}"
        else:
            s += 1
            base = "s" if scalings == 1 else f"s{s}"
        out.append(identifier(base, taken))
    return out


def _symbolic(g: Generator, p, size: int):
    """exp(p hat) as a sympy Matrix in p (cos(k p), sin(k p) expanded in cos p and sin p)."""
    import sympy as sp

    out = sp.zeros(size, size)
    for name, mat in g.terms.items() if size == g.n + 1 else g.control_terms.items():
        if name == "1":
            f = sp.Integer(1)
        elif name == "t":
            f = p
        elif name == "t2":
            f = p ** 2 / 2
        else:
            kind, k = name.split()
            k = int(k)
            if kind == "exp":
                f = sp.exp(k * p)
            else:
                f = sp.expand(sp.expand_trig((sp.cos if kind == "cos" else sp.sin)(k * p)))
        out += f * sp.Matrix(mat.shape[0], mat.shape[1],
                             [sp.Rational(Fraction(float(v)).limit_denominator(64)) for v in mat.reshape(-1)])
    return out


def spec_text(d: Discovery, stem: str, command: str = "") -> str:
    """The discovered group as a cartan spec (YAML text)."""
    import sympy as sp

    if not d.found:
        raise CartanError("cartan: discover found no symmetry; there is no spec to write")
    names, controls = d.state_names, d.control_names
    n, m = len(names), len(controls)
    gens, sec = d.group, d.section
    taken = set(names) | set(controls)
    params = _param_names(gens, taken, names)
    syms = sp.symbols(list(names))
    psyms = sp.symbols(params)
    csyms = sp.symbols(list(controls)) if m else []
    # phi = exp(t_1 xi_1) ... exp(t_r xi_r): the last applied first
    total = sp.eye(n + 1)
    ctotal = sp.eye(m)
    for g, p in zip(gens, psyms):
        total = total * _symbolic(g, p, n + 1)
        if m and g.moves_control():
            ctotal = ctotal * _symbolic(g, p, m)
    image = total * sp.Matrix(list(syms) + [1])
    cimage = ctotal * sp.Matrix(csyms) if m else sp.Matrix([])
    angles = set(sec.angle_states)
    lines = [f"name: {stem}", "description: >"]
    group_name = _group_name(gens)
    text = (f"Discovered by `{command or 'cartan discover ' + d.env}` (seed {d.settings.seed}, "
            f"{len(d.states)} states, horizon {d.settings.horizon}, tolerance "
            f"{d.settings.tol:g}): {group_name}. "
            + " ".join(f"{p}: {g.label}." for p, g in zip(params, gens))
            + f" Every candidate tried, with its defect: the discover report next to this file.")
    if d.env_kwargs:
        import json

        text += f" gymnasium.make keyword arguments: {json.dumps(d.env_kwargs, sort_keys=True)}."
    lines += _wrap_yaml(text, "  ")
    lines.append(f"reference: cartan discover on {d.env}")
    lines.append("")
    lines.append("state:")
    for i, name in enumerate(names):
        lines.append(f"  - {{name: {name}, kind: angle}}" if i in angles else f"  - {name}")
    if m:
        lines.append("control: [" + ", ".join(controls) + "]")
    moved_by_translation = set()
    for g in gens:
        if g.kind == "translation":
            moved_by_translation |= {i for i in range(n) if g.hat[i, n]}
    constraints = [(i, j, r2) for i, j, r2 in d.circles
                   if not ({i, j} & moved_by_translation) and i not in angles and j not in angles
                   and rational(r2, 1e-9, 64) is not None and not _scaled(gens, i, j)]
    if constraints:
        lines.append("constraints:")
        for i, j, r2 in constraints:
            lines.append(f"  - {names[i]}**2 + {names[j]}**2 = {_num(r2)}")
    lines += ["", "group:", f"  name: {_quote(group_name)}", "  params:"]
    for p, g in zip(params, gens):
        kind = {"translation": "real", "rotation": "angle", "scaling": "real"}[g.kind]
        lines.append(f"    - {{name: {p}, kind: {kind}}}")
    law = _law(gens, params, n)
    if law is not None:
        lines.append("  law:")
        for p in params:
            lines.append(f"    {p}: {law[p]}")
    lines += ["", "action:", "  state:"]
    for i, name in enumerate(names):
        expr = sp.expand(image[i])
        lines.append(f"    {name}: {_expr(expr, syms[i] if i in angles else None)}")
    if m and any(g.moves_control() for g in gens):
        lines.append("  control:")
        for k, name in enumerate(controls):
            lines.append(f"    {name}: {_expr(sp.expand(cimage[k]))}")
    lines += ["", "cross_section:", "  normalize: {" + ", ".join(
        f"{names[i]}: {_num(v)}" for i, v in sorted(sec.normalize.items())) + "}"]
    if sec.where:
        lines.append("  where: [" + ", ".join(f"{names[i]} > 0" for i in sec.where) + "]")
    return "\n".join(lines) + "\n"


def _scaled(gens, i, j) -> bool:
    return any(g.kind == "scaling" and (g.hat[i, i] or g.hat[j, j]) for g in gens)


def _expr(expr, angle=None) -> str:
    import sympy as sp

    if angle is not None:  # an angle state: theta + k*alpha, written in that order
        rest = sp.expand(expr - angle)
        return f"{angle} + {sp.sstr(rest)}" if rest != 0 else str(angle)
    return sp.sstr(expr)


def _group_name(gens) -> str:
    t = sum(g.kind == "translation" for g in gens)
    r = sum(g.kind == "rotation" for g in gens)
    s = sum(g.kind == "scaling" for g in gens)
    parts = []
    if r:
        parts.append("SO(2)" if r == 1 else f"SO(2)^{r}")
    if s:
        parts.append("R+" if s == 1 else f"(R+)^{s}")
    head = " x ".join(parts)
    if t:
        trans = "R" if t == 1 else f"R^{t}"
        return f"{head} x| {trans}" if head else trans
    return head or "trivial"


def _law(gens, params, n):
    """The composition law of phi_g = T(t) R(theta) S(s) (translations after the rest), as
    expressions in the parameters suffixed _1 and _2, or None when the translations are not
    read off their pivots."""
    import sympy as sp

    one = {p: sp.Symbol(f"{p}_1") for p in params}
    two = {p: sp.Symbol(f"{p}_2") for p in params}
    law = {}
    trans = [(g, p) for g, p in zip(gens, params) if g.kind == "translation"]
    rest = [(g, p) for g, p in zip(gens, params) if g.kind != "translation"]
    for g, p in rest:
        law[p] = sp.sstr(one[p] + two[p])
    if trans:
        lin = sp.eye(n)
        for g, p in rest:
            lin = lin * _symbolic(g, one[p], n + 1)[:n, :n]
        vec = sp.zeros(n, 1)
        for g, p in trans:
            vec += two[p] * sp.Matrix(n, 1, [sp.Rational(Fraction(float(v)).limit_denominator(64))
                                              for v in g.hat[:n, n]])
        moved = lin * vec
        for g, p in trans:
            law[p] = sp.sstr(sp.expand(one[p] + moved[g.pivot]))
    return law


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _wrap_yaml(text: str, indent: str, width: int = 96) -> list[str]:
    import textwrap

    return [indent + line for line in textwrap.wrap(text, width - len(indent),
                                                    break_on_hyphens=False)]


def _coef(v: float) -> str:
    """A coefficient before a parameter: '' for 1, '-' for -1, else the fraction and '*'."""
    text = _num(v)
    return {"1": "", "-1": "-"}.get(text, text + "*")
