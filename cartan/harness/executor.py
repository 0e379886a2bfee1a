"""The executor layer: independent tasks run in this process or in a pool of worker processes.

``run_tasks(fn, tasks, workers)`` returns ``[fn(task) for task in tasks]``, in task order. Each
task carries every argument its run needs (no module-level context is shared with the
workers), so a result depends on its task only, never on the number of workers or on which
worker ran it.

``process_pool`` is the one place the harness starts worker processes (the experiment's
training runs and the data layer's episode collection both use it). Workers ignore SIGINT, so
an interrupt reaches the parent alone, and die on SIGTERM (whatever handler a forked worker
inherited); whenever the parent leaves the pool's ``with`` block,
normally or by an exception (an error, ``KeyboardInterrupt``, or the exception the command
line raises on SIGTERM), the pool is terminated and its workers are joined: no worker outlives
the call.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from typing import Callable, Iterable, Iterator, Sequence

__all__ = ["process_pool", "run_tasks"]


def _start_worker(setup: Callable | None, setup_args: Sequence) -> None:
    # A forked worker inherits the parent's handlers: SIGTERM (pool.terminate) must kill it.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if setup is not None:
        setup(*setup_args)


@contextlib.contextmanager
def process_pool(workers: int, method: str = "spawn", setup: Callable | None = None,
                 setup_args: Sequence = ()) -> Iterator:
    """A ``multiprocessing.Pool`` of ``workers`` processes started with ``method``; each worker
    runs ``setup(*setup_args)`` first. Terminated (workers killed and joined) on exit."""
    ctx = multiprocessing.get_context(method)
    pool = ctx.Pool(workers, initializer=_start_worker, initargs=(setup, tuple(setup_args)))
    try:
        yield pool
    finally:
        pool.terminate()
        pool.join()


def _indexed(job: tuple) -> tuple:
    fn, index, task = job
    return index, fn(task)


def run_tasks(fn: Callable, tasks: Iterable, workers: int = 1,
              on_done: Callable | None = None, setup: Callable | None = None) -> list:
    """``fn(task)`` for every task, in ``workers`` spawned processes (here when ``workers`` is
    1); returns the results in task order. ``on_done(index, result)`` is called as each task
    finishes (in the parent). With workers, ``fn``, ``setup`` and the tasks must be picklable
    (``fn`` and ``setup`` defined at module level); each worker calls ``setup()`` once."""
    tasks = list(tasks)
    results: list = [None] * len(tasks)

    def done(index: int, result) -> None:
        results[index] = result
        if on_done is not None:
            on_done(index, result)

    if workers <= 1 or len(tasks) <= 1:
        for index, task in enumerate(tasks):
            done(index, fn(task))
        return results
    with process_pool(min(workers, len(tasks)), "spawn", setup) as pool:
        for index, result in pool.imap_unordered(_indexed, [(fn, i, t) for i, t in enumerate(tasks)]):
            done(index, result)
    return results
