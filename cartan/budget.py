"""A time budget for one derivation, and the names of the steps it is spent on.

sympy is pure Python, so a POSIX interval timer (SIGALRM) can interrupt it anywhere: the signal
handler raises :class:`OutOfTime`, a BaseException, so that none of sympy's ``except Exception``
blocks can swallow it. Each stage of the pipeline runs inside :func:`step`, which tags any
exception passing through it with the innermost step (what was running, the spec key it
concerns, a hint), so that the error can say where the time went.

Signals are delivered to the main thread only: in any other thread (or where the platform has
no ``setitimer``), :func:`limit` runs without a time limit.
"""

from __future__ import annotations

import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass


class OutOfTime(BaseException):
    """The time budget ran out (raised by the alarm, inside whatever was running)."""


@dataclass(frozen=True)
class Step:
    what: str  # "the composition law", "the cross-section solve", ...
    key: tuple = ()  # the spec key it concerns
    hint: str = ""  # what the user can change
    block: str = ""  # the block of a composite spec it ran for

    def describe(self) -> str:
        return f"{self.what} of block {self.block!r}" if self.block else self.what


@contextmanager
def step(what: str, key: tuple = (), hint: str = ""):
    """Run a stage of the derivation; an exception leaving it is tagged with the innermost step."""
    try:
        yield
    except BaseException as exc:
        if getattr(exc, "cartan_step", None) is None:
            try:
                exc.cartan_step = Step(what, key, hint)
            except AttributeError:  # exceptions without a __dict__ stay untagged
                pass
        raise


@contextmanager
def block(name: str, key: tuple):
    """Solve one block of a composite spec: a step that fails inside says which block, and points
    at the block's entry (``key``) in the composite spec."""
    try:
        yield
    except BaseException as exc:
        inner = step_of(exc)
        if inner is not None and not inner.block:
            exc.cartan_step = Step(inner.what, key, inner.hint, name)
        raise


def step_of(exc: BaseException) -> Step | None:
    return getattr(exc, "cartan_step", None)


REPEAT = 0.25  # seconds between alarms once the budget has run out


def _alarm(signum, frame):
    raise OutOfTime()


def can_interrupt() -> bool:
    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


@contextmanager
def limit(seconds: float | None):
    """Raise :class:`OutOfTime` inside the block once ``seconds`` have passed (None: no limit).

    An outer timer (a caller's own alarm) is restored afterwards with the time it had left.
    """
    if seconds is None or not can_interrupt():
        yield
        return
    previous = signal.signal(signal.SIGALRM, _alarm)
    # The alarm repeats until the block ends: one raised inside a weakref finalizer or a __del__
    # (run by the garbage collector anywhere) is printed and dropped by Python, not propagated.
    outer, _ = signal.setitimer(signal.ITIMER_REAL, seconds, REPEAT)
    start = time.monotonic()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if outer:
            signal.setitimer(signal.ITIMER_REAL, max(outer - (time.monotonic() - start), 1e-3))
