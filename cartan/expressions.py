"""A whitelisting expression parser: spec text -> sympy expression, never ``eval``.

sympy's own ``parse_expr`` ends in Python's ``eval``; a spec is data, so cartan parses it with
Python's ``ast`` module and builds the sympy expression node by node from a short whitelist of
operators, functions and names. Anything else is refused with a message saying what is allowed.
"""

from __future__ import annotations

import ast
from fractions import Fraction

import sympy as sp

FUNCTIONS = {
    "sin": sp.sin,
    "cos": sp.cos,
    "tan": sp.tan,
    "exp": sp.exp,
    "log": sp.log,
    "sqrt": sp.sqrt,
    "atan2": sp.atan2,
    "Abs": sp.Abs,
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}
_ARITY = {name: (2 if name == "atan2" else 1) for name in FUNCTIONS}


class ExpressionError(ValueError):
    """The text is not an expression cartan accepts; the message says why."""


def _number(value) -> sp.Expr:
    if isinstance(value, bool):
        raise ExpressionError(f"{value!r} is not a number")
    if isinstance(value, int):
        return sp.Integer(value)
    if isinstance(value, float):
        # Read decimals exactly: 0.5 -> 1/2, 0.1 -> 1/10 (through the decimal text).
        return sp.Rational(str(Fraction(repr(value))))
    raise ExpressionError(f"{value!r} is not a number")


def parse_expression(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse ``text`` (a str or a YAML number) with ``symbols`` as the only free names."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return _number(text)
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression as text, got {type(text).__name__} {text!r}")
    if not text.strip():
        raise ExpressionError("the expression is empty")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {text!r}: {exc.msg}") from None
    return _Builder(symbols, text).visit(tree.body)


def parse_equation(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse ``lhs = rhs`` (or ``lhs == rhs``, or a bare ``expr`` meaning expr = 0) as lhs - rhs."""
    if isinstance(text, str):
        for sep in ("==", "="):
            if sep in text:
                parts = text.split(sep)
                if len(parts) != 2 or any(c in text for c in "<>!"):
                    raise ExpressionError(f"expected one equation 'lhs = rhs', got {text!r}")
                return parse_expression(parts[0], symbols) - parse_expression(parts[1], symbols)
    return parse_expression(text, symbols)


_COMPARE = {ast.Gt: sp.StrictGreaterThan, ast.Lt: sp.StrictLessThan}


def parse_condition(text, symbols: dict[str, sp.Symbol]) -> sp.Expr:
    """Parse a strict inequality ``a > b`` or ``a < b``; returns an expression that must be > 0."""
    if not isinstance(text, str):
        raise ExpressionError(f"expected a condition like 'x2 > 0' as text, got {text!r}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {text!r}: {exc.msg}") from None
    node = tree.body
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _COMPARE):
        raise ExpressionError(f"expected one strict inequality 'a > b' or 'a < b', got {text!r}")
    builder = _Builder(symbols, text)
    lhs, rhs = builder.visit(node.left), builder.visit(node.comparators[0])
    return lhs - rhs if isinstance(node.ops[0], ast.Gt) else rhs - lhs


class _Builder(ast.NodeVisitor):
    def __init__(self, symbols: dict[str, sp.Symbol], text: str):
        self.symbols = symbols
        self.text = text

    def generic_visit(self, node):
        raise ExpressionError(
            f"{ast.unparse(node)!r} is not allowed in an expression (allowed: numbers, names, "
            f"+ - * / **, parentheses and the functions {', '.join(FUNCTIONS)})"
        )

    def visit_Constant(self, node):
        return _number(node.value)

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
            raise ExpressionError(f"'^' in {self.text!r}: write powers with '**'")
        left, right = self.visit(node.left), self.visit(node.right)
        ops = {
            ast.Add: lambda a, b: a + b,
            ast.Sub: lambda a, b: a - b,
            ast.Mult: lambda a, b: a * b,
            ast.Div: lambda a, b: a / b,
            ast.Pow: lambda a, b: a**b,
        }
        for kind, fn in ops.items():
            if isinstance(node.op, kind):
                return fn(left, right)
        return self.generic_visit(node)

    def visit_Call(self, node):
        name = node.func.id if isinstance(node.func, ast.Name) else None
        if name not in FUNCTIONS:
            shown = name or ast.unparse(node.func)
            raise ExpressionError(f"unknown function {shown!r}; allowed: {', '.join(FUNCTIONS)}")
        if node.keywords or len(node.args) != _ARITY[name]:
            raise ExpressionError(f"{name}() takes {_ARITY[name]} positional argument(s)")
        return FUNCTIONS[name](*(self.visit(a) for a in node.args))
