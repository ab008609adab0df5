"""plot_training.sh: the learning-curve figures say what they draw (episodes per iteration, trailing means)."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from aope_interfaces_py.agents import AGENT_NAMES
from aope_trainer.evaluation.plot_training import SMOOTHING, learning_curve_figures, trailing_mean
from aope_trainer.train.log import read_log

ROOT = Path(__file__).resolve().parents[1]


def test_the_trailing_mean_averages_only_the_values_there_are() -> None:
    values = np.array([0.07, 0.5, np.nan, 0.9] + [1.0] * 12)
    smoothed = trailing_mean(values)
    assert smoothed[:4] == pytest.approx([0.07, 0.285, 0.285, (0.07 + 0.5 + 0.9) / 3])
    assert smoothed[SMOOTHING + 3] == pytest.approx(1.0)  # the window has left the first values behind
    assert np.isnan(trailing_mean(np.array([np.nan, np.nan]))).all()


def _tiny_run(run: Path, framework: str, episodes: int = 4, iterations: int = 12) -> None:
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"config": {"framework": framework}}))
    columns = ["iteration", "episodes", "makespan_mean_s", "eval_makespan_mean_s"] + [
        f"{agent}_explained_variance" for agent in AGENT_NAMES]
    with open(run / "log.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        for i in range(1, iterations + 1):
            writer.writerow({"iteration": i, "episodes": episodes, "makespan_mean_s": 4000 - 10 * i,
                             "eval_makespan_mean_s": 3900 - 10 * i if i % 5 == 0 else "",
                             **{f"{agent}_explained_variance": (0.07 if i == 1 else -0.5) for agent in AGENT_NAMES}})


def test_the_figures_name_the_runs_episodes_and_draw_unpadded_means(tmp_path: Path) -> None:
    _tiny_run(tmp_path / "cdsc-tiny", "cdsc")
    _tiny_run(tmp_path / "illr-tiny", "illr")
    out = tmp_path / "plots"
    done = subprocess.run(["bash", str(ROOT / "scripts/plot_training.sh"), str(tmp_path / "cdsc-tiny"),
                           str(tmp_path / "illr-tiny"), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["explained_variance.png", "makespan.png"]

    logs = {name: read_log(tmp_path / name / "log.csv") for name in ("cdsc-tiny", "illr-tiny")}
    makespan, variance = learning_curve_figures(logs, {"cdsc-tiny": "cdsc", "illr-tiny": "illr"})
    assert makespan.axes[0].get_xlabel() == "iteration (4 episodes each)"  # not the paper preset's 64
    held_out = [line for line in makespan.axes[0].lines if "held-out" in line.get_label()]
    assert [list(line.get_xdata()) for line in held_out] == [[5.0, 10.0]] * 2
    fr = variance.axes[0]
    assert fr.get_title() == "FR"
    shared, own = fr.lines
    assert shared.get_label() == "cdsc-tiny (shared critic)" and own.get_label() == "illr-tiny"
    # the first point is the first logged value, the second the mean of two: no padding with the first value
    assert list(own.get_ydata()[:3]) == pytest.approx([0.07, (0.07 - 0.5) / 2, (0.07 - 1.0) / 3])
    assert "trailing mean" in variance._suptitle.get_text()
    (tmp_path / "cdsc-tiny" / "log.csv").write_text((tmp_path / "cdsc-tiny" / "log.csv").read_text()
                                                    .replace(",4,", ",64,", 1))
    mixed = {"cdsc-tiny": read_log(tmp_path / "cdsc-tiny" / "log.csv"), "illr-tiny": logs["illr-tiny"]}
    assert learning_curve_figures(mixed, {})[0].axes[0].get_xlabel() == "iteration"
