"""The executor layer (cartan.harness.executor): the local executor and the Ray executor give
the same results for the same tasks, in task order; setup runs once per worker process;
on_done runs in the parent; errors and signals leave no worker behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cartan.errors import CartanError
from cartan.harness import executor
from cartan.harness.executor import run_tasks
from conftest import WAIT_S, default_sigint, wait_until

ROOT = Path(__file__).resolve().parents[1]

# Set by _setup in each worker process: how many times setup ran there.
_SETUP_CALLS = {"n": 0}


def _setup() -> None:
    _SETUP_CALLS["n"] += 1


def _task(task: tuple[int, int]) -> dict:
    """A small task that seeds its own stream: a seeded draw and a few gradient steps of a
    least-squares fit (numpy only, so that worker processes start fast)."""
    seed, size = task
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((size, 3))
    y = x @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.standard_normal(size)
    w = rng.standard_normal(3)
    for _ in range(20):
        w -= 0.1 * x.T @ (x @ w - y) / size
    return {"task": task, "draw": x.sum(), "w": w.tolist(), "pid": os.getpid(),
            "setup_calls": _SETUP_CALLS["n"]}


def _long_or_failing(task: tuple[str, str]) -> int:
    """"long": note the pid, then run for ten minutes; "fail": once a long task runs (or
    after WAIT_S), raise; "quick": return at once."""
    kind, folder = task
    if kind == "long":
        Path(folder, f"{os.getpid()}.pid").write_text("")
        time.sleep(600.0)
    elif kind == "fail":
        deadline = time.time() + WAIT_S
        while not list(Path(folder).glob("*.pid")) and time.time() < deadline:
            time.sleep(0.1)
        raise ValueError("this task is bad")
    return os.getpid()


TASKS = [(seed, size) for seed in range(4) for size in (5, 9)]


def _numbers(results: list[dict]) -> list:
    return [(r["task"], r["draw"], r["w"]) for r in results]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _with_cmdline(text: str) -> list[int]:
    """Processes whose command line contains ``text``."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text.encode() in (entry / "cmdline").read_bytes():
                    out.append(int(entry.name))
            except OSError:
                pass
    return out


# ------------------------------------------------------------------ local


def test_local_executor_gives_task_order_for_any_worker_count():
    expected = [_task(t) for t in TASKS]
    seen = []
    one = run_tasks(_task, TASKS, workers=1, on_done=lambda i, r: seen.append(i))
    two = run_tasks(_task, TASKS, workers=2, setup=_setup)
    assert _numbers(one) == _numbers(two) == _numbers(expected)
    assert seen == list(range(len(TASKS)))
    assert all(r["pid"] != os.getpid() and r["setup_calls"] == 1 for r in two)


def test_bad_executor_arguments():
    with pytest.raises(ValueError, match="unknown executor 'dask'; valid executors: local, ray"):
        run_tasks(_task, TASKS, executor="dask")
    with pytest.raises(ValueError, match="workers must be at least 1"):
        run_tasks(_task, TASKS, workers=0)
    with pytest.raises(ValueError, match="address is for the ray executor"):
        run_tasks(_task, TASKS, address="auto")


def test_ray_missing_is_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(CartanError) as err:
        run_tasks(_task, TASKS, executor="ray")
    assert str(err.value) == 'cartan: the ray executor needs Ray: pip install "cartan[ray]"'


# ------------------------------------------------------------------ ray

ray = pytest.importorskip("ray")
needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")


def test_unreachable_ray_address_is_one_line():
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    start = time.perf_counter()
    with pytest.raises(CartanError, match=rf"^cartan: cannot reach the Ray cluster at "
                                          rf"127.0.0.1:{port}: "):
        run_tasks(_task, TASKS, executor="ray", address=f"127.0.0.1:{port}")
    # refused at once (a 5 s connect timeout at most) where Ray itself retries for minutes
    assert time.perf_counter() - start < 120
    assert not ray.is_initialized()


@needs_proc
def test_ray_gives_the_local_results_and_leaves_no_process():
    """A private local instance: the numbers of the local executor, in task order; setup once
    per worker process; on_done in the parent; the instance's processes gone afterwards."""
    assert not ray.is_initialized()
    parent = os.getpid()
    calls, instance = [], {}

    def on_done(index: int, result: dict) -> None:
        calls.append((index, os.getpid()))
        if not instance:  # the instance's own processes carry its session name
            instance["session"] = ray._private.worker._global_node.session_name
            instance["pids"] = _with_cmdline(instance["session"])

    local = run_tasks(_task, TASKS, workers=1)
    remote = run_tasks(_task, TASKS, workers=2, on_done=on_done, setup=_setup, executor="ray")
    assert _numbers(remote) == _numbers(local)
    assert sorted(i for i, _ in calls) == list(range(len(TASKS)))
    assert {pid for _, pid in calls} == {parent}
    workers = {r["pid"] for r in remote}
    assert parent not in workers and 1 <= len(workers) <= 2 + 1  # (a worker may be replaced)
    assert all(r["setup_calls"] == 1 for r in remote)
    assert len(instance["pids"]) >= 2  # gcs_server and raylet at least
    assert not ray.is_initialized()
    assert wait_until(lambda: not [p for p in workers | set(instance["pids"]) if _alive(p)]), \
        "Ray processes outlived run_tasks"
    assert wait_until(lambda: _with_cmdline(instance["session"]) == [])


@pytest.fixture(scope="module")
def ray_instance():
    """One local instance for the tests below (run_tasks uses it and leaves it running)."""
    with executor.ray_session(2) as r:
        yield r
    assert not ray.is_initialized()


def test_ray_task_error_is_raised_and_cancels_the_rest(ray_instance, tmp_path):
    tasks = [(kind, str(tmp_path)) for kind in ("long", "fail", "long", "long")]
    start = time.perf_counter()
    with pytest.raises(ValueError, match="this task is bad"):
        run_tasks(_long_or_failing, tasks, workers=2, executor="ray")
    assert time.perf_counter() - start < 300  # it did not wait for the 600 s tasks
    running = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert running  # a long task was running when the error came
    assert wait_until(lambda: not [p for p in running if _alive(p)]), \
        "a cancelled task's worker still runs"
    assert ray.is_initialized()  # a session the caller opened stays open
    assert len(run_tasks(_long_or_failing, [("quick", ""), ("quick", "")], executor="ray")) == 2


def test_ray_quick_experiment_equals_local(ray_instance, quick_reacher, tmp_path, monkeypatch):
    """`cartan experiment reacher --quick --executor ray --workers 2` (the whole quick grid: every
    arm, both depths, the data-efficiency fraction, both data sources) equals the one-worker
    local quick experiment (the session's ``quick_reacher``, on the same cached datasets):
    runs.csv (every evaluation of every run), convergence.csv, rollout.csv and
    equivariance.csv, wall-clock times aside, and every saved model's weights bit for bit.
    The runs went through the Ray executor, on the instance the caller opened, which stays
    open; summary.json records the executor.

    (This test took over tests/test_experiment.py's test_ray_executor_gives_the_local_results,
    which ran the depth-1 grid through the command line's --executor ray on a Ray instance of
    its own; a private instance started and stopped by run_tasks is
    test_ray_gives_the_local_results_and_leaves_no_process above.)"""
    import json

    import torch

    import cli
    from cartan.harness import experiment
    from conftest import result_rows

    code, local, tmp = quick_reacher
    assert code == 0
    calls = []
    run_tasks_ = experiment.executor.run_tasks

    def spy(*args, **kwargs):
        calls.append(kwargs.get("executor"))
        return run_tasks_(*args, **kwargs)

    monkeypatch.setattr(experiment.executor, "run_tasks", spy)
    remote = tmp_path / "ray"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(remote), "--data-dir",
                     str(tmp / "data"), "--executor", "ray", "--workers", "2", "-q"]) == 0
    assert calls and set(calls) == {"ray"}  # the runs went through the Ray executor
    assert ray.is_initialized()  # on the caller's instance, left open
    assert json.loads((remote / "summary.json").read_text())["timing"]["executor"] == "ray"
    assert len(result_rows(local / "runs.csv")) > 20
    for name in ("runs.csv", "convergence.csv", "rollout.csv", "equivariance.csv"):
        mine = result_rows(remote / name)
        assert mine and mine == result_rows(local / name), name
    models = sorted(p.name for p in (local / "models").iterdir())
    assert models and models == sorted(p.name for p in (remote / "models").iterdir())
    for name in models:
        assert _same(torch.load(local / "models" / name, weights_only=False),
                     torch.load(remote / "models" / name, weights_only=False)), name


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if hasattr(a, "shape"):
        import torch

        return torch.equal(torch.as_tensor(a), torch.as_tensor(b))
    return a == b


# ------------------------------------------------------------------ signals

_SCRIPT = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {root!r})
    from cartan import files
    from cartan.harness.executor import run_tasks

    def work(i):
        with open(os.path.join({folder!r}, f"{{os.getpid()}}.pid"), "w") as fh:
            fh.write(str(os.getppid()))
        time.sleep(600)

    with files.Staged():
        try:
            run_tasks(work, range(4), workers=2, executor="ray")
        except KeyboardInterrupt:
            sys.exit(130)
""")


@needs_proc
@pytest.mark.parametrize("signum, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)],
                         ids=["SIGTERM", "SIGINT"])
def test_signal_stops_ray_tasks_and_leaves_no_process(signum, status, tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_SCRIPT.format(root=str(ROOT), folder=str(tmp_path)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)
    wait_until(lambda: len(list(tmp_path.glob("*.pid"))) >= 2 or proc.poll() is not None)
    pidfiles = list(tmp_path.glob("*.pid"))
    assert len(pidfiles) == 2 and proc.poll() is None, proc.stderr.read() if proc.poll() else ""
    workers = {int(p.stem) for p in pidfiles}
    raylets = {int(p.read_text()) for p in pidfiles}
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == status, err
    assert wait_until(lambda: not [p for p in workers | raylets if _alive(p)]), \
        "Ray processes outlived the command"
