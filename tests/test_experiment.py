"""End to end: ``cartan experiment`` through the CLI into temporary folders: the quick grid, the
configuration, determinism over worker counts, saved weights, the committed results reproduced
bit for bit, and SIGTERM with workers."""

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

import pytest

import cartan
import cartan.nn
import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("experiment")
    out = tmp / "results"
    code = cli.main(["experiment", "reacher", "--quick", "--out", str(out),
                     "--data-dir", str(tmp / "data"), "-q"])
    return code, out, tmp


def test_quick_experiment_writes_results(quick_run):
    code, out, tmp = quick_run
    assert code == 0
    for name in ("runs.csv", "learning_curves.png", "results.md", "data_efficiency.csv",
                 "data_efficiency.png", "data_efficiency.md", "summary.json"):
        assert (out / name).is_file(), name
    for png in ("learning_curves.png", "data_efficiency.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((tmp / "data").glob("reacher_*.npz")), "dataset not cached under --data-dir"

    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    arms = {r["arm"] for r in rows}
    assert arms == {"baseline", "symmetric"}
    for arm in arms:
        errs = [float(r["test_error"]) for r in rows if r["arm"] == arm]
        assert errs and all(math.isfinite(e) and e > 0 for e in errs)
    # every run has its update-0 evaluation and its final one
    updates = {int(r["update"]) for r in rows}
    assert 0 in updates and max(updates) >= 100

    md = (out / "results.md").read_text()
    table = md.split("## Final test error")[1].split("##")[0]
    body = [ln for ln in table.splitlines() if re.match(r"\| \d+ \|", ln)]
    assert body, table
    for line in body:
        cells = [c.strip() for c in line.strip("|").split("|")]
        base, sym, ratio = cells[1], cells[2], cells[3]
        for cell in (base, sym):
            mean, std = (float(v) for v in cell.split("±"))
            assert math.isfinite(mean) and mean > 0 and math.isfinite(std)
        assert 0 < float(ratio) < 100
    equiv = md.split("## Equivariance error")[1].split("##")[0]
    sym_line = next(ln for ln in equiv.splitlines() if ln.startswith("| symmetric"))
    sym_mean = float(sym_line.split("|")[2].split(",")[0])
    assert sym_mean < 1e-9  # exact equivariance, float64

    with open(out / "data_efficiency.csv") as fh:
        eff = list(csv.DictReader(fh))
    assert {r["arm"] for r in eff} == {"baseline", "symmetric"}
    assert all(math.isfinite(float(r["final_error"])) for r in eff)
    assert len({r["fraction"] for r in eff}) >= 2


def test_quick_experiment_reuses_cached_data(quick_run, tmp_path):
    code, out, tmp = quick_run
    out2 = tmp_path / "again"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(out2), "--data-dir",
                     str(tmp / "data"), "--depths", "1", "--fractions", "none", "-q"]) == 0
    assert "(reused)" in (out2 / "results.md").read_text()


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
    assert full.train == TrainConfig() and (full.train.lr, full.train.weight_decay) == (3e-4, 1e-4)
    assert (full.width, full.transitions, full.seeds, full.depths) == (128, 50_000, 4, (1, 2, 3))
    assert full.arms == ("baseline", "symmetric", "joint") and full.policy == "goal"
    assert len(full.runs()) == 60 and len(ExperimentConfig.for_env("reacher").runs()) == 40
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
    with pytest.raises(dataclasses.FrozenInstanceError):
        full.seeds = 1  # type: ignore[misc]


def _rows(path, key=lambda r: True):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(fh) if key(r)]


def test_results_do_not_depend_on_the_worker_count(quick_run, tmp_path):
    """Two workers, a sub-grid: every run equals the same run of the one-worker quick grid."""
    code, out, tmp = quick_run
    two = tmp_path / "two"
    assert cli.main(["experiment", "reacher", "--quick", "--out", str(two), "--data-dir",
                     str(tmp / "data"), "--depths", "1", "--fractions", "none",
                     "--workers", "2", "-q"]) == 0
    mine = _rows(two / "runs.csv")
    assert mine and mine == _rows(out / "runs.csv", lambda r: r["depth"] == "1"
                                  and r["fraction"] == "1.0")


def test_summary_records_the_configuration_and_saved_models_are_the_trained_ones(quick_run):
    import torch

    from cartan.harness.data import load, split_by_episode
    from cartan.harness.train import observation_error

    code, out, tmp = quick_run
    summary = json.loads((out / "summary.json").read_text())
    cfg = summary["config"]
    assert cfg["train"] == {"updates": 200, "batch_size": 256, "lr": 3e-4,
                            "weight_decay": 1e-4, "eval_every": 50}
    assert (cfg["env"], cfg["width"], cfg["seeds"], cfg["depths"]) == ("reacher", 64, 2, [1, 2])
    assert (cfg["test_fraction"], cfg["split_seed"], cfg["transitions"]) == (0.2, 0, 2000)
    assert summary["frames"]["symmetric"]["spec"] == "specs/reacher.yaml"

    data = load(tmp / "data" / "reacher_goal_2000_seed0.npz")
    _, test = split_by_episode(data, cfg["test_fraction"], cfg["split_seed"])
    assert len(summary["runs"]) == 12
    for run in summary["runs"]:
        arm = run["spec"]["arm"]
        frame = cfg["frames"].get(arm)
        model = cartan.nn.load(out / run["model"], frame=str(ROOT / frame) if frame else None)
        assert run["model"].startswith("models/") and run["spec"]["train"] == cfg["train"]
        with torch.no_grad():
            err = observation_error(model, data.x[test], data.u[test], data.x_next[test])
        assert err == run["final"], run["label"]


def test_committed_results_are_reproduced_bit_for_bit(tmp_path):
    """Re-collect the committed Reacher dataset and retrain the first 500 updates of two of the
    committed runs: their test errors at update 500 equal docs/results/reacher/runs.csv."""
    committed = json.loads((ROOT / "docs/results/reacher/summary.json").read_text())
    ds = committed["dataset"]
    data = tmp_path / "reacher.npz"
    assert cli.main(["collect", "reacher", "-n", str(ds["transitions"]), "--policy", ds["policy"],
                     "--seed", str(ds["seed"]), "-o", str(data), "-q"]) == 0
    out = tmp_path / "out"
    assert cli.main(["experiment", "reacher", "--dataset", str(data), "--seeds", "1",
                     "--depths", "1", "--updates", "500", "--eval-every", "500",
                     "--fractions", "none", "--out", str(out), "-q"]) == 0
    mine = _rows(out / "runs.csv", lambda r: r["update"] == "500")
    theirs = _rows(ROOT / "docs/results/reacher/runs.csv",
                   lambda r: (r["update"], r["depth"], r["seed"], r["fraction"]) == ("500", "1", "0", "1.0"))
    assert {r["arm"] for r in mine} == {"baseline", "symmetric"}
    for r in mine:
        t = next(t for t in theirs if t["arm"] == r["arm"])
        assert (r["test_error"], r["n_train"], r["parameters"]) == (
            t["test_error"], t["n_train"], t["parameters"]), r["arm"]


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
    deadline = time.time() + 60
    while len(_children(proc.pid)) < 2 and time.time() < deadline:  # the two workers
        time.sleep(0.2)
    time.sleep(1.0)  # let them start working
    workers = _children(proc.pid)
    assert len(workers) >= 2 and proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["cartan: terminated"], err
    time.sleep(0.5)
    assert not [w for w in workers if _alive(w)], "worker processes outlived the command"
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
