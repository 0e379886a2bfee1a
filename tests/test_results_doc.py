"""docs/results.md quotes the committed CSVs: its tables of the runs trained to convergence are
exactly what docs/results/compare_caps.py computes from the convergence.csv files, and that
script refuses two folders that disagree about the same run."""

from __future__ import annotations

import importlib.util
import json

import pytest

from conftest import ROOT

DOC = ROOT / "docs" / "results.md"
SCRIPT = ROOT / "docs" / "results" / "compare_caps.py"


def _script():
    spec = importlib.util.spec_from_file_location("compare_caps", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _envs_with_long_runs() -> list[str]:
    return sorted({p.parent.parent.name for p in (ROOT / "docs" / "results").glob("*/long_cap*/convergence.csv")})


def test_there_are_long_cap_runs():
    assert {"parking", "reacher"} <= set(_envs_with_long_runs())


@pytest.mark.parametrize("env", _envs_with_long_runs())
def test_results_md_tables_are_the_csvs(env):
    compare = _script()
    doc = DOC.read_text()
    main = compare.table(env)
    assert main.count("\n") >= 3
    assert main in doc, f"docs/results.md lacks the {env} main-dataset table of compare_caps.py"
    sources = compare.sources_table(env)
    if sources:
        assert sources in doc, f"docs/results.md lacks the {env} data-source table"
    assert compare.counts(env) in doc, f"docs/results.md lacks the {env} run counts"


def _row(**over):
    row = {"arm": "baseline", "depth": "1", "width": "64", "seed": "0", "fraction": "1.0",
           "source": "goal", "data_seed": "0", "main": "1", "test_error": "0.5", "best_update": "500",
           "stopped_update": "1000", "stop_reason": "patience", "budget_bound": "False"}
    row.update(over)
    return row


def test_a_run_in_two_folders_is_counted_once_and_must_agree():
    compare = _script()
    assert len(compare._unique([_row(), _row(), _row(seed="1")])) == 2
    with pytest.raises(SystemExit, match="differs between long-cap folders"):
        compare._unique([_row(), _row(test_error="0.6")])


def test_a_run_stopped_at_its_cap_is_replaced_by_its_continuation_under_a_higher_cap():
    compare = _script()
    at_cap = _row(test_error="0.5", stopped_update="1000", stop_reason="cap", budget_bound="True")
    continued = _row(test_error="0.4", stopped_update="1500")
    for order in ([at_cap, continued], [continued, at_cap]):
        (kept,) = compare._unique(order)
        assert kept is continued
    # a run that stopped by patience has nothing to continue: two answers are an error
    with pytest.raises(SystemExit, match="differs between long-cap folders"):
        compare._unique([_row(test_error="0.5"), _row(test_error="0.4", stopped_update="1500")])
    # nor does a shorter run replace one stopped at a higher cap
    with pytest.raises(SystemExit, match="differs between long-cap folders"):
        compare._unique([at_cap, _row(test_error="0.4", stopped_update="900")])


def test_cells_are_mean_sample_std_and_counts():
    compare = _script()
    cell = compare._cell([_row(test_error="1.0", budget_bound="True"),
                          _row(test_error="3.0", best_update="1500")])
    assert cell["mean"] == 2.0
    assert cell["std"] == pytest.approx(2 ** 0.5)  # sample std of (1, 3)
    assert cell["best"] == 1000 and cell["bound"] == 1 and cell["n"] == 2


@pytest.mark.parametrize("env", _envs_with_long_runs())
def test_long_runs_repeat_the_shorter_runs_curves_exactly(env):
    """Training does not depend on the cap: wherever two folders hold the same run, their
    validation errors and training losses agree at every update both recorded."""
    equal, compared = _script().shared_evaluations(env)
    assert compared > 100
    assert equal == compared


def test_shared_evaluations_counts_a_difference(tmp_path, monkeypatch):
    compare = _script()
    columns = tuple(k for k in compare.RUN_KEY if k != "main")  # main: from summary.json
    header = ",".join(columns + ("update", "val_error", "train_loss")) + "\n"

    def write(folder, rows, main_source="goal"):
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"dataset": {"source": main_source,
                                                                     "seed": 0}}))
        (folder / "runs.csv").write_text(header + "".join(
            f"baseline,1,64,0,1.0,goal,0,{u},{v},{t}\n" for u, v, t in rows))

    write(tmp_path / "toy", [(0, "0.5", "nan"), (500, "0.25", "0.3")])
    write(tmp_path / "toy" / "long_cap", [(0, "0.5", "nan"), (500, "0.25", "0.3"), (1000, "0.2", "0.2")])
    write(tmp_path / "toy" / "long_cap_other", [(0, "0.5", "nan"), (500, "0.26", "0.3")])
    monkeypatch.setattr(compare, "HERE", tmp_path)
    # default-long_cap: 2 shared, equal; default-other and long_cap-other: 2 shared, 1 equal each
    assert compare.shared_evaluations("toy") == (4, 6)
    # the same arm and seed on goal/0 in a folder whose main dataset is another: another run
    write(tmp_path / "toy" / "long_cap_random_main", [(0, "0.7", "nan")], main_source="random")
    assert compare.shared_evaluations("toy") == (4, 6)
