"""End to end: ``cartan experiment`` through the CLI into temporary folders: the quick grid (every
arm, two data sources), the configuration, the three-way split, checkpoint selection and early
stopping against the recorded validation curves, augmentation, determinism over worker counts
(over executors: tests/test_executor.py), saved weights, a committed run reproduced (bit for
bit on the same platform, within the measured cross-CPU tolerance elsewhere), the platform
record, and SIGTERM with workers. The quick experiment itself runs once per session (tests/conftest.py,
quick_reacher)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cartan
import cartan.nn
import cli
from conftest import WAIT_S, wait_until

ROOT = Path(__file__).resolve().parents[1]


QUICK_ARMS = ("baseline", "symmetric", "augmented", "ensemble", "ensemble_symmetric")


@pytest.fixture()
def quick_run(quick_reacher):
    """The session's quick Reacher experiment (tests/conftest.py: quick_reacher), run once."""
    return quick_reacher


def _csv(path, key=lambda r: True):
    with open(path) as fh:
        return [r for r in csv.DictReader(fh) if key(r)]


def _rows(path, key=lambda r: True):
    return [{k: v for k, v in r.items() if k not in ("wall_s", "train_s")}
            for r in _csv(path, key)]


def test_quick_experiment_writes_results(quick_run):
    code, out, tmp = quick_run
    assert code == 0
    for name in ("runs.csv", "convergence.csv", "rollout.csv", "per_component.csv",
                 "equivariance.csv", "datasets.csv", "sources.csv", "data_efficiency.csv",
                 "data_efficiency.md", "results.md", "summary.json", "learning_curves.png",
                 "rollout.png", "sources.png", "data_efficiency.png"):
        assert (out / name).is_file(), name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in (tmp / "data").glob("reacher_*.npz")} == {
        "reacher_goal_1000_seed0.npz", "reacher_random_1000_seed0.npz"}

    rows = _csv(out / "runs.csv")
    assert {r["arm"] for r in rows} == set(QUICK_ARMS)
    assert {r["source"] for r in rows} == {"goal", "random"}
    for r in rows:
        assert math.isfinite(float(r["val_error"])) and float(r["val_error"]) > 0

    md = (out / "results.md").read_text()
    table = md.split("## Test observation error")[1].split("##")[0]
    body = [ln for ln in table.splitlines() if re.match(r"\| \d+ \|", ln)]
    assert len(body) == 2, table
    for line in body:
        cells = [c.strip() for c in line.strip("|").split("|")]
        for cell in cells[1:1 + len(QUICK_ARMS)]:
            mean, std = (float(v) for v in cell.split("±"))
            assert math.isfinite(mean) and mean > 0 and math.isfinite(std)
        assert all(0 < float(c) < 100 for c in cells[1 + len(QUICK_ARMS):])
    for section in ("## Convergence", "## Open-loop rollout error", "## Data sources",
                    "## Equivariance error", "## Per-component test error", "## Data efficiency"):
        assert section in md, section

    # the symmetric arms are exactly equivariant under their group, in range and wide
    equiv = _csv(out / "equivariance.csv")
    assert {r["range"] for r in equiv} == {"in_range", "wide"}
    for r in equiv:
        value = float(r["mean"])
        if r["arm"] in ("symmetric", "ensemble_symmetric"):
            assert value < 1e-9, r
        else:
            assert value > 1e-6, r
    # every run has its rollouts, per-component errors; the ensembles their NLL
    conv = _csv(out / "convergence.csv")
    assert len(conv) == len(json.loads((out / "summary.json").read_text())["runs"])
    for r in conv:
        assert (r["nll"] != "") == r["arm"].startswith("ensemble"), r
    roll = _csv(out / "rollout.csv")
    assert {int(r["horizon"]) for r in roll} == {5, 10}
    assert all(float(r["rollout_error"]) > 0 for r in roll)
    comps = _csv(out / "per_component.csv")
    assert len(comps) == 11 * len(conv)


def test_quick_experiment_reuses_cached_data(quick_run, tmp_path):
    code, out, tmp = quick_run
    out2 = tmp_path / "again"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(out2), "--data-dir",
                     str(tmp / "data"), "--depths", "1", "--arms", "baseline", "--fractions",
                     "none", "--sources", "goal", "-q"]) == 0
    assert "(reused)" in (out2 / "results.md").read_text()


def test_progress_shows_how_far_each_running_run_is(quick_run, tmp_path, capsys, monkeypatch):
    """While a run trains, the progress bar names it and its last evaluated update (read from
    the note the run writes next to its checkpoint); no note is left in the results."""
    from cartan.harness import experiment

    import threading

    code, out, tmp = quick_run
    note, running = experiment._note_progress, experiment._running
    seen, read = [], threading.Event()

    def reading(tasks, finished):  # the bar's reader: tells when it has seen a note
        text = running(tasks, finished)
        if text:
            read.set()
        return text

    def slow_note(path, update):  # the first note waits until the bar has read it (no race
        note(path, update)  # with the machine's load: a fixed sleep could be outlasted)
        seen.append(update)
        if len(seen) == 1:
            assert read.wait(WAIT_S), "the progress bar never read a running run's note"

    monkeypatch.setattr(experiment, "_note_progress", slow_note)
    monkeypatch.setattr(experiment, "_running", reading)
    monkeypatch.setattr(experiment, "PROGRESS_EVERY_S", 0.05)
    out2 = tmp_path / "progress"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(out2), "--data-dir",
                     str(tmp / "data"), "--depths", "1", "--arms", "baseline", "--fractions",
                     "none", "--sources", "goal", "--seeds", "1"]) == 0
    err = capsys.readouterr().err
    evaluated = [int(r["update"]) for r in _csv(out2 / "runs.csv")]
    assert seen == evaluated and len(seen) >= 2  # a note at every evaluation
    assert "running: baseline d1 s0 at " in err and "/200" in err, err[-2000:]
    assert not list(out2.rglob("*.progress"))


def test_running_lists_unfinished_tasks_with_a_note(tmp_path):
    from types import SimpleNamespace

    from cartan.harness import experiment

    def task(label, stem):
        run = SimpleNamespace(label=label, train=SimpleNamespace(updates=20000))
        return SimpleNamespace(run=run, model_path=str(tmp_path / "models" / f"{stem}.pt"))

    tasks = [task("baseline d1 s0", "a"), task("symmetric d1 s0", "b"), task("joint d2 s1", "c")]
    assert experiment._running(tasks, set()) == ""  # nothing has started
    experiment._note_progress(Path(experiment.progress_path(tasks[0])), 1500)
    experiment._note_progress(Path(experiment.progress_path(tasks[2])), 500)
    assert experiment._running(tasks, set()) == "baseline d1 s0 at 1500/20000; joint d2 s1 at 500/20000"
    assert experiment._running(tasks, {0}) == "joint d2 s1 at 500/20000"  # finished: left out
    Path(experiment.progress_path(tasks[2])).write_text("garbage")
    assert experiment._running(tasks, {0}) == ""  # an unreadable note is skipped


def test_bad_input_exits_2(tmp_path, capsys):
    assert cli.main(["experiment", "cartpole", "--quick", "--out", str(tmp_path)]) == 2
    assert "unknown environment" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_text("not a dataset")
    assert cli.main(["experiment", "reacher", "--dataset", str(bad), "--out",
                     str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot read dataset" in err and len(err.splitlines()) == 1
    assert cli.main(["experiment", "reacher", "--dataset", str(tmp_path / "missing.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["collect", "reacher", "--policy", "nope", "-o",
                     str(tmp_path / "x.npz")]) == 2
    assert "unknown policy" in capsys.readouterr().err
    assert cli.main(["collect", "mars", "-o", str(tmp_path / "x.npz")]) == 2
    assert "unknown environment" in capsys.readouterr().err


# ------------------------------------------------------------------ configuration, determinism


def test_config_defines_each_setting_once_and_overrides_apply():
    from cartan.harness.config import ENV_DEFAULTS, QUICK, ExperimentConfig, TrainConfig
    from cartan.harness.envs import ENVS

    assert set(ENV_DEFAULTS) == set(ENVS)  # every adapter has its experiment defaults
    full = ExperimentConfig.for_env("parking")
    assert (full.train.lr, full.train.weight_decay) == (3e-4, 1e-4)
    assert (full.width, full.depths) == (128, (1, 2, 3))
    assert full.arms == QUICK_ARMS + ("joint",) and full.sources[0] == "goal"
    assert len(full.sources) >= 2 and len(full.data_seeds) >= 2
    runs = full.runs()
    ens = [r for r in runs if r.arm.startswith("ensemble")]
    assert ens and all((r.train.batch_size, r.members, r.activation) == (100, 3, "relu")
                       for r in ens)
    det = [r for r in runs if not r.arm.startswith("ensemble")]
    assert all((r.train.batch_size, r.members, r.activation) == (256, 1, "silu") for r in det)
    assert len({r.file_stem for r in runs}) == len(runs)  # every run its own weights file
    assert "baseline_d2_s1" in {r.file_stem for r in runs}  # main grid: the planner's names
    assert "baseline_d1_s0_f0.01" in {r.file_stem for r in runs}
    assert "baseline_d1_s0_random_data1" in {r.file_stem for r in runs}
    main = [r for r in runs if r.main_data and r.fraction == 1.0]
    assert len(main) == len(full.arms) * 3 * full.seeds
    aug = next(r for r in runs if r.arm == "augmented")
    assert aug.augment and aug.frame == full.frames["symmetric"] and aug.model == "plain"
    quick = ExperimentConfig.for_env("reacher", quick=True, lr=1e-3, width=16, seeds=None)
    assert (quick.train.updates, quick.train.eval_every, quick.seeds) == (
        QUICK["updates"], QUICK["eval_every"], QUICK["seeds"])
    assert (quick.train.lr, quick.width, quick.train.batch_size) == (1e-3, 16, 256)
    assert ExperimentConfig.for_env("reacher", updates=1000).train.eval_every == 50
    assert ExperimentConfig.for_env("reacher", depths=(2,)).efficiency_depths == ()
    with pytest.raises(TypeError, match="unknown experiment settings: learning_rate"):
        ExperimentConfig.for_env("reacher", learning_rate=1.0)
    with pytest.raises(ValueError, match="needs a spec"):
        ExperimentConfig.for_env("gym:HalfCheetah-v5")
    with pytest.raises(ValueError, match="positive integer"):
        ExperimentConfig.for_env("reacher", updates=0)
    with pytest.raises(ValueError, match="need a frame"):
        ExperimentConfig.for_env("reacher", arms=("joint",))
    with pytest.raises(ValueError, match="unknown arms"):
        ExperimentConfig.for_env("reacher", arms=("nope",))
    gym = ExperimentConfig.for_env("gym:HalfCheetah-v5", spec="specs/half_cheetah.yaml")
    assert gym.arms == QUICK_ARMS and gym.frames == {"symmetric": "specs/half_cheetah.yaml"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        full.seeds = 1  # type: ignore[misc]


def test_split_is_by_episode_into_three_disjoint_parts():
    from cartan.harness.experiment import split3

    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(100), rng.integers(1, 30, size=100))
    train, val, test = split3(episode, 0.1, 0.2, seed=0)
    assert len(train) + len(val) + len(test) == len(episode)
    parts = [set(episode[i]) for i in (train, val, test)]
    assert [len(p) for p in parts] == [70, 10, 20]
    assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    again = split3(episode, 0.1, 0.2, seed=0)
    assert all(np.array_equal(a, b) for a, b in zip((train, val, test), again))


def _expected_stop(val: list[float], patience: int, min_improvement: float):
    """The stopping rule, restated: (index of the evaluation where the run stops, reason)."""
    reference, stale = math.inf, 0
    for k, v in enumerate(val):
        if v < reference * (1 - min_improvement):
            reference, stale = v, 0
        else:
            stale += 1
        if stale >= patience:
            return k, "patience"
    return len(val) - 1, "cap"


def test_selection_and_stopping_follow_the_validation_curve(quick_run):
    """From the recorded validation curve of every run: the selected checkpoint is its
    minimum, the run stopped where the stated criterion says, and 'budget-bound' means it
    reached the cap."""
    code, out, tmp = quick_run
    cfg = json.loads((out / "summary.json").read_text())["config"]["train"]
    curves: dict = {}
    for r in _csv(out / "runs.csv"):
        key = tuple(r[k] for k in ("arm", "depth", "seed", "fraction", "source", "data_seed"))
        curves.setdefault(key, []).append((int(r["update"]), float(r["val_error"])))
    conv = _csv(out / "convergence.csv")
    assert len(conv) == len(curves)
    reasons = set()
    for r in conv:
        key = tuple(r[k] for k in ("arm", "depth", "seed", "fraction", "source", "data_seed"))
        updates, val = zip(*curves[key])
        assert int(r["best_update"]) == updates[int(np.argmin(val))], key
        assert float(r["best_val_error"]) == min(val)
        k, reason = _expected_stop(list(val), cfg["patience"], cfg["min_improvement"])
        assert (int(r["stopped_update"]), r["stop_reason"]) == (updates[k], reason), key
        assert k == len(val) - 1  # nothing evaluated after the stop
        assert (r["budget_bound"] == "True") == (reason == "cap")
        if reason == "cap":
            assert int(r["stopped_update"]) == cfg["updates"]
        reasons.add(reason)
    assert "cap" in reasons


def test_early_stopping_stops_a_run_that_no_longer_improves():
    import torch

    from cartan.harness.train import train
    from cartan.nn import PlainDynamics

    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(300, 3)), rng.normal(size=(300, 2))
    xn = x + 0.1 * np.tanh(x @ rng.normal(size=(3, 3)) + u @ rng.normal(size=(2, 3)))
    data = (x[:200], u[:200], xn[:200])
    val = (x[200:], u[200:], xn[200:])

    def run(lr, updates=4000):
        model = PlainDynamics(3, 2, 1, 16, generator=torch.Generator().manual_seed(0))
        hist = train(model, data, val, updates=updates, eval_every=10, patience=4, lr=lr,
                     min_improvement=0.01, generator=torch.Generator().manual_seed(1))
        return model, hist

    model, hist = run(lr=1e-12)  # nothing changes: stopped after 4 stale evaluations
    assert (hist.stopped_update, hist.stop_reason, hist.budget_bound) == (40, "patience", False)
    assert hist.updates == [0, 10, 20, 30, 40]
    model, hist = run(lr=3e-3, updates=50)  # still improving at the cap
    assert (hist.stopped_update, hist.stop_reason, hist.budget_bound) == (50, "cap", True)
    assert hist.best_update == 50 and hist.best == min(hist.val_error)
    model, hist = run(lr=3e-2)  # converges, then stops on its own before the cap
    assert hist.stop_reason == "patience" and hist.stopped_update < 4000
    # the model holds the selected checkpoint: its validation error is the recorded minimum
    from cartan.harness.train import observation_error
    assert observation_error(model, *val) == hist.best == min(hist.val_error)


def test_augmentation_moves_batches_by_group_elements_within_the_data_range(parking_data):
    """The augmented batch (phi_g x, psi_g u, phi_g x') is the same transition in another
    place: an exactly equivariant model's prepared inputs and targets do not change; and the
    real parameters are drawn with the per-parameter spread given."""
    import torch

    from cartan import load_frame
    from cartan.harness.train import _Augmenter
    from cartan.nn import EquivariantDynamics

    from cartan.harness.data import load as load_data

    frame = load_frame(str(ROOT / "generated/parking_torch.py"), "torch")
    ds = load_data(parking_data)
    x, u, xn = (torch.as_tensor(a) for a in (ds.x, ds.u, ds.x_next))
    model = EquivariantDynamics(frame, 1, 8).double()
    model.fit_normalization(x, u, xn)
    scale = [0.05 * (j + 1) if k == "real" else 1.0 for j, k in enumerate(frame.PARAM_KINDS)]
    aug = _Augmenter(frame, scale, torch.Generator().manual_seed(0))
    ax, au, axn = aug(x, u, xn)
    assert not torch.allclose(ax, x)
    z0, t0 = model.prepare(x, u, xn)
    z1, t1 = model.prepare(ax, au, axn)
    torch.testing.assert_close(z1, z0, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(t1, t0, rtol=1e-9, atol=1e-9)
    g = frame.sample_group(20000, generator=torch.Generator().manual_seed(1), scale=scale,
                           dtype=torch.float64)
    for j, kind in enumerate(frame.PARAM_KINDS):
        if kind == "real":
            assert abs(float(g[:, j].std()) / scale[j] - 1) < 0.05, frame.PARAM_NAMES[j]


def test_results_do_not_depend_on_the_worker_count(quick_run, tmp_path):
    """Two workers, a sub-grid: every run equals the same run of the one-worker quick grid."""
    code, out, tmp = quick_run
    two = tmp_path / "two"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(two), "--data-dir",
                     str(tmp / "data"), "--depths", "1", "--fractions", "none",
                     "--workers", "2", "-q"]) == 0
    for name in ("runs.csv", "convergence.csv", "rollout.csv", "equivariance.csv"):
        mine = _rows(two / name)
        assert mine and mine == _rows(out / name, lambda r: r["depth"] == "1"
                                      and r["fraction"] == "1.0"), name


# The quick grid as Ray tasks (--executor ray) equal to the local runs: tests/test_executor.py,
# test_ray_quick_experiment_equals_local (it took over this file's depth-1 check, reusing the
# same quick experiment and one Ray instance).


def test_summary_records_the_configuration_and_saved_models_are_the_selected_ones(quick_run):
    import torch

    from cartan.harness import metrics
    from cartan.harness.data import load
    from cartan.harness.experiment import split3
    from cartan.harness.train import observation_error

    code, out, tmp = quick_run
    summary = json.loads((out / "summary.json").read_text())
    cfg = summary["config"]
    assert cfg["train"]["updates"] == 200 and cfg["train"]["eval_every"] == 50
    assert (cfg["env"], cfg["width"], cfg["seeds"], cfg["depths"]) == ("reacher", 64, 2, [1, 2])
    assert (cfg["val_fraction"], cfg["test_fraction"], cfg["transitions"]) == (0.1, 0.2, 1000)
    assert summary["frames"]["symmetric"]["spec"] == "specs/reacher.yaml"
    assert [(d["source"], d["seed"]) for d in summary["datasets"]] == [("goal", 0), ("random", 0)]

    val_curves = {}
    for r in _csv(out / "runs.csv"):
        val_curves[(r["arm"], r["depth"], r["seed"], r["fraction"], r["source"],
                    r["update"])] = float(r["val_error"])
    for run in summary["runs"]:
        s = run["spec"]
        data = load(tmp / "data" / f"reacher_{s['source']}_1000_seed{s['data_seed']}.npz")
        _, val, test = split3(data.episode, cfg["val_fraction"], cfg["test_fraction"],
                              cfg["split_seed"])
        model = cartan.nn.load(out / run["model"],
                               frame=str(ROOT / s["frame"]) if s["model"].startswith(
                                   "equivariant") else None)
        assert run["model"].startswith("models/")
        with torch.no_grad():  # the saved weights are the best-on-validation checkpoint
            err = observation_error(model, data.x[val], data.u[val], data.x_next[val])
        key = (s["arm"], str(s["depth"]), str(s["seed"]), str(s["fraction"]), s["source"],
               str(run["best_update"]))
        assert err == val_curves[key] == run["best_val"], run["label"]
        model = model.double()  # and the test error was measured once, on it
        assert metrics.one_step_error(model, data.x[test], data.u[test],
                                      data.x_next[test]) == pytest.approx(run["test_error"],
                                                                          rel=1e-12)


# How far a rerun on another CPU may move the committed validation error at update 500,
# relative. benchmarks/code_paths.py measures it (benchmarks/results/code_paths.md): on one
# AMD EPYC the committed runs (an Intel AVX-512 CPU) are 7.8e-8 away, and the other code paths
# the libraries take there (MKL's CNR modes, ATen's capabilities, numpy's SIMD targets, with
# a dataset collected under them) at most 8.0e-8 from its default. The tolerance is 25 times
# that, and far below what a change to the training makes (the committed seed-1 run, another
# initialisation and minibatch order, is 1.1 away, relative).
CROSS_CPU_RTOL = 2e-6


def test_committed_results_are_reproduced(tmp_path):
    """Re-collect the committed Reacher main dataset and retrain the first 500 updates of two
    of the committed runs (the training up to an update does not depend on the cap): their
    validation errors at update 500 equal docs/results/reacher/runs.csv bit for bit where
    summary.json records the same platform as this one (cartan.harness.machine), and within
    CROSS_CPU_RTOL on another CPU. Sizes and parameter counts are always equal."""
    from cartan.harness import machine

    committed = json.loads((ROOT / "docs/results/reacher/summary.json").read_text())
    ds = committed["dataset"]
    data = tmp_path / "reacher.npz"
    assert cli.main(["collect", "reacher", "-n", str(ds["transitions"]), "--policy", ds["source"],
                     "--seed", str(ds["seed"]), "-o", str(data), "-q"]) == 0
    out = tmp_path / "out"
    assert cli.main(["experiment", "reacher", "--dataset", str(data), "--seeds", "1",
                     "--depths", "1", "--arms", "baseline,symmetric", "--updates", "500",
                     "--eval-every", str(committed["config"]["train"]["eval_every"]),
                     "--fractions", "none", "--out", str(out), "-q"]) == 0
    mine = _rows(out / "runs.csv", lambda r: r["update"] == "500")
    theirs = _rows(ROOT / "docs/results/reacher/runs.csv",
                   lambda r: (r["update"], r["depth"], r["seed"], r["fraction"], r["source"],
                              r["data_seed"]) == ("500", "1", "0", "1.0", ds["source"],
                                                  str(ds["seed"])))
    here = json.loads((out / "summary.json").read_text())["platform"]
    exact = machine.same_arithmetic(committed.get("platform"), here)
    assert {r["arm"] for r in mine} == {"baseline", "symmetric"}
    for r in mine:
        t = next(t for t in theirs if t["arm"] == r["arm"])
        assert (r["n_train"], r["parameters"]) == (t["n_train"], t["parameters"]), r["arm"]
        if exact:
            assert r["val_error"] == t["val_error"], r["arm"]
        else:
            assert float(r["val_error"]) == pytest.approx(float(t["val_error"]),
                                                          rel=CROSS_CPU_RTOL, abs=0), r["arm"]


def test_summary_records_the_platform_and_only_the_same_platform_counts_as_same(quick_run):
    """summary.json's platform names the CPU, torch's capability, numpy's SIMD targets, the
    versions and the threads; two records describe the same arithmetic only when all that
    agrees (one other CPU model, capability, library version or steering variable, or a
    record missing, and bit identity is not expected)."""
    import copy

    import numpy as np
    import torch

    from cartan.harness import machine

    code, out, tmp = quick_run
    p = json.loads((out / "summary.json").read_text())["platform"]
    assert p["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert p["versions"]["torch"] == torch.__version__ and p["versions"]["numpy"] == np.__version__
    assert {"mujoco", "gymnasium"} <= {k for k, v in p["versions"].items() if v}
    assert p["cpu"]["model"] and p["threads"]["torch"] == 1 and p["cpu_count"] >= 1
    assert "- platform: " in (out / "results.md").read_text()
    assert machine.same_arithmetic(p, copy.deepcopy(p))
    assert machine.same_arithmetic(p, machine.describe(threads_per_run=1))  # this process
    for change in (lambda q: q["cpu"].update(model="Intel(R) Xeon(R) Platinum 8375C"),
                   lambda q: q["cpu"].update(isa=q["cpu"]["isa"][:-1]),
                   lambda q: q.update(torch_cpu_capability="AVX2"),
                   lambda q: q.update(numpy_simd=["X86_V3"]),
                   lambda q: q["versions"].update(torch="2.14.0+cpu"),
                   lambda q: q["threads"].update(torch=2),
                   lambda q: q["environment"].update(MKL_CBWR="COMPATIBLE")):
        other = copy.deepcopy(p)
        change(other)
        assert not machine.same_arithmetic(p, other), other
    other = copy.deepcopy(p)
    other["environment"]["OMP_NUM_THREADS"] = "7"  # the runs set torch's threads themselves
    assert machine.same_arithmetic(p, other)
    assert not machine.same_arithmetic(None, p) and not machine.same_arithmetic({}, {})


def test_committed_summaries_hold_no_absolute_paths():
    def strings(v):
        if isinstance(v, dict):
            for x in v.values():
                yield from strings(x)
        elif isinstance(v, list):
            for x in v:
                yield from strings(x)
        elif isinstance(v, str):
            yield v

    files = sorted((ROOT / "docs/results").glob("*/summary.json"))
    assert files
    for f in files:
        bad = [s for s in strings(json.loads(f.read_text())) if s.startswith(("/", "~"))]
        assert not bad, (f, bad)


def test_quick_runs_default_to_the_ignored_runs_folder(tmp_path, monkeypatch):
    from cartan.harness.config import default_out_dir

    assert default_out_dir("reacher", quick=True) == Path("runs/reacher-quick")
    assert default_out_dir("reacher", quick=False) == Path("docs/results/reacher")
    assert default_out_dir("gym:Ant-v5", quick=False) == Path("runs/gym_Ant-v5")
    ignored = subprocess.run(["git", "check-ignore", "-q", "runs/reacher-quick/results.md"],
                             cwd=ROOT).returncode
    assert ignored == 0, "runs/ is not ignored by git"


# ------------------------------------------------------------------ SIGTERM


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("command", ["collect", "experiment"])
def test_sigterm_with_workers_exits_cleanly(command, tmp_path):
    if command == "collect":
        argv = ["collect", "reacher", "-n", "500000", "--workers", "2",
                "-o", str(tmp_path / "out" / "d.npz"), "-q"]
    else:
        assert cli.main(["collect", "reacher", "-n", "2000", "-o", str(tmp_path / "d.npz"),
                         "-q"]) == 0
        argv = ["experiment", "reacher", "--dataset", str(tmp_path / "d.npz"), "--updates",
                "100000", "--workers", "2", "--seeds", "1", "--depths", "1", "--fractions",
                "none", "--out", str(tmp_path / "out"), "-q"]
    proc = subprocess.Popen([sys.executable, str(ROOT / "cli.py")] + argv, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: len(_children(proc.pid)) >= 2 or proc.poll() is not None)  # the workers
    time.sleep(1.0)  # let them start working (any moment after they exist will do)
    workers = _children(proc.pid)
    assert len(workers) >= 2 and proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["cartan: terminated"], err
    assert wait_until(lambda: not [w for w in workers if _alive(w)]), \
        "worker processes outlived the command"
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*"))
    assert not list(tmp_path.glob("**/*.tmp"))


# ------------------------------------------------------------------ bad experiment input


@pytest.fixture(scope="module")
def parking_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("pdata") / "parking.npz"
    assert cli.main(["collect", "parking", "-n", "120", "-o", str(path), "-q"]) == 0
    return path


@pytest.mark.parametrize("argv, expected", [
    (["reacher", "--dataset", "{parking}"], r"holds 'parking' data, not 'reacher'"),
    (["reacher", "--out", "{file}"], r"cannot write .*: .* is not a folder"),
    (["reacher", "--spec", "specs/half_cheetah.yaml"], r"--spec and --env-kwargs are for gym:<ID>"),
    (["gym:HalfCheetah-v5"], r"needs a spec"),
    (["mars"], r"unknown environment 'mars'.*gym:<ID>"),
    (["reacher", "--depths", "1", "--arms-typo"], None),
    (["reacher", "--fractions", "0"], None),
    (["reacher", "--lr", "-1"], None),
    (["reacher", "--env-kwargs", "{{oops"], None),
], ids=["other-env-dataset", "out-is-a-file", "spec-on-shipped-env", "gym-without-spec",
        "unknown-env", "unknown-option", "zero-fraction", "negative-lr", "kwargs-not-json"])
def test_bad_experiment_input_exits_2_with_one_message(argv, expected, parking_data, tmp_path,
                                                       capsys):
    afile = tmp_path / "a_file"
    afile.write_text("x")
    argv = [a.format(parking=parking_data, file=afile) for a in argv]
    try:
        code = cli.main(["experiment"] + argv + ["--quick", "-q", "--data-dir", str(tmp_path / "d")]
                        + ([] if "--out" in argv else ["--out", str(tmp_path / "o")]))
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err
    if expected is None:
        assert "error: argument" in err or "unrecognized arguments" in err, err
    else:
        assert len(err.splitlines()) == 1 and re.search(expected, err), err
    assert not (tmp_path / "o").exists() and afile.read_text() == "x"


@pytest.mark.parametrize("argv, flush", [([], False), (["--flush-denormals"], True)])
def test_flush_denormals_is_off_unless_asked(argv, flush):
    import argparse

    from cartan.harness import commands

    parser = argparse.ArgumentParser()
    commands.add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["experiment", "reacher", "--quick", *argv])
    config, _ = commands.experiment_config(args)
    assert config.train.flush_denormals is flush
