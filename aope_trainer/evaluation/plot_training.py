"""plot_training.sh RUN... : learning curves of training runs as PNG files (from each RUN/log.csv).

    python -m aope_trainer.evaluation.plot_training runs/cdsc-lm-s1 runs/illr-lm-s1 --out plots/

writes, for the runs given (one order set at a time, to compare frameworks as the paper does):
- `makespan.png`, like the paper's Fig. 2b: per run the held-out evaluation's mean makespan (markers and line,
  where the run evaluates) and the mean makespan of the collected training episodes (its trailing mean, and the
  raw values faint);
- `explained_variance.png`, like the paper's Fig. 2c: one panel per agent, per run the explained variance of the
  critic that values that agent's transitions (for CDSC the one shared critic, on that agent's transitions).
Every smoothed curve is a trailing mean over the last `SMOOTHING` logged iterations; the first iterations average
the fewer values there are (no padding). A run's label is its directory name.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.learned.frameworks import FRAMEWORKS, framework_spec
from aope_interfaces_py.agents import AGENT_NAMES
from aope_trainer.train.log import read_log

__all__ = ["SMOOTHING", "learning_curve_figures", "main", "plot_runs", "trailing_mean"]

SMOOTHING = 10
"""iterations of the trailing mean drawn over each raw curve"""


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray:
    return np.array([float(row[name]) if row.get(name, "") != "" else np.nan for row in rows])


def trailing_mean(values: np.ndarray, window: int = SMOOTHING) -> np.ndarray:
    """Mean of the finite values among each point and the window − 1 before it (NaN where there is none)."""
    finite = np.isfinite(values)
    sums = np.concatenate([[0.0], np.cumsum(np.where(finite, values, 0.0))])
    counts = np.concatenate([[0], np.cumsum(finite)])
    ends = np.arange(1, len(values) + 1)
    starts = np.maximum(ends - window, 0)
    n = counts[ends] - counts[starts]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (sums[ends] - sums[starts]) / n, np.nan)


def _framework(run: Path) -> str | None:
    """The run's framework from its run.json (None for a log without one)."""
    try:
        return json.loads((run / "run.json").read_text(encoding="utf-8"))["config"]["framework"]
    except (OSError, ValueError, KeyError):
        return None


def _iteration_label(logs: dict[str, list[dict[str, str]]]) -> str:
    episodes = {row["episodes"] for rows in logs.values() for row in rows}
    return f"iteration ({episodes.pop()} episodes each)" if len(episodes) == 1 else "iteration"


def learning_curve_figures(logs: dict[str, list[dict[str, str]]], frameworks: dict[str, str | None]
                           ) -> tuple[Any, Any]:
    """The makespan figure and the explained-variance figure of the runs' logs (label → rows)."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display here
    from matplotlib import pyplot as plt

    makespan_figure, axis = plt.subplots(figsize=(8, 5))
    for label, rows in logs.items():
        iterations = _column(rows, "iteration")
        makespan = _column(rows, "makespan_mean_s")
        evaluated = _column(rows, "eval_makespan_mean_s")
        (line,) = axis.plot(iterations, trailing_mean(makespan), linewidth=0.9, alpha=0.6,
                            label=f"{label} (training episodes, {SMOOTHING}-iteration trailing mean)")
        axis.plot(iterations, makespan, color=line.get_color(), alpha=0.15, linewidth=0.6)
        held_out = np.isfinite(evaluated)
        if held_out.any():
            axis.plot(iterations[held_out], evaluated[held_out], "o-", color=line.get_color(), markersize=2.5,
                      linewidth=1.2, label=f"{label} (held-out evaluation)")
    axis.set_xlabel(_iteration_label(logs))
    axis.set_ylabel("makespan T_c [s]")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    makespan_figure.tight_layout()

    variance_figure, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for axis, agent in zip(axes.flat, AGENT_NAMES, strict=True):
        for label, rows in logs.items():
            column = f"{agent}_explained_variance"
            if column in rows[0]:
                framework = frameworks.get(label)
                shared_critic = framework in FRAMEWORKS and framework_spec(framework).shared_critic
                shared = " (shared critic)" if shared_critic else ""
                axis.plot(_column(rows, "iteration"), trailing_mean(_column(rows, column)), label=label + shared)
        axis.set_title(agent)
        axis.set_ylim(-1.0, 1.05)
        axis.grid(alpha=0.3)
    for axis in axes[1]:
        axis.set_xlabel(_iteration_label(logs))
    for axis in axes[:, 0]:
        axis.set_ylabel("explained variance")
    axes[0, 0].legend(fontsize=8)
    variance_figure.suptitle(f"explained variance of each agent's critic, {SMOOTHING}-iteration trailing mean "
                             "(last minibatch of each update)", fontsize=10)
    variance_figure.tight_layout()
    return makespan_figure, variance_figure


def plot_runs(runs: list[Path], out: Path) -> list[Path]:
    """Write the two PNG files for the runs; returns their paths."""
    logs = {}
    for run in runs:
        path = run / "log.csv"
        if not path.is_file():
            raise ValueError(f"{path}: no log (is {run} a run directory of train.sh?)")
        rows = read_log(path)
        if not rows:
            raise ValueError(f"{path}: no iterations logged yet")
        logs[run.name] = rows
    figures = learning_curve_figures(logs, {run.name: _framework(run) for run in runs})
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "makespan.png", out / "explained_variance.png"]
    from matplotlib import pyplot as plt

    for figure, path in zip(figures, written, strict=True):
        figure.savefig(path, dpi=120)
        plt.close(figure)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="plot_training.sh", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of train.sh")
    parser.add_argument("--out", type=Path, default=Path("plots"), help="directory of the PNG files")
    args = parser.parse_args(argv)
    try:
        written = plot_runs(args.runs, args.out)
    except (ValueError, KeyError) as error:
        print(f"plot_training: {error}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
