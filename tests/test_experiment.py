"""End to end: ``cartan experiment reacher --quick`` through the CLI into a temporary folder."""

from __future__ import annotations

import csv
import math
import re

import pytest

import cli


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
