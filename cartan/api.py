"""The small public API over the pipeline: derive a spec, render it, write it all or nothing."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp

from . import budget, codegen, solver, spec
from .errors import CartanError, Collector, SpecError
from .files import Staged, module_stem, write_all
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
            f"  gamma(x)    = ({', '.join(solver.gamma_parts(f, fmt=solver.matrix_text))})",
            f"  gamma(x)^-1 = ({', '.join(solver.gamma_parts(f, inverse=True, fmt=solver.matrix_text))})",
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


DEFAULT_TIMEOUT = 120.0  # seconds per spec
MAX_TIMEOUT = 1e6  # seconds: about 11.6 days, within what every platform's interval timer holds

# What sympy raises when a spec asks for more than it can do (not a bug in cartan): reported as
# a problem with the spec, at the step that failed.
SYMPY_LIMITS = (sp.polys.polyerrors.BasePolynomialError, NotImplementedError, RecursionError, OverflowError)


def derive(path: str | os.PathLike, seed: int = 0, timeout: float | None = DEFAULT_TIMEOUT) -> Derivation:
    """Parse, solve and check one spec. Writes nothing; raises :class:`SpecError` on bad input.

    ``seed`` fixes the random points of the numerical checks, so results are reproducible.
    ``timeout`` (seconds, None for none) bounds the whole derivation; running out raises a
    SpecError naming the step that was running. The limit needs the main thread (SIGALRM);
    elsewhere the derivation runs unbounded.
    """
    if timeout is not None:
        ok = isinstance(timeout, (int, float)) and not isinstance(timeout, bool) and 0 <= timeout <= MAX_TIMEOUT
        if not ok:
            raise CartanError(f"error: timeout must be a number of seconds from 0 to {MAX_TIMEOUT:.0f} "
                              f"(None for no limit), got {timeout!r}")
    start = time.perf_counter()
    system = None
    try:
        with budget.limit(timeout):
            with budget.step("reading the spec"):
                system = spec.load(path)
            frame = solver.solve_frame(system, np.random.default_rng(seed))
            with budget.step("the float64 check of the frame's constants", ("cross_section",)):
                solver.check_constants(frame)
    except budget.OutOfTime as exc:
        raise _step_error(path, system, exc, f"the derivation ran out of its time budget ({timeout:g} s) in", "",
                          "raise it with --timeout SECONDS (timeout= in cartan.derive)") from None
    except SYMPY_LIMITS as exc:
        raise _step_error(path, system, exc, "sympy could not complete", f" ({type(exc).__name__}: {str(exc)[:200]})",
                          "the spec may be outside what cartan can solve in closed form") from None
    return Derivation(system, frame, time.perf_counter() - start)


def _step_error(path, system, exc, head, tail, advice) -> SpecError:
    """``head <the step> tail; <the step's hint>; advice``, at the step's key in the spec."""
    where = budget.step_of(exc) or budget.Step("the derivation")
    hint = f"; {where.hint}" if where.hint else ""
    c = system.collector() if system is not None else Collector(spec.shown_path(Path(path)))
    c.add(where.key, f"{head} {where.describe()}{tail}{hint}; {advice}")
    return SpecError(c.problems)


PACKAGE_INIT = '''"""Moving-frame modules generated by cartan from YAML symmetry specs (``cartan derive``).

Each ``<stem>_numpy.py`` / ``<stem>_torch.py`` here is a generated module satisfying
``cartan.Frame``; import one as ``from <this package> import <stem>_torch``.
"""
'''


def module_stems(spec_files) -> dict[str, str]:
    """{spec file: module stem} (:func:`cartan.files.module_stem` of each file name).

    Raises :class:`CartanError` naming the files when two specs would write the same modules.
    """
    pairs = [(str(f), module_stem(Path(f).stem)) for f in spec_files]
    by_stem: dict[str, list[str]] = {}
    for f, stem in pairs:
        by_stem.setdefault(stem, []).append(f)
    clashes = [f"{' and '.join(fs)} would write the same files {stem}_*" for stem, fs in by_stem.items() if len(fs) > 1]
    if clashes:
        raise CartanError(f"error: {'; '.join(clashes)}; derive them into different folders (-o) or rename one")
    return dict(pairs)


def write(derivations, out_dir: str | os.PathLike, backends=codegen.BACKENDS, staged: Staged | None = None) -> list[Path]:
    """Write each derivation's modules to ``out_dir``, all or nothing; returns the files written.

    ``out_dir`` becomes an importable package: an ``__init__.py`` (:data:`PACKAGE_INIT`) is added
    unless one exists. With ``staged`` (a :class:`cartan.files.Staged` block) the files join that
    block and are written when it ends; otherwise they are written before this returns. Raises
    :class:`CartanError` (nothing written) for two specs with one module stem or a bad output path.
    """
    if isinstance(derivations, Derivation):
        derivations = [derivations]
    module_stems([d.system.file for d in derivations])
    out = Path(out_dir)
    rendered = {}
    for d in derivations:
        rendered.update(d.sources(backends))
    if not os.path.lexists(out / "__init__.py"):
        rendered["__init__.py"] = PACKAGE_INIT
    return write_all({out / name: text for name, text in rendered.items()}, staged)


__all__ = ["Derivation", "derive", "write", "SpecError"]
