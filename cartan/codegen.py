"""Layer 4: print a derived :class:`~cartan.solver.Frame` as numpy and torch modules.

sympy's printers are subclassed (never string-patched) and every function body goes through
common-subexpression elimination; the jinja2 templates in ``templates/`` only lay out the
strings prepared here. Output is deterministic: no timestamps, no absolute paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import jinja2
import sympy as sp
from sympy.printing.numpy import NumPyPrinter

from . import __version__
from .solver import Frame, delta_symbol, singular_text
from .spec import law_symbols

TEMPLATES = "templates"  # package data of cartan (cartan/templates links to the top-level folder)
BACKENDS = ("numpy", "torch")


class _PowMixin:
    """Readable powers: x**2, 1/x, sqrt(x), 1/sqrt(x) instead of pow() calls or float exponents."""

    def _print_Pow(self, expr, rational=False):
        base, exp = expr.base, expr.exp
        if exp == sp.Rational(1, 2):
            return f"{self._sqrt}({self._print(base)})"
        if exp == -sp.Rational(1, 2):
            return f"1/{self._sqrt}({self._print(base)})"
        if exp.is_Integer and exp < 0:
            inner = sp.Pow(base, -exp, evaluate=False) if exp != -1 else base
            return f"1/{self.parenthesize(inner, sp.printing.precedence.PRECEDENCE['Pow'])}"
        if exp.is_Integer:
            return f"{self.parenthesize(base, sp.printing.precedence.PRECEDENCE['Pow'])}**{int(exp)}"
        return super()._print_Pow(expr, rational=rational)


class NumpyCodePrinter(_PowMixin, NumPyPrinter):
    _sqrt = "numpy.sqrt"


def _torch_printer_class():
    # sympy.printing.pytorch imports torch (over a second): only when the torch backend is asked for.
    from sympy.printing.pytorch import TorchPrinter

    class TorchCodePrinter(_PowMixin, TorchPrinter):
        _sqrt = "torch.sqrt"

    return TorchCodePrinter


PRINTERS = {"numpy": lambda: NumpyCodePrinter, "torch": _torch_printer_class}


@dataclass
class Function:
    """One generated function, as strings for the template.

    A public function allocates its outputs and calls a kernel ``_<name>`` that assigns each
    output column (``out[..., i] = ...``); the ``_blocked`` helper runs the kernel over blocks of
    rows for large batches, so each block's columns stay in cache.
    """

    name: str
    args: str
    summary: str
    shapes: str
    body: list  # the public function's statements (the last one returns)
    kernel_args: str  # arguments of the kernel (inputs, then outputs); "" when there is no kernel
    unpack: list  # printed unpacking statements
    lines: list  # (local name, printed expression): common subexpressions
    assigns: list  # (output, column, printed expression)


def _printer(backend):
    return PRINTERS[backend]()({"fully_qualified_modules": True, "allow_unknown_functions": False})


def _unpack(backend, arg, syms, used):
    """Statements binding the used components of ``arg`` to their names."""
    if not any(sym in used for sym in syms):
        return []
    if backend == "torch":  # one unbind call instead of one select per column
        names = [sym.name if sym in used else "_" for sym in syms]
        return [f"{', '.join(names)}{',' if len(names) == 1 else ''} = {arg}.unbind(-1)"]
    return [f"{sym.name} = {arg}[..., {i}]" for i, sym in enumerate(syms) if sym in used]


def _function(backend, name, args, summary, shapes, inputs, outputs):
    """Print one function: ``inputs`` is [(arg, symbols)], ``outputs`` is [(kind, exprs)]."""
    printer = _printer(backend)  # a fresh printer per function: printers keep state between calls
    arg_names = [arg for arg, _ in inputs]
    computed = [(k, exprs) for k, (kind, exprs) in enumerate(outputs) if kind != "passthrough"]
    flat = [e for _, exprs in computed for e in exprs]
    temps = sp.numbered_symbols("_t")
    replacements, reduced = sp.cse(flat, symbols=temps, order="canonical") if flat else ([], [])
    used = set()
    for e in [r for _, r in replacements] + list(reduced):
        used |= e.free_symbols
    out_names = ["out"] if len(computed) == 1 else [f"out{k}" for k, _ in computed]
    assigns, pos = [], 0
    for out, (_, exprs) in zip(out_names, computed):
        for i, e in enumerate(reduced[pos:pos + len(exprs)]):
            assigns.append((out, i, printer.doprint(e)))
        pos += len(exprs)
    # The public function's return value: kernel outputs and passed-through inputs, in order.
    widths = ", ".join(str(len(ex)) for _, ex in computed) + ("," if len(computed) == 1 else "")
    call = f"_blocked(_{name}, ({widths}), {', '.join(arg_names)})"
    parts, slot = [], 0
    for kind, exprs in outputs:
        if kind == "passthrough":  # an identity output: its input at the joint batch shape
            others = [a for a in arg_names if a != exprs]
            parts.append(f"_broadcast({', '.join([exprs] + others)})" if others else exprs)
        else:
            parts.append(f"{'outs' if len(outputs) > 1 else call}[{slot}]")
            slot += 1
    if len(outputs) == 1:
        body = [f"return {parts[0]}"]
    else:
        body = ([f"outs = {call}"] if computed else []) + [f"return {', '.join(parts)}"]
    return Function(
        name=name, args=args, summary=summary, shapes=shapes, body=body,
        kernel_args=", ".join(arg_names + out_names) if computed else "",
        unpack=[line for arg, syms in inputs for line in _unpack(backend, arg, syms, used)],
        lines=[(str(t), printer.doprint(e)) for t, e in replacements],
        assigns=assigns,
    )


def _tuple_text(exprs):
    return "(" + ", ".join(sp.sstr(e) for e in exprs) + ("," if len(exprs) == 1 else "") + ")"


def module_context(frame: Frame, spec_path: str, backends=BACKENDS) -> dict:
    """Everything the templates need, as plain strings and lists."""
    s = frame.system
    x, u, params = s.state, s.control, tuple(p.symbol for p in s.params)
    n, m, r, k = len(x), len(u), len(params), len(frame.reduced)
    g1, g2 = law_symbols(s.params)
    to_params = frame.coords_as_params()
    phi = tuple(sp.expand(e.xreplace(to_params)) for e in frame.phi)
    inv_sub = dict(zip([c for cs in frame.coords for c in cs], frame.inverse_coords))
    phi_inv = tuple(sp.expand(e.xreplace(inv_sub)) for e in frame.phi)
    psi = tuple(sp.expand(e.xreplace(to_params)) for e in frame.psi)
    deltas = tuple(delta_symbol(v) for v in x)
    identity_control = tuple(frame.canonical_control) == tuple(u)
    spec = {
        "gamma": ("state", [("state", x)], [("out", frame.gamma)],
                  "Moving frame: the group element that moves ``state`` onto the cross-section.",
                  f"state (..., {n}) -> group (..., {r})"),
        "gamma_inv": ("state", [("state", x)], [("out", frame.gamma_inv)],
                      "Group inverse of the moving frame: moves the canonical point back to ``state``.",
                      f"state (..., {n}) -> group (..., {r})"),
        "rho": ("state", [("state", x)], [("out", frame.rho)],
                "Invariant reduced coordinates rho(x) = phi^b_{gamma(x)}(x).",
                f"state (..., {n}) -> reduced (..., {k})"),
        "phi": ("group, state", [("group", params), ("state", x)], [("out", phi)],
                "The group action on states, phi_g(x).",
                f"group (..., {r}), state (..., {n}) -> state (..., {n}); batch shapes broadcast"),
        "phi_inv": ("group, state", [("group", params), ("state", x)], [("out", phi_inv)],
                    "The action of the inverse element, phi_{g^-1}(x).",
                    f"group (..., {r}), state (..., {n}) -> state (..., {n}); batch shapes broadcast"),
        "psi": ("group, control", [("group", params), ("control", u)],
                [("passthrough", "control")] if all(a == b for a, b in zip(psi, u)) else [("out", psi)],
                "The group action on controls, psi_g(u).",
                f"group (..., {r}), control (..., {m}) -> control (..., {m})"),
        "compose": ("group1, group2", [("group1", g1), ("group2", g2)], [("out", frame.law)],
                    "The group law g1 * g2, with phi_{g1 g2} = phi_{g1} o phi_{g2}.",
                    f"group1 (..., {r}), group2 (..., {r}) -> group (..., {r})"),
        "inverse": ("group", [("group", params)], [("out", frame.inverse)],
                    "The group inverse g^-1.", f"group (..., {r}) -> group (..., {r})"),
        "canonicalize": ("state, control", [("state", x), ("control", u)],
                         [("out", frame.rho),
                          ("passthrough", "control") if identity_control else ("out", frame.canonical_control)],
                         "The network's input: (rho(x), psi_{gamma(x)}(u)).",
                         f"state (..., {n}), control (..., {m}) -> (reduced (..., {k}), control (..., {m}))"),
        "reconstruct": ("state, delta_bar", [("state", x), ("delta_bar", deltas)], [("out", frame.reconstruct)],
                        "The paper's Delta F: phi_{gamma(x)}^-1(delta_bar + phi_{gamma(x)}(x)) - x.",
                        f"state (..., {n}), delta_bar (..., {n}) -> delta (..., {n})"),
        "reduce_delta": ("state, delta", [("state", x), ("delta", deltas)], [("out", frame.reduce_delta)],
                         "Inverse of ``reconstruct``: phi_{gamma(x)}(x + delta) - phi_{gamma(x)}(x).",
                         f"state (..., {n}), delta (..., {n}) -> delta_bar (..., {n})"),
    }
    per_backend = {}
    for backend in backends:
        per_backend[backend] = [
            _function(backend, name, args, summary, shapes, inputs, outputs)
            for name, (args, inputs, outputs, summary, shapes) in spec.items()
        ]
    kinds = {"real": "real", "angle": "angle, radians", "positive": "positive"}
    doc = {
        "title": f"{s.name}: {s.description}".strip(),
        "reference": s.reference,
        "shapes": [
            ("state", n, ", ".join(s.state_names)),
            ("control", m, ", ".join(s.control_names) or "(none)"),
            ("group", r, ", ".join(f"{p.name} ({kinds[p.kind]})" for p in s.params)),
            ("reduced", k, ", ".join(frame.reduced_names) or "(none)"),
        ],
        "group_name": s.group_name,
        "cross_section": ", ".join(f"{v.name} = {sp.sstr(c)}" for v, c in s.normalize.items()),
        "where": [sp.sstr(w) + " > 0" for w in s.where],
        "formulas": [("gamma(x)", _tuple_text(frame.gamma)), ("gamma(x)^-1", _tuple_text(frame.gamma_inv)),
                     ("rho(x)", _tuple_text(frame.rho)), ("g1 * g2", _tuple_text(frame.law) + f"  [{frame.law_source}]")],
        "singular": [singular_text(c) for c in frame.singular] or ["(none)"],
        "domain": [sp.sstr(d) + " > 0" for d in frame.domain],
        "invariance": frame.invariance,
    }
    return {
        "version": __version__, "spec_path": spec_path, "doc": doc,
        "names": {
            "STATE_NAMES": s.state_names, "CONTROL_NAMES": s.control_names, "PARAM_NAMES": s.param_names,
            "PARAM_KINDS": frame.param_kinds, "REDUCED_NAMES": frame.reduced_names,
        },
        "functions": per_backend,
    }


def _environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("cartan", TEMPLATES), undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True, trim_blocks=True, lstrip_blocks=True, autoescape=False,
    )


def render(frame: Frame, spec_path: str, backends=BACKENDS) -> dict[str, str]:
    """Return {file name: source} for the requested backends."""
    ctx = module_context(frame, spec_path, backends)
    env = _environment()
    out = {}
    for backend in backends:
        template = env.get_template(f"module_{backend}.py.j2")
        text = template.render({**ctx, "backend": backend, "functions": ctx["functions"][backend]})
        out[f"{frame.system.stem}_{backend}.py"] = text
    return out
