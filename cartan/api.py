"""The small public API over the pipeline: derive a spec, render it, write it atomically."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp

from . import codegen, solver, spec
from .errors import CartanError, SpecError
from .files import write_atomic
from .group import sample_params


@dataclass
class Derivation:
    """A solved spec: the parsed system, its frame, and how long solving took."""

    system: spec.System
    frame: solver.Frame
    seconds: float

    # --- names and expressions -------------------------------------------------------
    @property
    def state_names(self):
        return self.system.state_names

    @property
    def control_names(self):
        return self.system.control_names

    @property
    def param_names(self):
        return self.system.param_names

    @property
    def param_kinds(self):
        return self.frame.param_kinds

    @property
    def reduced_names(self):
        return self.frame.reduced_names

    @property
    def gamma_exprs(self):
        return self.frame.gamma

    @property
    def gamma_inv_exprs(self):
        return self.frame.gamma_inv

    @property
    def rho_exprs(self):
        return self.frame.rho

    @property
    def constraints(self):
        return self.system.constraints

    # --- sampling (for checks and tests) -----------------------------------------------
    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """States on the constraint set, inside the frame's domain, away from the singular set."""
        return solver.sample_states(self.frame, rng, n)

    def sample_group(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Random group elements (n, r) in the spec's parameter order (angles in radians)."""
        return sample_params(self.param_kinds, rng, n)

    def sample_controls(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(n, len(self.control_names)))

    # --- output --------------------------------------------------------------------------
    def sources(self, backends=codegen.BACKENDS) -> dict[str, str]:
        return codegen.render(self.frame, backends)

    def summary(self) -> str:
        f, s = self.frame, self.system
        lines = [
            f"{s.file}: {s.name}",
            f"  state n = {len(s.state)}, group r = {len(s.params)} ({s.group_name or 'unnamed'}), "
            f"reduced = {len(f.reduced)}, control m = {len(s.control)}",
            f"  gamma(x)    = {_tup(f.gamma)}",
            f"  gamma(x)^-1 = {_tup(f.gamma_inv)}",
            f"  rho(x)      = {_tup(f.rho)}",
            f"  g1 * g2     = {_tup(f.law)} ({f.law_source})",
            "  singular set: " + ("; ".join(solver.singular_text(c) for c in f.singular) or "none"),
        ]
        if f.domain:
            lines.append("  domain: " + "; ".join(f"{sp.sstr(d)} > 0" for d in f.domain))
        lines.append(f"  rho invariance: {f.invariance}")
        lines.append(f"  solved in {self.seconds:.2f} s")
        return "\n".join(lines)


def _tup(exprs):
    return "(" + ", ".join(sp.sstr(e) for e in exprs) + ")"


def derive(path: str | os.PathLike, seed: int = 0) -> Derivation:
    """Parse, solve and check one spec. Writes nothing; raises :class:`SpecError` on bad input.

    ``seed`` fixes the random points of the numerical checks, so results are reproducible.
    """
    start = time.perf_counter()
    system = spec.load(path)
    frame = solver.solve_frame(system, np.random.default_rng(seed))
    return Derivation(system, frame, time.perf_counter() - start)


def write(derivations, out_dir: str | os.PathLike, backends=codegen.BACKENDS) -> list[Path]:
    """Render every derivation first, then write all files atomically (nothing half-written).

    Files are written to a temporary name in ``out_dir`` and renamed into place, so a failure
    while rendering leaves the folder as it was.
    """
    if isinstance(derivations, Derivation):
        derivations = [derivations]
    rendered = {}
    for d in derivations:
        rendered.update(d.sources(backends))
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CartanError(f"error: output path {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return [write_atomic(out / name, text) for name, text in rendered.items()]


__all__ = ["Derivation", "derive", "write", "SpecError"]
