"""paper_table.sh: the paper's makespan table beside ours, each of our cells read from its results file, and the
spread over training seeds where runs of several seeds are evaluated."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aope_interfaces_py.provenance import COMMITTED_RESULTS
from aope_trainer.evaluation.paper_table import PAPER, main, results_markdown, table_cells


def test_every_committed_result_has_its_cell_and_every_cell_its_file() -> None:
    cells = table_cells(COMMITTED_RESULTS)
    assert [(cell.row, cell.orders) for cell in cells] == [(row, o) for row in PAPER for o in ("LM", "HM")]
    for cell in cells:
        name = f"rule_sweep_{cell.orders}.json" if cell.row == "rule" else f"evaluate_{cell.row}_{cell.orders}.json"
        assert (cell.mean_s is not None) == (COMMITTED_RESULTS / name).is_file()
        if cell.mean_s is not None:
            data = json.loads((COMMITTED_RESULTS / name).read_text())
            assert cell.mean_s == data.get("mean_s", data.get("best_mean_s")) and cell.source == name
    cdsc_lm = next(cell for cell in cells if (cell.row, cell.orders) == ("cdsc", "LM"))
    assert (cdsc_lm.paper_mean_s, cdsc_lm.paper_std_s) == (2834.3, 69.4)
    assert cdsc_lm.change_pct == pytest.approx(100 * (cdsc_lm.mean_s / 2834.3 - 1))


def test_the_markdown_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "evaluate_illr_HM.json").write_text(json.dumps({"mean_s": 3400.0, "std_s": 100.0}))
    assert main(["--results", str(tmp_path), "--out", str(tmp_path / "table.md")]) == 0
    printed = capsys.readouterr().out
    assert printed == (tmp_path / "table.md").read_text()
    lines = printed.splitlines()
    assert len(lines) == 2 + len(PAPER)
    assert lines[4] == "| MARL: ILLR | not yet | 3278.2 ± 120.2 s | 3400.0 ± 100.0 s, +2.0 % | 3334.2 ± 103.9 s |"


def test_the_spread_over_training_seeds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seeds = {"first": 10001, "count": 192}
    for name, mean in (("evaluate_cdsc_LM.json", 2860.0), ("evaluate_cdsc_LM_seed2.json", 2900.0),
                       ("evaluate_cdsc_LM_seed3.json", 2880.0), ("evaluate_illr_HM.json", 3400.0)):
        (tmp_path / name).write_text(json.dumps({"mean_s": mean, "std_s": 70.0, "seeds": seeds}))
    assert main(["--results", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2 + len(PAPER):] == [
        "", "- MARL: CDSC (GAE) on LM, training seeds 1, 2, 3: 2860.0, 2900.0, 2880.0 s; over the seeds 2880.0 ± 20.0 s,"
        " +1.6 % on the paper's 2834.3 s"]
    (tmp_path / "evaluate_cdsc_LM_seed3.json").write_text(json.dumps({"mean_s": 2880.0, "seeds": {"first": 1}}))
    assert main(["--results", str(tmp_path)]) == 2
    assert (f"{tmp_path / 'evaluate_cdsc_LM_seed3.json'}: episode seeds {{'first': 1}}, but the table's "
            "evaluate_cdsc_LM.json has {'first': 10001, 'count': 192}") in capsys.readouterr().err
    (tmp_path / "evaluate_cdsc_LM_seed3.json").rename(tmp_path / "evaluate_cdsc_LM_seed1.json")
    assert main(["--results", str(tmp_path)]) == 2
    assert "evaluate_cdsc_LM_seed1.json: not evaluate_cdsc_LM_seed<N>.json with a training seed N ≥ 2" in (
        capsys.readouterr().err)


def test_a_broken_results_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "rule_sweep_LM.json").write_text(json.dumps({"mean_s": 1.0}))
    assert main(["--results", str(tmp_path)]) == 2
    assert f"{tmp_path / 'rule_sweep_LM.json'}: not a results file of rule (KeyError" in capsys.readouterr().err
    assert main(["--results", str(tmp_path / "missing")]) == 2


def test_the_readme_shows_the_table_of_the_committed_results() -> None:
    readme = (COMMITTED_RESULTS.parents[1] / "README.md").read_text(encoding="utf-8")
    assert results_markdown(COMMITTED_RESULTS) in readme  # regenerate it: scripts/paper_table.sh
