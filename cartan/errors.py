"""Errors that cartan reports to people, not tracebacks.

Every problem names the spec file, the key path inside it (``action.state.h_z``), the YAML line
where known, and what was expected. Problems found together are reported together.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a spec."""

    file: str
    key: str
    message: str
    line: int | None = None

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        key = f" {self.key}:" if self.key else ""
        return _printable(f"{where}:{key} {self.message}")


def _printable(text: str) -> str:
    """One line per problem: control characters (a newline in a file name or a key) escaped."""
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)


class CartanError(Exception):
    """Base class of the errors cartan reports to its users."""


class SpecError(CartanError):
    """A spec could not be read, validated or solved. Holds one or more problems."""

    def __init__(self, problems: list[Problem]):
        if not problems:
            raise ValueError("SpecError needs at least one problem")
        self.problems = list(problems)
        super().__init__(self.render())

    def render(self, limit: int = 20) -> str:
        """The problems, one a line; at most ``limit`` of them, then how many more there are."""
        if len(self.problems) == 1:
            return f"error: {self.problems[0]}"
        head = f"error: {len(self.problems)} problems in {self.problems[0].file}"
        shown = [f"  {p}" for p in self.problems[:limit]]
        more = [f"  ... and {len(self.problems) - limit} more"] if len(self.problems) > limit else []
        return "\n".join([head] + shown + more)


class Collector:
    """Gathers problems while a spec is checked, so that all of them are reported at once."""

    def __init__(self, file: str, lines: dict[tuple, int] | None = None):
        self.file = file
        self.lines = lines or {}
        self.problems: list[Problem] = []

    def line_of(self, path: tuple) -> int | None:
        # The nearest enclosing key that has a recorded line.
        for k in range(len(path), -1, -1):
            if path[:k] in self.lines:
                return self.lines[path[:k]]
        return None

    def add(self, path: tuple, message: str) -> None:
        key = ".".join(str(p) for p in path)
        self.problems.append(Problem(self.file, key, message, self.line_of(path)))

    def raise_if_any(self) -> None:
        if self.problems:
            raise SpecError(self.problems)
