"""Check a declared symmetry against the simulator (``cartan check-symmetry ENV SPEC``).

A spec claims that its group action commutes with the environment's step:
``step(phi_g(x), psi_g(u)) = phi_g(step(x, u))`` for every state x, control u and group element
g. :func:`check_symmetry` tests the claim where it matters, on the simulator itself:

1. states are sampled by running a random policy (uniform in the action box) for a random
   number of steps (1 to ``rollout_steps``) from seeded resets;
2. each state x gets a random group element g from the frame module's ``sample_group``, its
   real parameters (translations) scaled to the spread of the data in the components they
   move (so a translation is about as large as the observed positions; a parameter that moves
   only constant components, such as Reacher-v4's fingertip z, gets scale 0); g is redrawn
   (up to ``tries`` times) until ``phi_g(x)`` is admissible for the simulator (cars inside the
   parking lot's walls, Reacher's target inside its joints' range), else the state is skipped;
3. the simulator is put in state x (``adapter.set_state``), stepped ``horizon`` times with
   controls u_1..u_H, and put in phi_g(x) and stepped with psi_g(u_1)..psi_g(u_H); the
   commutation error of each state component is |phi_g(y_k) - y'_k| over the H steps. Setting
   phi_g(x) also reports what the simulator observes there: a spec whose phi_g(x) is not a
   state the simulator can be in (e.g. one that moves a component that is a function of the
   others) shows up as a set-state residual |observe(set(phi_g x)) - phi_g x|.

x itself is first replaced by what the simulator observes once set to it: an observation may
hold more than the simulator's state (MuJoCo Reacher computes the fingertip from the body
positions of the last substep, before the final integration, so an observation after a step is
not exactly the observation of its own qpos; the difference is up to 1e-3).

Angle-valued components (a state declared ``{name: theta, kind: angle}`` in the spec: radians,
theta and theta + 2 pi the same state) follow cartan's one angle rule (:mod:`cartan.circle`):
their differences are taken on the circle, wrapped to (-pi, pi] before the absolute value, so
a heading that one copy reports as pi - 1e-9 and the other as -pi + 1e-9 (the two sides of the
seam) differs by 2e-9, not 2 pi. They are found from the frame module itself
(:func:`cartan.circle.state_angles`: the components its ``phi`` wraps), so a generated module
works as well as a spec.

A pair is skipped when either copy crashes (parking: ``info["crashed"]``). The check fails when
the largest error or residual of any component exceeds ``tol``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cartan import circle
from cartan.errors import CartanError

__all__ = ["SymmetryReport", "angle_components", "check_symmetry", "parameter_scales",
           "sample_states"]


@dataclass(frozen=True)
class SymmetryReport:
    """The outcome of :func:`check_symmetry`; arrays are per state component (``names``)."""

    env: str
    spec: str
    names: tuple[str, ...]
    max_error: np.ndarray  # max over pairs and steps of |phi_g(step(x, u)) - step(phi_g x, psi_g u)|
    mean_error: np.ndarray  # mean of the same
    max_residual: np.ndarray  # max |observe(set_state(phi_g x)) - phi_g x|
    scales: tuple[float, ...]  # per group parameter, as passed to sample_group
    pairs: int  # (state, group element) pairs checked
    skipped: int  # states without an admissible group element, or where a copy crashed
    horizon: int
    tol: float
    angles: tuple[str, ...] = ()  # components compared modulo 2 pi (wrapped to (-pi, pi])

    @property
    def broken(self) -> tuple[str, ...]:
        """The components whose error or residual exceeds the tolerance."""
        bad = np.maximum(self.max_error, self.max_residual) > self.tol
        return tuple(n for n, b in zip(self.names, bad) if b)

    @property
    def passed(self) -> bool:
        return self.pairs > 0 and not self.broken

    def format(self) -> str:
        """A plain-text report: one line per component, then the verdict."""
        lines = [f"check-symmetry {self.env} {self.spec}: {self.pairs} pairs, {self.skipped} "
                 f"skipped, horizon {self.horizon}, tolerance {self.tol:g}",
                 "group parameter scales: " + ", ".join(f"{s:.3g}" for s in self.scales),
                 *([f"angle components, compared modulo 2 pi: {', '.join(self.angles)}"]
                   if self.angles else []),
                 f"{'component':<16} {'max error':>10} {'mean error':>10} {'set residual':>12}"]
        for name, mx, mean, res in zip(self.names, self.max_error, self.mean_error,
                                       self.max_residual):
            flag = "  BROKEN" if max(mx, res) > self.tol else ""
            lines.append(f"{name:<16} {mx:10.2e} {mean:10.2e} {res:12.2e}{flag}")
        if self.pairs == 0:
            lines.append("FAIL: no state admitted a group element; nothing was checked")
        elif self.broken:
            lines.append(f"FAIL: the symmetry breaks in {', '.join(self.broken)} (error above "
                         f"{self.tol:g})")
        else:
            worst = float(np.max(np.maximum(self.max_error, self.max_residual)))
            lines.append(f"OK: the action commutes with the step (largest error {worst:.2e})")
        return "\n".join(lines)


def _random_control(adapter, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(adapter.action_low, adapter.action_high)


def sample_states(adapter, n: int, rollout_steps: int, rng: np.random.Generator,
                  seed: int) -> np.ndarray:
    """``n`` states, each after 1 to ``rollout_steps`` random-policy steps from a seeded reset
    (an episode that ends earlier gives its last state before the end)."""
    states = []
    for episode in range(n):
        x = adapter.reset(seed=seed + episode)
        for _ in range(int(rng.integers(1, rollout_steps + 1))):
            x_next, terminated, truncated = adapter.step(_random_control(adapter, rng))
            if terminated or truncated:
                break
            x = x_next
        states.append(x)
    return np.array(states)


def parameter_scales(frame, states: np.ndarray, rng: np.random.Generator) -> tuple[float, ...]:
    """One ``sample_group`` scale per parameter: for a real parameter the largest standard
    deviation of the data among the components it moves; 1 for the others (angles are drawn
    uniformly whatever the scale) and 0.1 for positive (scaling) parameters."""
    g = frame.sample_group(len(states), rng)
    base = frame.phi(g, states)
    scales = []
    for j, kind in enumerate(frame.PARAM_KINDS):
        if kind != "real":
            scales.append(0.1 if kind == "positive" else 1.0)
            continue
        shifted = g.copy()
        shifted[:, j] += 1.0
        moved = np.any(np.abs(frame.phi(shifted, states) - base) > 1e-9, axis=0)
        scales.append(float(np.max(np.std(states[:, moved], axis=0))) if moved.any() else 0.0)
    return tuple(scales)


def angle_components(frame, states: np.ndarray | None = None) -> tuple[str, ...]:
    """The names of ``frame``'s angle-valued state components (the spec's ``kind: angle``
    states): :func:`cartan.circle.state_angles` by name. ``states`` is not needed (kept for
    callers that pass it)."""
    return tuple(frame.STATE_NAMES[i] for i in circle.state_angles(frame))


def _crashed(adapter) -> bool:
    return any(adapter.info.get("crashed", ()))


def _rollout(adapter, x: np.ndarray, controls: np.ndarray):
    """(observed x after setting it, the states after each control), or None on a crash."""
    observed = adapter.set_state(x)
    out = []
    for u in controls:
        y, _, _ = adapter.step(u)
        if _crashed(adapter):
            return None
        out.append(y)
    return observed, np.array(out)


def check_symmetry(adapter, frame, states: int = 100, rollout_steps: int = 20, horizon: int = 1,
                   seed: int = 0, tol: float = 1e-6, tries: int = 20, spec: str = "",
                   scale: dict | None = None, angles=None) -> SymmetryReport:
    """Check ``frame``'s group action (a numpy frame module) against ``adapter``'s simulator.

    See the module docstring for the procedure. ``scale`` maps parameter names to the
    ``sample_group`` scales to use instead of the data's (0 keeps a parameter at its identity,
    for real parameters). ``CartanError`` when the frame's state or control does not match the
    environment's, a ``scale`` name is not a parameter, or the environment cannot set its state.
    """
    names = tuple(frame.STATE_NAMES)
    if len(names) != adapter.state_dim or len(frame.CONTROL_NAMES) != adapter.control_dim:
        raise CartanError(f"cartan: {spec or frame.SPEC} has {len(names)} state and "
                          f"{len(frame.CONTROL_NAMES)} control components but {adapter.name} has "
                          f"{adapter.state_dim} and {adapter.control_dim}")
    unknown = sorted(set(scale or {}) - set(frame.PARAM_NAMES))
    if unknown:
        raise CartanError(f"cartan: --scale names {', '.join(unknown)}, not parameters of "
                          f"{spec or frame.SPEC} ({', '.join(frame.PARAM_NAMES)})")
    if angles is not None:
        angles = tuple(angles)
        unknown = sorted(set(angles) - set(names))
        if unknown:
            raise CartanError(f"cartan: angles {', '.join(unknown)} are not state components of "
                              f"{spec or frame.SPEC} ({', '.join(names)})")
    rng = np.random.default_rng(seed)
    xs = sample_states(adapter, states, rollout_steps, rng, seed)
    if angles is None:
        angles = angle_components(frame)
    on_circle = tuple(i for i, n in enumerate(names) if n in angles)

    def difference(a, b):
        return np.abs(circle.difference(np.asarray(a, dtype=np.float64), b, on_circle))

    scales = tuple(float((scale or {}).get(name, s))
                   for name, s in zip(frame.PARAM_NAMES, parameter_scales(frame, xs, rng)))
    errors, residuals, skipped = [], [], 0
    for sampled in xs:
        x = adapter.set_state(sampled)  # what the simulator holds (see the module docstring)
        candidates = frame.sample_group(tries, rng, scale=scales)
        moved = frame.phi(candidates, np.broadcast_to(x, (tries, len(x))))
        ok = [k for k in range(tries) if adapter.admissible(moved[k])]
        controls = np.array([_random_control(adapter, rng) for _ in range(horizon)])
        if not ok:
            skipped += 1
            continue
        g, x_moved = candidates[ok[0]], moved[ok[0]]
        base = _rollout(adapter, x, controls)
        other = _rollout(adapter, x_moved, frame.psi(np.broadcast_to(g, (horizon, len(g))),
                                                     controls))
        if base is None or other is None:
            skipped += 1
            continue
        expected = frame.phi(np.broadcast_to(g, (horizon, len(g))), base[1])
        errors.append(difference(expected, other[1]))
        residuals.append(difference(other[0], x_moved))
    pairs = len(errors)
    err = np.concatenate(errors) if errors else np.zeros((0, len(names)))
    res = np.array(residuals) if residuals else np.zeros((0, len(names)))

    def reduce(a, fn):
        return fn(a, axis=0) if len(a) else np.zeros(len(names))

    return SymmetryReport(env=adapter.name, spec=spec or frame.SPEC, names=names,
                          max_error=reduce(err, np.max), mean_error=reduce(err, np.mean),
                          max_residual=reduce(res, np.max), scales=scales, pairs=pairs,
                          skipped=skipped, horizon=horizon, tol=tol,
                          angles=tuple(n for n in names if n in angles))
