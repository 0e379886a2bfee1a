"""Layer 4: print a derived :class:`~cartan.solver.Frame` as numpy and torch modules.

sympy's printers are subclassed (never string-patched) and every function body goes through
common-subexpression elimination; the jinja2 templates in ``templates/`` only lay out the
strings prepared here. Output is deterministic: no timestamps, no absolute paths.

Codegen owns the generated module's namespace and text:

- Every identifier comes from a :class:`Namespace`. The module-level names (imports, the
  contract's names, the helpers the templates define, the functions and kernels) are fixed;
  inside a kernel, its arguments and outputs are claimed first, then the spec's symbols, then
  the delta components and the temporaries. A name that is taken (a module-level name, a
  builtin, a kernel argument, another local) gets ``_`` appended until it is free, so a state
  named ``out0``, ``state``, ``numpy`` or ``delta_y`` can never shadow or alias anything.
  sympy symbols are printed through that table only (Dummies included).
- Free text from the spec (name, description, reference, group name, the spec's path) reaches
  the module only through :func:`escape`: backslashes and double quotes that could end a
  literal are escaped and every non-printable character is written as a ``\\x``/``\\u``/``\\U``
  escape, so no text can close the docstring, a string constant or a comment line. In the
  docstring (:func:`prose`) runs of whitespace are also made one space and lines re-wrapped.
"""

from __future__ import annotations

import builtins
import keyword
import shlex
import textwrap
from dataclasses import dataclass

import jinja2
import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.precedence import PRECEDENCE

from . import __version__
from .contract import FUNCTIONS, IDENTITY, NAMES
from .files import module_stem
from .solver import Frame, delta_symbol, gamma_parts, matrix_text, singular_text
from .spec import law_symbols, quaternion_groups

TEMPLATES = "templates"  # package data of cartan (cartan/templates links to the top-level folder)
BACKENDS = ("numpy", "torch")
WIDTH = 92  # docstring text is wrapped to this many characters

# Names every generated module defines at module level (imports and the templates' helpers),
# besides the contract's names, the public functions and their kernels ``_<name>``.
IMPORTS = {"numpy": ("annotations", "math", "numbers", "Sequence", "numpy", "ArrayLike"),
           "torch": ("annotations", "math", "numbers", "Sequence", "torch")}
HELPERS = ("_BLOCK_ROWS", "_batch_shape", "_blocked", "_broadcast", "_checked", "_split", "_undefined", "_scales")
# Functions whose value depends on gamma(x): NaN at the singular set.
FRAME_FUNCTIONS = ("gamma", "gamma_inv", "rho", "canonicalize", "reconstruct", "reduce_delta")


def module_names(backend: str) -> tuple[str, ...]:
    """Every module-level name of a generated ``backend`` module."""
    kernels = tuple(f"_{f}" for f in FUNCTIONS if f != "sample_group")
    return IMPORTS[backend] + NAMES + IDENTITY + HELPERS + FUNCTIONS + kernels


class Namespace:
    """The identifiers of one scope of a generated module.

    Each name is handed out once. A wish that is already taken, or a Python keyword, gets
    ``_`` appended until it is free (sympy's ``reserved_word_suffix``, made collision-proof).
    """

    def __init__(self, reserved=()):
        self.taken = set(reserved)

    def claim(self, wish: str) -> str:
        name = wish
        while name in self.taken or keyword.iskeyword(name):
            name += "_"
        self.taken.add(name)
        return name

    def claim_all(self, symbols) -> dict:
        """Names for ``symbols``: those whose own name is free keep it (first pass), so a
        mangled name never takes the plain name of a later symbol; the rest are mangled."""
        names = {}
        for s in symbols:
            if s.name not in self.taken and not keyword.iskeyword(s.name) and s not in names:
                names[s] = self.claim(s.name)
        for s in symbols:
            if s not in names:
                names[s] = self.claim(s.name)
        return names


# --------------------------------------------------------------------------- free text

def escape(text: str, all_quotes: bool = False) -> str:
    """``text`` as the inside of a double-quoted (or triple-quoted) Python literal, also safe
    on a comment line: backslashes are doubled; a double quote is escaped when it is followed by
    another or ends the text (always, with ``all_quotes``); non-printable characters (newlines,
    NUL, bidi controls, ...) become ``\\x``, ``\\u`` or ``\\U`` escapes."""
    out = []
    for i, ch in enumerate(text):
        if ch == "\\":
            out.append("\\\\")
        elif ch == '"':
            out.append('\\"' if all_quotes or text[i + 1:i + 2] in ('"', "") else ch)
        elif ch.isprintable():
            out.append(ch)
        else:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")
    return "".join(out)


def literal(text: str) -> str:
    """A double-quoted Python string literal holding exactly ``text``."""
    return f'"{escape(text, all_quotes=True)}"'


def prose(text) -> str:
    """Docstring text: ``text`` with every run of whitespace made one space, escaped."""
    return escape(" ".join(str(text).split()))


def _wrapped(text: str, width: int = WIDTH) -> list[str]:
    """``prose(text)`` wrapped at spaces and hyphens (an escape sequence is never split)."""
    return textwrap.wrap(prose(text), width, break_long_words=False) or [""]


def _reference(text: str) -> list[str]:
    """The docstring's "Reference: ..." lines (none for an empty reference)."""
    lines = textwrap.wrap(prose(text), WIDTH - 4, break_long_words=False)
    return [f"Reference: {lines[0]}"] + lines[1:] if lines else []


def _tuple_literal(values) -> str:
    return "(" + ", ".join(literal(v) for v in values) + ("," if len(values) == 1 else "") + ")"


# --------------------------------------------------------------------------- printers

class _CodePrinterMixin:
    """Symbols printed through a :class:`Namespace` table; readable powers (x**2, 1/x, sqrt(x),
    1/sqrt(x)) instead of pow() calls or float exponents."""

    names: dict = {}

    def _print_Symbol(self, expr):
        return self.names[expr]  # a KeyError here is a codegen bug: every symbol is claimed

    _print_Dummy = _print_Symbol

    def _print_Pow(self, expr, **kwargs):
        base, exp = expr.base, expr.exp
        if exp == sp.Rational(1, 2):
            return f"{self._sqrt}({self._print(base)})"
        if exp == -sp.Rational(1, 2):
            return f"1/{self._sqrt}({self._print(base)})"
        if exp.is_Integer and exp < 0:
            inner = sp.Pow(base, -exp, evaluate=False) if exp != -1 else base
            return f"1/{self.parenthesize(inner, PRECEDENCE['Pow'])}"
        if exp.is_Integer:
            return f"{self.parenthesize(base, PRECEDENCE['Pow'])}**{int(exp)}"
        return super()._print_Pow(expr, **kwargs)  # the torch printer takes no ``rational``


    def _print_Min(self, expr):  # elementwise, nested pairwise: no functools.reduce
        return self._pairwise(self._minimum, expr.args)

    def _print_Max(self, expr):
        return self._pairwise(self._maximum, expr.args)

    def _pairwise(self, fn, args):
        out = self._print(args[0])
        for a in args[1:]:
            out = f"{fn}({out}, {self._print(a)})"
        return out


class NumpyCodePrinter(_CodePrinterMixin, NumPyPrinter):
    _sqrt, _minimum, _maximum = "numpy.sqrt", "numpy.minimum", "numpy.maximum"


def _torch_printer_class():
    # sympy.printing.pytorch imports torch (over a second): only when the torch backend is asked for.
    from sympy.printing.pytorch import TorchPrinter

    class TorchCodePrinter(_CodePrinterMixin, TorchPrinter):
        _sqrt, _minimum, _maximum = "torch.sqrt", "torch.minimum", "torch.maximum"

    return TorchCodePrinter


PRINTERS = {"numpy": lambda: NumpyCodePrinter, "torch": _torch_printer_class}


def _printer(backend, names):
    printer = PRINTERS[backend]()({"fully_qualified_modules": True, "allow_unknown_functions": False})
    printer.names = names
    return printer


# --------------------------------------------------------------------------- functions

@dataclass
class Function:
    """One generated function, as strings for the template.

    A public function checks its inputs, allocates its outputs and calls a kernel ``_<name>``
    that fills them (``out[..., columns] = ...``); the ``_blocked`` helper runs the kernel over
    blocks of rows for large batches, so each block's columns stay in cache.
    """

    name: str
    args: str  # the signature's arguments, with type hints
    returns: str  # the return type hint
    summary: str
    shapes: str
    body: list  # the public function's statements (the last one returns)
    kernel_args: str  # arguments of the kernel (inputs, then outputs); "" when there is no kernel
    unpack: list  # printed statements binding column views of the inputs to local names
    lines: list  # (local name, printed expression): common subexpressions
    assigns: list  # (target, printed expression): one statement per run of output columns
    undefined: str  # the kernel's last statement setting the singular set's rows to NaN, or ""
    guard: str  # numpy: a cheap necessary condition for any row to be singular, tested first, or ""


HINTS = {"numpy": ("ArrayLike", "numpy.ndarray"), "torch": ("torch.Tensor", "torch.Tensor")}
ANY = {"numpy": "any(-1, keepdims=True)", "torch": "any(-1, keepdim=True)"}
# Backends printed one statement per output column. numpy iterates an operation over a (rows, k)
# view of k strided columns with the k axis innermost (its smallest stride), so a run's statement
# loops k elements at a time: measured (benchmarks/results/before_after_runs_everywhere.md) 1.4-2.3x slower than
# one statement per column at 256-4,096 rows, for at most 2x at one row. torch keeps the runs.
COLUMN_BACKENDS = ("numpy",)


# --------------------------------------------------------------------------- runs of columns
#
# A kernel computes whole runs of output columns per statement instead of one column each: the
# per-call cost of numpy and torch is per operation, not per element, so at small batches a
# statement over k columns costs about what one over a single column does. A run is an
# arithmetic progression of output columns j, j + d, ... whose expressions are one pattern (the
# same expression tree up to its symbols) with every symbol reading one argument at columns in
# arithmetic progression too (step 0: the same column for the whole run, broadcast). Each
# symbol of a run is then one strided view ``arg[..., start:stop:step]`` of width k (or 1), and
# the run's statement is its pattern printed over those views: the rotations of the two cars of
# parking, the three rotated pairs of a delta, the translated components of a goal, ...

def _pattern(expr):
    """``expr`` with its symbols replaced by placeholders _p0, _p1, ... in the order a preorder
    traversal meets them, and those symbols: equal patterns mean equal expression trees.

    The pattern is what makes two output columns alike (:func:`_alike`): it is the column's
    whole computation, post-processing included. An angle's wrap to (-pi, pi] is the
    ``atan2(sin(.), cos(.))`` around its expression, a quaternion's or unit vector's
    normalisation is part of its expression, and the only step outside the expressions, NaN on
    the singular set, applies to every column of a function alike. So a wrapped angle delta
    (``atan2(sin(_p0), cos(_p0))``) and a rate's delta (``_p0``) are never one run."""
    order = []
    for node in sp.preorder_traversal(expr):
        if isinstance(node, sp.Symbol) and node not in order:
            order.append(node)
    return expr.xreplace({s: sp.Symbol(f"_p{k}") for k, s in enumerate(order)}), tuple(order)


def _alike(patterns, j, k) -> bool:
    """Entries (output columns) j and k compute the same expression tree up to their symbols,
    so one strided statement can compute both. Every grouping decision goes through here, with
    entry indices (never run indices)."""
    return patterns[j] == patterns[k]


def _steps(first, other, times=1):
    """Per placeholder, the column step from entry ``first`` to ``other`` (``times`` entries
    apart), or None when a placeholder reads another argument or the step is not a non-negative
    whole number."""
    steps = []
    for (arg, col), (arg2, col2) in zip(first, other):
        diff = col2 - col
        if arg2 != arg or diff < 0 or diff % times:
            return None
        steps.append(diff // times)
    return tuple(steps)


def _runs(patterns, sources):
    """Split entries 0..N-1 into runs (start, step, count, placeholder steps), greedily: from
    the first entry not yet taken, the longest arithmetic progression of untaken entries with its
    pattern whose placeholders' columns progress with it. ``sources[j]``: (argument, column) per
    placeholder of entry j."""
    n = len(patterns)
    free = [True] * n
    same = {}
    for j, p in enumerate(patterns):
        same.setdefault(p, []).append(j)
    runs = []
    for j in range(n):
        if not free[j]:
            continue
        best, best_steps = [j], (0,) * len(sources[j])
        for k in same[patterns[j]]:
            steps = _steps(sources[j], sources[k]) if k > j and free[k] else None
            if steps is None:
                continue
            members = [j, k]
            while True:
                nxt = members[-1] + k - j
                if (nxt >= n or not free[nxt] or not _alike(patterns, j, nxt)
                        or _steps(sources[j], sources[nxt], len(members)) != steps):
                    break
                members.append(nxt)
            if len(members) > len(best):
                best, best_steps = members, steps
        for m in best:
            free[m] = False
        runs.append((j, best[1] - j if len(best) > 1 else 1, len(best), best_steps))
    return runs


def _columns(start, step, count) -> str:
    """The slice of ``count`` columns start, start + step, ... (width 1 for step 0)."""
    if count == 1 or step == 0:
        return f"{start}:{start + 1}"
    stop = start + step * (count - 1) + 1
    return f"{start}:{stop}" if step == 1 else f"{start}:{stop}:{step}"


def _merged(runs, patterns, sources):
    """Runs of runs: consecutive runs of one pattern, length and steps whose output columns
    continue one progression and whose placeholders' starts progress too, each placeholder
    either repeating its run (outer step 0), repeating its column (inner step 0) or continuing
    its progression (outer step = length x inner step), so that it is one (..., n, k) view.
    Returns [(runs merged, outer steps per placeholder)]."""
    by_start = {run[0]: i for i, run in enumerate(runs)}
    taken = [False] * len(runs)
    out = []

    def continues(i, k) -> bool:  # run k (by run index) has run i's shape and its entries' pattern
        return (k is not None and not taken[k] and runs[k][1:] == runs[i][1:]
                and _alike(patterns, runs[i][0], runs[k][0]))

    for i, (start, step, count, steps) in enumerate(runs):
        if taken[i]:
            continue
        best, best_outer = [i], None
        nxt = start + step * count
        k = by_start.get(nxt) if count > 1 else None
        if continues(i, k):
            outer = _steps(sources[start], sources[nxt])
            if outer is not None and all(o == 0 or s == 0 or o == count * s for s, o in zip(steps, outer)):
                best, best_outer = [i, k], outer
                while True:
                    nxt = start + step * count * len(best)
                    k = by_start.get(nxt)
                    if not continues(i, k) or _steps(sources[start], sources[nxt], len(best)) != outer:
                        break
                    best.append(k)
        for m in best:
            taken[m] = True
        out.append((best, best_outer))
    return out


class _Views:
    """The column views a kernel reads: one symbol per view, keyed (argument, start, inner step,
    inner count, outer step, outer count, dimensions)."""

    def __init__(self, inputs, columns=False):
        self.inputs = inputs  # [(argument, symbols, names constant)]
        self.columns = columns  # one statement per column (no runs)
        self.where = {s: (a, i) for a, (_, syms, _) in enumerate(inputs) for i, s in enumerate(syms)}
        self.symbols = {}  # key -> sympy symbol standing for the view

    def view(self, arg, start, step, count, outer=0, n=1, dims=1):
        step, count = (step, count) if step and count > 1 else (0, 1)
        outer, n = (outer, n) if outer and n > 1 else (0, 1)
        key = (arg, start, step, count, outer, n, dims)
        if key not in self.symbols:
            syms = self.inputs[arg][1]
            last = start + step * (count - 1) + outer * (n - 1)
            name = syms[start].name if last == start else f"{syms[start].name}__{syms[last].name}"
            while any(s.name == name for s in self.symbols.values()):
                name += "_"
            self.symbols[key] = sp.Symbol(name)
        return self.symbols[key]

    def vectorized(self, exprs, merge=True):
        """[(start, step, count, n, expression over views)]: the runs of ``exprs`` (n > 1: n
        runs of count columns merged, the expression then (..., n, count))."""
        patterns, sources = [], []
        for e in exprs:
            p, syms = _pattern(e)
            patterns.append(p)
            sources.append(tuple(self.where[s] for s in syms))
        runs = ([(j, 1, 1, (0,) * len(sources[j])) for j in range(len(exprs))] if self.columns
                else _runs(patterns, sources))
        groups = _merged(runs, patterns, sources) if merge else [([i], None) for i in range(len(runs))]
        out = []
        for members, outer in groups:
            start, step, count, steps = runs[members[0]]
            n = len(members)
            views = {sp.Symbol(f"_p{k}"): self.view(arg, col, s, count, outer[k] if outer else 0, n, 2 if n > 1 else 1)
                     for k, ((arg, col), s) in enumerate(zip(sources[start], steps))}
            out.append((start, step, count, n, patterns[start].xreplace(views)))
        return out

    def mask(self, tuples):
        """The runs of the singular set's ``tuples`` (start, step, count, axis, tuple over views):
        a run reads the kernel's (..., count, 1) views where those exist (axis -2), else
        (..., count) views (axis -1)."""
        out = []
        for start, step, count, _, conds in self.vectorized(tuples, merge=False):
            column = {sym: (key[0], key[1], 0, 1, key[2], key[3], 2) for key, sym in self.symbols.items()
                      if key[3] > 1 and key[6] == 1 and sym in conds.free_symbols}
            if column and all(k in self.symbols for k in column.values()):
                out.append((start, step, count, -2, conds.xreplace({s: self.symbols[k] for s, k in column.items()})))
            else:
                out.append((start, step, count, -1, conds))
        return out

    def code(self, key, arg):
        """The printed view of ``key`` on argument ``arg``."""
        _, start, step, count, outer, n, dims = key
        if dims == 1:
            return f"{arg}[..., {_columns(start, step, count)}]"
        if n == 1:
            return f"{arg}[..., None, {_columns(start, step, count)}]"
        if count == 1:
            return f"{arg}[..., {_columns(start, outer, n)}, None]"
        return f"_split({arg}[..., {_columns(start, step, count * n)}], {n})"


def _singular_mask(printer, backend, runs) -> str:
    """A boolean (..., 1) expression true on the singular set: all of one tuple's expressions
    are 0; ``runs`` are the vectorized runs of the singular tuples, (start, step, count, axis,
    tuple): ``axis`` -2 when the tuple reads (..., count, 1) views."""
    parts = []
    for _, _, count, axis, conds in runs:
        text = " & ".join(f"({printer.doprint(e)} == 0)" for e in conds)
        if count > 1:
            text = f"({text}).{ANY[backend]}" if axis == -1 else f"({text}).any(-2)"
        elif len(conds) > 1 and len(runs) > 1:
            text = f"({text})"
        parts.append(text)
    return " | ".join(parts)


def _function(backend, name, inputs, outputs, summary, shapes, singular=()):
    """Print one function.

    ``inputs`` is [(argument, symbols, names constant)], ``outputs`` is [(kind, exprs)] with
    kind "out" (computed by the kernel) or "passthrough" (exprs is then an argument's name);
    ``singular`` (tuples of expressions vanishing together) makes the computed outputs NaN there.
    """
    arg_type, out_type = HINTS[backend]
    arg_names = [arg for arg, _, _ in inputs]
    computed = [exprs for kind, exprs in outputs if kind != "passthrough"]
    kernel = Namespace(set(module_names(backend)) | set(dir(builtins)))
    for arg in arg_names:
        kernel.claim(arg)
    out_names = [kernel.claim("out")] if len(computed) == 1 else [kernel.claim(f"out{k}") for k in range(len(computed))]
    views = _Views(inputs, columns=backend in COLUMN_BACKENDS)
    runs = [(out, r) for out, exprs in zip(out_names, computed) for r in views.vectorized(exprs)]
    mask_runs = views.mask([sp.Tuple(*c) for c in singular]) if singular and computed else []
    flat = [r[4] for _, r in runs]
    temps = sp.numbered_symbols("_t")  # cse skips any symbol that occurs in the expressions
    replacements, reduced = sp.cse(flat, symbols=temps, order="canonical") if flat else ([], [])
    used = set().union(*(e.free_symbols for e in [r for _, r in replacements] + list(reduced)),
                       *(r[4].free_symbols for r in mask_runs))
    ordered = sorted(views.symbols.items(), key=lambda item: item[0])
    # views of one column get their symbol's own name (mangled only around taken names), first
    single = [sym for key, sym in ordered if sym in used and key[3] == key[5] == 1 and key[6] == 1]
    names = kernel.claim_all(single)
    names.update({sym: kernel.claim(sym.name) for key, sym in ordered if sym in used and sym not in names})
    names.update({t: kernel.claim(t.name) for t, _ in replacements})
    printer = _printer(backend, names)  # a fresh printer per function: printers keep state between calls
    mask = _singular_mask(printer, backend, mask_runs) if mask_runs else ""
    assigns = [(f"{out}[..., {_columns(start, step, count)}]" if n == 1
                else f"_split({out}[..., {_columns(start, step, count * n)}], {n})[...]", printer.doprint(e))
               for (out, (start, step, count, n, _)), e in zip(runs, reduced)]
    unpack = [f"{names[sym]} = {views.code(key, arg_names[key[0]])}" for key, sym in ordered if sym in used]
    # The public function: check the inputs, then return kernel outputs and passed-through inputs.
    body = [f"{arg} = _checked({arg}, {const}, {literal(name)}, {literal(arg)})" for arg, _, const in inputs]
    widths = ", ".join(str(len(ex)) for ex in computed) + ("," if len(computed) == 1 else "")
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
        body.append(f"return {parts[0]}")
    else:
        body += ([f"outs = {call}"] if computed else []) + [f"return {', '.join(parts)}"]
    returns = out_type if len(outputs) == 1 else f"tuple[{', '.join([out_type] * len(outputs))}]"
    return Function(
        name=name, args=", ".join(f"{a}: {arg_type}" for a in arg_names), returns=returns,
        summary=summary, shapes=shapes, body=body,
        kernel_args=", ".join(arg_names + out_names) if computed else "",
        unpack=unpack,
        lines=[(names[t], printer.doprint(e)) for t, e in replacements],
        assigns=assigns,
        undefined=f"_undefined({mask}, {', '.join(out_names)})" if mask else "",
        guard=" or ".join(f"({printer.doprint(r[4][0])} == 0).any()" for r in mask_runs) if mask and backend == "numpy" else "",
    )


SAMPLERS = {
    "numpy": {"angle": "out[:, {k}] = rng.uniform(-numpy.pi, numpy.pi, n)",
              "real": "out[:, {k}] = rng.normal(0.0, scales[{k}], n)",
              "positive": "out[:, {k}] = numpy.exp(rng.uniform(-1.0, 1.0, n))"},
    "torch": {"angle": "out[:, {k}].uniform_(-torch.pi, torch.pi, generator=generator)",
              "real": "out[:, {k}].normal_(0.0, scales[{k}], generator=generator)",
              "positive": "out[:, {k}].uniform_(-1.0, 1.0, generator=generator).exp_()"},
}
# A quaternion fills four columns k..k+3 (w, x, y, z): a normalized Gaussian 4-vector is uniform
# on the unit sphere, so on SO(3); the sign is then chosen so that w >= 0 (q, -q: one rotation).
QUATERNION_SAMPLERS = {
    "numpy": ("out[:, {k}:{e}] = rng.normal(0.0, 1.0, (n, 4))",
              "out[:, {k}:{e}] /= numpy.linalg.norm(out[:, {k}:{e}], axis=1, keepdims=True)",
              "out[:, {k}:{e}] = numpy.where(out[:, {k}:{w}] < 0, -out[:, {k}:{e}], out[:, {k}:{e}])"),
    "torch": ("out[:, {k}:{e}].normal_(0.0, 1.0, generator=generator)",
              "out[:, {k}:{e}] /= out[:, {k}:{e}].norm(dim=1, keepdim=True)",
              "out[:, {k}:{e}] = torch.where(out[:, {k}:{w}] < 0, -out[:, {k}:{e}], out[:, {k}:{e}])"),
}
DISTRIBUTIONS = {"angle": "U(-pi, pi)", "real": "N(0, scale^2)", "positive": "exp(U(-1, 1))",
                 "quaternion": "uniform on SO(3) with w >= 0"}


def _sampler(backend, params) -> list[str]:
    """The lines of ``sample_group`` that fill column k with parameter k's distribution (four
    columns at once for a quaternion)."""
    starts = {q[0]: q for q in quaternion_groups(params)}
    lines = []
    for k, p in enumerate(params):
        if k in starts:
            names = ", ".join(params[i].name for i in starts[k])
            first, *rest = [t.format(k=k, e=k + 4, w=k + 1) for t in QUATERNION_SAMPLERS[backend]]
            lines += [first + f"  # {names}: {p.kind}, {DISTRIBUTIONS[p.kind]}"] + rest
        elif p.kind != "quaternion":
            lines.append(SAMPLERS[backend][p.kind].format(k=k) + f"  # {p.name}: {p.kind}, {DISTRIBUTIONS[p.kind]}")
    return lines


def _described_params(params) -> list[tuple[str, str]]:
    """(names, kind) per parameter, a quaternion's four components as one entry "q_w, ..., q_z"."""
    starts = {q[0]: q for q in quaternion_groups(params)}
    return [(", ".join(params[i].name for i in starts[k]) if k in starts else p.name, p.kind)
            for k, p in enumerate(params) if k in starts or p.kind != "quaternion"]


def _parts_text(parts) -> str:
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def _tuple_text(exprs):
    return "(" + ", ".join(sp.sstr(e) for e in exprs) + ("," if len(exprs) == 1 else "") + ")"


def module_context(frame: Frame, backends=BACKENDS) -> dict:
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
    state, control, group = ("state", x, "STATE_NAMES"), ("control", u, "CONTROL_NAMES"), ("group", params, "PARAM_NAMES")
    act = f"group (..., {r}), state (..., {n}) -> state (..., {n}); batch shapes broadcast"
    spec = {
        "gamma": ([state], [("out", frame.gamma)],
                  "Moving frame: the group element that moves ``state`` onto the cross-section.",
                  f"state (..., {n}) -> group (..., {r})"),
        "gamma_inv": ([state], [("out", frame.gamma_inv)],
                      "Group inverse of the moving frame: moves the canonical point back to ``state``.",
                      f"state (..., {n}) -> group (..., {r})"),
        "rho": ([state], [("out", frame.rho)],
                "Invariant reduced coordinates rho(x) = phi^b_{gamma(x)}(x).",
                f"state (..., {n}) -> reduced (..., {k})"),
        "phi": ([group, state], [("out", phi)], "The group action on states, phi_g(x).", act),
        "phi_inv": ([group, state], [("out", phi_inv)], "The action of the inverse element, phi_{g^-1}(x).", act),
        "psi": ([group, control],
                [("passthrough", "control")] if all(a == b for a, b in zip(psi, u)) else [("out", psi)],
                "The group action on controls, psi_g(u).",
                f"group (..., {r}), control (..., {m}) -> control (..., {m})"),
        "compose": ([("group1", g1, "PARAM_NAMES"), ("group2", g2, "PARAM_NAMES")], [("out", frame.law)],
                    "The group law g1 * g2, with phi_{g1 g2} = phi_{g1} o phi_{g2}.",
                    f"group1 (..., {r}), group2 (..., {r}) -> group (..., {r})"),
        "inverse": ([group], [("out", frame.inverse)], "The group inverse g^-1.", f"group (..., {r}) -> group (..., {r})"),
        "canonicalize": ([state, control],
                         [("out", frame.rho),
                          ("passthrough", "control") if identity_control else ("out", frame.canonical_control)],
                         "The network's input: (rho(x), psi_{gamma(x)}(u)).",
                         f"state (..., {n}), control (..., {m}) -> (reduced (..., {k}), control (..., {m}))"),
        "reconstruct": ([state, ("delta_bar", deltas, "STATE_NAMES")], [("out", frame.reconstruct)],
                        "The paper's Delta F: phi_{gamma(x)}^-1(delta_bar + phi_{gamma(x)}(x)) - x.",
                        f"state (..., {n}), delta_bar (..., {n}) -> delta (..., {n})"),
        "reduce_delta": ([state, ("delta", deltas, "STATE_NAMES")], [("out", frame.reduce_delta)],
                         "Inverse of ``reconstruct``: phi_{gamma(x)}(x + delta) - phi_{gamma(x)}(x).",
                         f"state (..., {n}), delta (..., {n}) -> delta_bar (..., {n})"),
    }
    per_backend = {
        backend: [_function(backend, name, inputs, outputs, summary, shapes,
                            frame.singular if name in FRAME_FUNCTIONS else ())
                  for name, (inputs, outputs, summary, shapes) in spec.items()]
        for backend in backends
    }
    kinds = {"real": "real", "angle": "angle, radians", "positive": "positive", "quaternion": "unit quaternion"}
    doc = {
        "title": _wrapped(f"{s.name}: {s.description}"),
        "reference": _reference(s.reference),
        "shapes": [
            ("state", n, prose(", ".join(s.state_names))),
            ("control", m, prose(", ".join(s.control_names) or "(none)")),
            ("group", r, prose(", ".join(f"{names} ({kinds[kind]})" for names, kind in _described_params(s.params)))),
            ("reduced", k, prose(", ".join(frame.reduced_names) or "(none)")),
        ],
        "group_name": prose(s.group_name or "(unnamed)"),
        "cross_section": prose(", ".join(f"{v.name} = {sp.sstr(c)}" for v, c in s.normalize.items())),
        "where": [prose(sp.sstr(w) + " > 0") for w in s.where],
        "formulas": [("gamma(x)", prose(_parts_text(gamma_parts(frame, fmt=matrix_text)))),
                     ("gamma(x)^-1", prose(_parts_text(gamma_parts(frame, inverse=True, fmt=matrix_text)))),
                     ("rho(x)", prose(_tuple_text(frame.rho))),
                     ("g1 * g2", f"{prose(_tuple_text(frame.law))}  [{prose(frame.law_source)}]")],
        "singular": [prose(singular_text(c)) for c in frame.singular],
        "domain": [prose(sp.sstr(d) + " > 0") for d in frame.domain],
        "invariance": prose(frame.invariance),
        "sampler": _wrapped(f"sample_group(n, ...) draws (n, {r}) elements column by column: "
                            + "; ".join(f"{names} ({kind}) {DISTRIBUTIONS[kind]}"
                                        for names, kind in _described_params(s.params)) + "."),
    }
    return {
        "version": escape(__version__), "source": escape(s.source), "command": escape(shlex.quote(s.source)),
        "doc": doc,
        "constants": [(key, _tuple_literal(values)) for key, values in (
            ("STATE_NAMES", s.state_names), ("CONTROL_NAMES", s.control_names), ("PARAM_NAMES", s.param_names),
            ("PARAM_KINDS", frame.param_kinds), ("REDUCED_NAMES", frame.reduced_names))],
        "identity": [("SPEC", literal(s.source)), ("SPEC_SHA256", literal(s.digest))],
        "r": r,
        "functions": per_backend,
        "samplers": {backend: _sampler(backend, s.params) for backend in backends},
    }


def _environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.PackageLoader("cartan", TEMPLATES), undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True, trim_blocks=True, lstrip_blocks=True, autoescape=False,
    )


def render(frame: Frame, backends=BACKENDS) -> dict[str, str]:
    """Return {file name: source} for the requested backends."""
    ctx = module_context(frame, backends)
    env = _environment()
    out = {}
    for backend in backends:
        template = env.get_template(f"module_{backend}.py.j2")
        text = template.render({**ctx, "backend": literal(backend), "functions": ctx["functions"][backend],
                                "sampler": ctx["samplers"][backend]})
        out[f"{module_stem(frame.system.stem)}_{backend}.py"] = text
    return out
