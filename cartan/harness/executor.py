"""The executor layer: independent tasks run in this process, in a pool of worker processes, or
as Ray tasks.

``run_tasks(fn, tasks, workers)`` returns ``[fn(task) for task in tasks]``, in task order. Each
task carries every argument its run needs (no module-level context is shared with the
workers), so a result depends on its task only, never on the number of workers, on which
worker ran it, or on the executor.

Executors (``executor=``):

* ``"local"`` (the default, no extra dependency): here when ``workers`` is 1, else a pool of
  ``workers`` spawned processes (:func:`process_pool`).
* ``"ray"`` (the optional extra ``cartan[ray]``): every task is one Ray task asking for one
  CPU. With ``address=None`` a private local Ray instance with ``workers`` CPUs is started for
  the call and shut down at its end (``ray.init(address="local", num_cpus=workers)``: it never
  attaches to another Ray instance on the machine); with an ``address`` (``"auto"``,
  ``"host:6379"``, ``"ray://host:10001"``) the call connects to that cluster, whose CPUs then
  decide how many tasks run at once, and only disconnects at the end. When the caller has
  already called ``ray.init`` that connection is used and left open. Workers of a cluster
  must be able to import ``cartan`` and read and write the files the tasks name (a shared
  file system); a local instance's workers get the caller's import folders (those outside the
  interpreter's own: this checkout, a test folder, ``PYTHONPATH``) as their ``PYTHONPATH``, so
  they import what the caller imports, as the local pool's spawned workers do.

``process_pool`` is the one place the harness starts worker processes of its own (the
experiment's training runs and the data layer's episode collection both use it). Workers
ignore SIGINT, so an interrupt reaches the parent alone, and die on SIGTERM (whatever handler a
forked worker inherited); whenever the parent leaves the pool's ``with`` block, normally or by
an exception (an error, ``KeyboardInterrupt``, or the exception the command line raises on
SIGTERM), the pool is terminated and its workers are joined: no worker outlives the call.
The Ray executor gives the same guarantee: on any exception in the parent the outstanding
tasks are cancelled (``force=True``, which kills the workers running them) and a Ray instance
that the call started is shut down, with all its processes. ``ray.init`` replaces the
parent's SIGTERM handler, so the call puts the previous one back; and while Ray waits for
results, SIGINT and SIGTERM are held and then passed to the parent's handlers in Python (an
exception raised inside Ray's own wait would reach the caller as ``SystemExit(1)``), so the
command line's exit statuses (130, 143) come through. Each Ray task runs once
(``max_retries=0``): a task that fails or whose worker dies is an error, not a silent rerun.
Ray's own log lines are kept to errors and the workers' output is not forwarded.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
from typing import Callable, Iterable, Iterator, Sequence

from cartan.errors import CartanError

__all__ = ["EXECUTORS", "process_pool", "ray_session", "run_tasks"]

EXECUTORS = ("local", "ray")

RAY_MISSING = 'cartan: the ray executor needs Ray: pip install "cartan[ray]"'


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
              on_done: Callable | None = None, setup: Callable | None = None,
              executor: str = "local", address: str | None = None) -> list:
    """``fn(task)`` for every task; returns the results in task order.

    ``executor="local"`` runs them here when ``workers`` is 1, else in ``workers`` spawned
    processes; ``executor="ray"`` runs each as a Ray task, on a private local Ray instance
    with ``workers`` CPUs, or on the cluster at ``address`` (see the module docstring).
    ``on_done(index, result)`` is called in the parent as each task finishes. With workers or
    Ray, ``fn``, ``setup`` and the tasks must be picklable (``fn`` and ``setup`` defined at
    module level); each worker process calls ``setup()`` once, before its first task. An
    exception raised by a task is raised here (Ray's error is an instance of the task's
    exception class) and the tasks still outstanding are cancelled.

    ``ValueError`` for an unknown executor or a bad worker count; ``CartanError`` (one line,
    naming the extra to install) when ``executor="ray"`` and Ray is not installed.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; valid executors: {', '.join(EXECUTORS)}")
    workers = int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if address is not None and executor != "ray":
        raise ValueError("an address is for the ray executor (executor='ray')")
    tasks = list(tasks)
    results: list = [None] * len(tasks)

    def done(index: int, result) -> None:
        results[index] = result
        if on_done is not None:
            on_done(index, result)

    if executor == "ray":
        _run_ray(fn, tasks, workers, done, setup, address)
        return results
    if workers <= 1 or len(tasks) <= 1:
        for index, task in enumerate(tasks):
            done(index, fn(task))
        return results
    with process_pool(min(workers, len(tasks)), "spawn", setup) as pool:
        for index, result in pool.imap_unordered(_indexed, [(fn, i, t) for i, t in enumerate(tasks)]):
            done(index, result)
    return results


# ---------------------------------------------------------------------------------------------
# Ray
# ---------------------------------------------------------------------------------------------

# The setup functions this (worker) process has already run.
_SETUP_DONE: set = set()


def _ray_call(fn: Callable, setup: Callable | None, task):
    """The body of every Ray task: ``setup()`` once per worker process, then ``fn(task)``."""
    if setup is not None:
        key = (getattr(setup, "__module__", None), getattr(setup, "__qualname__", repr(setup)))
        if key not in _SETUP_DONE:
            setup()
            _SETUP_DONE.add(key)
    return fn(task)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise CartanError(RAY_MISSING) from None
    return ray


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A ``host:port`` (or ``ray://host:port``) address must accept a TCP connection: Ray
    itself retries an unreachable one for minutes."""
    import socket

    target = address.split("://", 1)[-1]
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto", or something for Ray to judge
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout).close()
    except OSError as exc:
        raise CartanError(f"cartan: cannot reach the Ray cluster at {address}: "
                          f"{exc.strerror or exc}") from None


def _search_path() -> str:
    """The caller's import folders that are not the interpreter's own (a checkout, a test
    folder, ``PYTHONPATH``), for the workers of a local instance: they import what the caller
    imports, as spawned processes of the local pool do."""
    own = {os.path.realpath(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    folders = []
    for entry in sys.path:
        folder = os.path.realpath(entry or os.curdir)
        if os.path.isdir(folder) and not any(folder == o or folder.startswith(o + os.sep)
                                             for o in own) and folder not in folders:
            folders.append(folder)
    return os.pathsep.join(folders)


LOCAL_START_TRIES = 3  # Ray gives its raylet 30 s to register, which a loaded machine can exceed


def _init_local(ray, workers: int, options: dict) -> None:
    """``ray.init`` of a private local instance, started again (up to ``LOCAL_START_TRIES``
    times) when Ray gives up waiting for its own processes to start ("timed out during
    startup": a fixed 30 s inside Ray, too short on a busy machine)."""
    for attempt in range(LOCAL_START_TRIES):
        try:
            ray.init(address="local", num_cpus=workers, **options)
            return
        except Exception as exc:  # Ray raises a bare Exception for it
            if "timed out during startup" not in str(exc) or attempt + 1 == LOCAL_START_TRIES:
                raise
            with contextlib.suppress(Exception):
                ray.shutdown()


@contextlib.contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator:
    """Ray, initialised for the block: a private local instance with ``workers`` CPUs
    (``address=None``) or a connection to the cluster at ``address``; shut down (or
    disconnected) at the end unless Ray was initialised before. The SIGINT and SIGTERM
    handlers of the caller are kept (``ray.init`` replaces SIGTERM's)."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    options: dict = dict(include_dashboard=False, log_to_driver=False,
                         logging_level=logging.ERROR)
    try:
        if address is None:
            options["runtime_env"] = {"env_vars": {"PYTHONPATH": _search_path()}}
            _init_local(ray, workers, options)
        else:
            _check_reachable(address)
            ray.init(address=address, **options)
    except BaseException as exc:
        with contextlib.suppress(Exception):
            ray.shutdown()  # whatever part of an instance had started
        if isinstance(exc, SystemExit) and exc.code == signal.SIGTERM \
                and callable(handlers[signal.SIGTERM]):
            handlers[signal.SIGTERM](signal.SIGTERM, None)  # SIGTERM met Ray's handler: ours
        if isinstance(exc, (ConnectionError, ValueError, RuntimeError)) and address is not None:
            raise CartanError(f"cartan: cannot connect to the Ray cluster at {address}: "
                              f"{' '.join(str(exc).split())}") from None
        raise
    finally:
        for signum, handler in handlers.items():
            if handler is not None and signal.getsignal(signum) is not handler:
                signal.signal(signum, handler)
    try:
        yield ray
    finally:
        ray.shutdown()


@contextlib.contextmanager
def _deferred_signals() -> Iterator[Callable[[], None]]:
    """Hold SIGINT and SIGTERM while Ray's own code runs; the block calls the function it gets
    (between Ray calls) to deliver a held signal to the caller's handler, in Python.

    A handler that raises inside Ray's C code (``ray.wait`` checks for signals) has its
    exception replaced by ``SystemExit(1)``; delivered here, the caller's exception (the
    command line's exit 143 on SIGTERM, ``KeyboardInterrupt``) comes through unchanged. With
    no handler of the caller's (``SIG_DFL``), SIGTERM raises ``SystemExit(143)`` so that the
    cleanup still runs; an ignored signal stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    held: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    deferred = [s for s, h in previous.items() if h not in (signal.SIG_IGN, None)]

    def hold(signum, _frame) -> None:
        held.append(signum)

    def install() -> None:
        for s in deferred:
            signal.signal(s, hold)

    def restore() -> None:
        for s in deferred:
            signal.signal(s, previous[s])

    def deliver() -> None:
        while held:
            signum = held.pop(0)
            restore()
            handler = previous[signum]
            if callable(handler):
                handler(signum, None)  # the caller's handler: usually raises
            elif signum == signal.SIGINT:
                raise KeyboardInterrupt
            else:
                raise SystemExit(128 + signum)
            install()  # the handler returned: go on holding

    install()
    try:
        yield deliver
        deliver()
    finally:
        restore()


def _run_ray(fn: Callable, tasks: list, workers: int, done: Callable,
             setup: Callable | None, address: str | None) -> None:
    ray = _import_ray()  # the error comes before anything starts, even with no tasks
    if not tasks:
        return
    with ray_session(workers, address) as ray:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        index = {}
        pending: list = []
        try:
            with _deferred_signals() as deliver:
                fn_ref = ray.put(fn)
                setup_ref = ray.put(setup)
                for i, task in enumerate(tasks):
                    ref = remote.remote(fn_ref, setup_ref, task)
                    index[ref] = i
                    pending.append(ref)
                    deliver()
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                    deliver()
                    for ref in ready:
                        result = ray.get(ref)
                        deliver()
                        done(index[ref], result)
        finally:
            for ref in pending:  # an error or an interrupt: nothing keeps running
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
