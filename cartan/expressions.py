"""A whitelisting expression parser: spec text -> sympy expression, never ``eval``.

sympy's own ``parse_expr`` ends in Python's ``eval``; a spec is data, so cartan parses it with
Python's ``ast`` module and builds the sympy expression node by node from a short whitelist of
operators, functions and names. Anything else is refused with a message saying what is allowed.

Bounded: an expression has at most MAX_LENGTH characters and MAX_DEPTH levels of nesting; sums
and products of any length are built without recursion; exponents are numbers of at most
MAX_EXPONENT in numerator and denominator, so ``10**10**10`` is refused before anything is
computed.

Numbers are exact. A decimal literal is read from its text as a rational (``0.1`` is 1/10,
``1.00000000000000000001`` keeps all its digits), never through a binary float; so is a YAML
number (:func:`exact_decimal`, the spec loader keeps a float's text). Every number, literal or
folded, at every node of the expression (function values included: ``exp(1000)``,
``cosh(1000)``) is within the number limits: a rational has at most MAX_DIGITS digits in
numerator and denominator (``1e-400`` is 1/10**400: refused, not 0), any other constant is 0
or of size between 10**-MAX_DIGITS and 10**MAX_DIGITS, and must evaluate to 15 significant
digits (a constant whose terms cancel beyond that, such as ``cosh(1)**2 - sinh(1)**2 - 1``, is
refused: write it simplified).
"""

from __future__ import annotations

import ast
import math
import re
from fractions import Fraction

import sympy as sp

from .errors import CartanError

MAX_LENGTH = 10_000
MAX_DEPTH = 100
MAX_DIGITS = 100
MAX_EXPONENT = 64
_MAX_BITS = math.ceil(MAX_DIGITS * math.log2(10))
_LONG_NUMBER = re.compile(r"\d{%d,}" % (MAX_DIGITS + 1))

FUNCTIONS = {
    "sin": sp.sin,
    "cos": sp.cos,
    "tan": sp.tan,
    "exp": sp.exp,
    "cosh": sp.cosh,
    "sinh": sp.sinh,
    "log": sp.log,
    "sqrt": sp.sqrt,
    "atan2": sp.atan2,
    "Abs": sp.Abs,
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}
_ARITY = {name: (2 if name == "atan2" else 1) for name in FUNCTIONS}


class ExpressionError(CartanError, ValueError):
    """The text is not an expression cartan accepts; the message says why."""


_DECIMAL = re.compile(r"([-+]?)(\d*)(?:\.(\d*))?(?:[eE]([-+]?\d+))?")
_LIMIT_TEXT = (f"expected numbers of at most {MAX_DIGITS} digits in numerator and denominator (decimals are read "
               f"exactly, as fractions, never rounded to a binary float)")


def exact_decimal(text: str) -> sp.Rational:
    """The decimal number ``text`` (``12``, ``-0.5``, ``1.25e-3``, ``.5``, ``1_000.5``) as an exact
    rational, or ExpressionError when it is not one or exceeds MAX_DIGITS digits; the size is
    bounded from the text before anything is computed (``1e-99999999`` costs nothing)."""
    m = _DECIMAL.fullmatch(text.replace("_", ""))
    if not m or not (m.group(2) or m.group(3)):
        raise ExpressionError(f"{_short(text)} is not a decimal number")
    sign, whole, frac, exp = m.group(1), m.group(2), m.group(3) or "", m.group(4)
    digits = (whole + frac).lstrip("0")
    if not digits:
        return sp.Integer(0)
    stripped = digits.rstrip("0")
    shown = lambda scale: _short(text) + (f" is {stripped[:20]}{'...' if len(stripped) > 20 else ''}*10**{scale}, "
                                          if scale else " has ")
    if exp and len(exp.lstrip("+-")) > 12:
        raise ExpressionError(f"{_short(text)} has an exponent of more than 12 digits; {_LIMIT_TEXT}")
    scale = int(exp or 0) - len(frac) + len(digits) - len(stripped)
    # stripped * 10**scale: its numerator has len(stripped) + max(scale, 0) digits, and its
    # denominator, 10**-scale reduced by the 2s and 5s of ``stripped``, at least -scale - 4 * len(stripped).
    if len(stripped) + max(scale, 0) > MAX_DIGITS + 1 or -scale - 4 * len(stripped) > MAX_DIGITS + 1:
        raise ExpressionError(f"{shown(scale)}more than {MAX_DIGITS} digits as a fraction; {_LIMIT_TEXT}")
    value = Fraction(int(stripped)) * Fraction(10) ** scale
    out = sp.Rational(-value.numerator if sign == "-" else value.numerator, value.denominator)
    if _too_big(out):
        raise ExpressionError(f"{shown(scale)}more than {MAX_DIGITS} digits as a fraction; {_LIMIT_TEXT}")
    return out


def _number(value, text: str | None = None) -> sp.Expr:
    """A literal number as an exact sympy number. ``text``: its source text (a float is read from
    it, never from its binary value); a float with a ``text`` attribute (the spec loader's YAML
    floats) carries its own."""
    if isinstance(value, bool):
        raise ExpressionError(f"{value!r} is not a number")
    if isinstance(value, int):
        return _bounded(sp.Integer(value))
    if isinstance(value, float):
        text = getattr(value, "text", None) or text
        if not math.isfinite(value) and (text is None or not _DECIMAL.fullmatch(text.replace("_", ""))):
            raise ExpressionError(f"{_short(text or repr(value))} is not a finite number")
        if text is None:  # a float from Python code (not from a spec's text): its shortest repr
            text = repr(value)
        return exact_decimal(text)
    raise ExpressionError(f"{value!r} is not a number")


def _too_big(value: sp.Rational) -> bool:
    return max(abs(value.p).bit_length(), value.q.bit_length()) > _MAX_BITS


def _bounded(value: sp.Rational) -> sp.Rational:
    if _too_big(value):
        raise ExpressionError(f"a number with more than {MAX_DIGITS} digits; {_LIMIT_TEXT}")
    return value


_LARGEST = sp.Integer(10) ** MAX_DIGITS


def constant_problem(value: sp.Expr) -> str | None:
    """Why the constant ``value`` (``value.is_number``) breaks the number limits, or None: a
    rational of more than MAX_DIGITS digits; any other constant not 0 and of size outside
    [10**-MAX_DIGITS, 10**MAX_DIGITS], or not evaluable to 15 significant digits."""
    if value.is_Rational:
        return f"a number with more than {MAX_DIGITS} digits" if _too_big(value) else None
    if value.is_zero:
        return None
    try:
        size = abs(value.evalf(15, strict=True, maxn=4 * MAX_DIGITS))
    except (sp.core.evalf.PrecisionExhausted, ValueError, TypeError, ArithmeticError):
        return (f"{_short(sp.sstr(value))}, a constant that cannot be evaluated to 15 significant digits (its "
                f"terms cancel, or it is too large to evaluate); write it simplified")
    if not size.is_Float and not size.is_Number:
        return None  # not a real number: the caller's reality check says so
    if size > _LARGEST or size < 1 / _LARGEST:
        return (f"{_short(sp.sstr(value))}, of size {sp.sstr(sp.Float(size, 3))}; expected constants that are 0 "
                f"or of size between 1e-{MAX_DIGITS} and 1e{MAX_DIGITS}")
    return None


def _tree(text: str, mode_hint: str):
    """Python's syntax tree of ``text``, within the size limits."""
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"the {mode_hint} has {len(text)} characters; at most {MAX_LENGTH} are allowed")
    if "\0" in text:
        raise ExpressionError(f"the {mode_hint} contains a NUL character")
    if _LONG_NUMBER.search(text):
        raise ExpressionError(f"a number with more than {MAX_DIGITS} digits; expected numbers of at most "
                              f"{MAX_DIGITS} digits")
    try:
        return ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {_short(text)}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise ExpressionError(f"cannot parse {_short(text)}: too long or nested too deeply") from None


def _short(text: str) -> str:
    return repr(text) if len(text) <= 80 else repr(text[:77] + "...")


def parse_expression(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse ``text`` (a str or a YAML number) with ``symbols`` as the only free names."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return _number(text)
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression as text, got {type(text).__name__} {_short(repr(text))}")
    if not text.strip():
        raise ExpressionError("the expression is empty")
    tree = _tree(text, "expression")
    return _Builder(symbols, text).visit(tree.body)


def parse_equation(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse ``lhs = rhs`` (or ``lhs == rhs``, or a bare ``expr`` meaning expr = 0) as lhs - rhs."""
    if isinstance(text, str):
        for sep in ("==", "="):
            if sep in text:
                parts = text.split(sep)
                if len(parts) != 2 or any(c in text for c in "<>!"):
                    raise ExpressionError(f"expected one equation 'lhs = rhs', got {_short(text)}")
                return parse_expression(parts[0], symbols) - parse_expression(parts[1], symbols)
    return parse_expression(text, symbols)


_COMPARE = {ast.Gt: sp.StrictGreaterThan, ast.Lt: sp.StrictLessThan}


def parse_condition(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse a strict inequality ``a > b`` or ``a < b``; returns an expression that must be > 0."""
    if not isinstance(text, str):
        raise ExpressionError(f"expected a condition like 'x2 > 0' as text, got {_short(repr(text))}")
    node = _tree(text, "condition").body
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _COMPARE):
        raise ExpressionError(f"expected one strict inequality 'a > b' or 'a < b', got {text!r}")
    builder = _Builder(symbols, text)
    lhs, rhs = builder.visit(node.left), builder.visit(node.comparators[0])
    return lhs - rhs if isinstance(node.ops[0], ast.Gt) else rhs - lhs


_FOLD = {ast.Add: (sp.Add, lambda v: v), ast.Sub: (sp.Add, lambda v: -v),
         ast.Mult: (sp.Mul, lambda v: v), ast.Div: (sp.Mul, lambda v: sp.Pow(v, -1))}


class _Builder(ast.NodeVisitor):
    def __init__(self, symbols: dict[str, sp.Symbol], text: str):
        self.symbols = symbols
        self.text = text
        self.source = text.strip()  # what ast.parse was given (_tree): node offsets refer to it
        self.depth = 0

    def visit(self, node):
        self.depth += 1
        try:
            if self.depth > MAX_DEPTH:
                raise ExpressionError(f"{_short(self.text)} is nested more than {MAX_DEPTH} levels deep")
            return self._checked(super().visit(node))
        finally:
            self.depth -= 1

    def _checked(self, value):
        if value.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
            raise ExpressionError(f"{_short(self.text)} divides by zero or is undefined")
        if value.is_number and value.is_extended_real is False:
            raise ExpressionError(f"{_short(self.text)} is not real ({sp.sstr(value)})")
        if any(_too_big(r) for r in value.atoms(sp.Rational)):
            raise ExpressionError(f"{_short(self.text)} folds to a number with more than {MAX_DIGITS} digits; "
                                  f"{_LIMIT_TEXT}")
        if value.is_number and not value.is_Rational:  # a folded constant: exp(1000), cosh(1000) - sinh(1000)
            problem = constant_problem(value)
            if problem:
                raise ExpressionError(f"{_short(self.text)} holds the constant {problem}")
        return value

    def generic_visit(self, node):
        raise ExpressionError(
            f"{_short(ast.unparse(node))} is not allowed in an expression (allowed: numbers, names, "
            f"+ - * / **, parentheses and the functions {', '.join(FUNCTIONS)})"
        )

    def visit_Constant(self, node):
        # A float literal is read from its text, exactly; ints are exact already.
        text = ast.get_source_segment(self.source, node) if isinstance(node.value, float) else None
        return _number(node.value, text)

    def visit_Name(self, node):
        if node.id in self.symbols:
            return self.symbols[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        known = ", ".join(self.symbols) or "none"
        raise ExpressionError(f"undefined symbol {node.id!r}; expected one of: {known}")

    def visit_UnaryOp(self, node):
        operand = self.visit(node.operand)
        if isinstance(node.op, ast.USub):
            return -operand
        if isinstance(node.op, ast.UAdd):
            return operand
        return self.generic_visit(node)

    def visit_BinOp(self, node):
        if isinstance(node.op, ast.BitXor):
            raise ExpressionError(f"'^' in {_short(self.text)}: write powers with '**'")
        if isinstance(node.op, ast.Pow):
            return self._power(self.visit(node.left), self.visit(node.right))
        if type(node.op) not in _FOLD:
            return self.generic_visit(node)
        # A chain a + b - c + ... (or a * b / c ...) is a left-deep tree: walk it in a loop, so
        # that a sum of thousands of terms needs no recursion, and build it in one step.
        combine = _FOLD[type(node.op)][0]
        operands = []
        while isinstance(node, ast.BinOp) and type(node.op) in _FOLD and _FOLD[type(node.op)][0] is combine:
            operands.append((_FOLD[type(node.op)][1], node.right))
            node = node.left
        operands.append((lambda v: v, node))
        return combine(*(sign(self.visit(operand)) for sign, operand in reversed(operands)))

    def _power(self, base, exp):
        if not exp.is_Rational:
            raise ExpressionError(f"the exponent {sp.sstr(exp)} in {_short(self.text)} is not a number; expected "
                                  f"a number like 2, -1 or 1/2 (use exp() for exponentials)")
        if abs(exp.p) > MAX_EXPONENT or exp.q > MAX_EXPONENT:
            raise ExpressionError(f"the exponent {sp.sstr(exp)} in {_short(self.text)} is too large; expected at most "
                                  f"{MAX_EXPONENT} in numerator and denominator")
        if base.is_Rational and max(abs(base.p).bit_length(), base.q.bit_length()) * abs(exp.p) > _MAX_BITS:
            raise ExpressionError(f"{_short(self.text)} folds to a number with more than {MAX_DIGITS} digits")
        return base**exp

    def visit_Call(self, node):
        name = node.func.id if isinstance(node.func, ast.Name) else None
        if name not in FUNCTIONS:
            shown = name or ast.unparse(node.func)
            raise ExpressionError(f"unknown function {_short(shown)}; allowed: {', '.join(FUNCTIONS)}")
        if node.keywords or len(node.args) != _ARITY[name]:
            raise ExpressionError(f"{name}() takes {_ARITY[name]} positional argument(s)")
        return FUNCTIONS[name](*(self.visit(a) for a in node.args))
