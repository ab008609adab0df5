"""plot_training.sh RUN... : learning curves of training runs as PNG files (from each RUN/log.csv).

    python -m aope_trainer.evaluation.plot_training runs/cdsc-lm-s1 runs/illr-lm-s1 --out plots/

writes `makespan.png` (mean makespan of the collected episodes per iteration, one line per run, with the held-out
evaluation as markers where the run has them; like the paper's Fig. 2a) and `explained_variance.png` (one panel
per agent with each run's explained variance of that agent's critic, like the paper's Fig. 2b/2c; CDSC's one shared
critic is drawn in every panel, dashed).
A run's label is its directory name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from aope_interfaces_py.agents import AGENT_NAMES
from aope_trainer.train.log import read_log

__all__ = ["main", "plot_runs"]

_SMOOTHING = 10
"""iterations of the running mean drawn over each raw curve"""


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray:
    return np.array([float(row[name]) if row.get(name, "") != "" else np.nan for row in rows])


def _smooth(values: np.ndarray) -> np.ndarray:
    window = min(_SMOOTHING, len(values))
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window - 1, values[0]), values])
    return np.convolve(padded, kernel, mode="valid")


def plot_runs(runs: list[Path], out: Path) -> list[Path]:
    """Write the two PNG files for the runs; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display here
    from matplotlib import pyplot as plt

    logs = {}
    for run in runs:
        path = run / "log.csv"
        if not path.is_file():
            raise ValueError(f"{path}: no log (is {run} a run directory of train.sh?)")
        rows = read_log(path)
        if not rows:
            raise ValueError(f"{path}: no iterations logged yet")
        logs[run.name] = rows
    out.mkdir(parents=True, exist_ok=True)

    figure, axis = plt.subplots(figsize=(8, 5))
    for label, rows in logs.items():
        iterations = _column(rows, "iteration")
        makespan = _column(rows, "makespan_mean_s")
        (line,) = axis.plot(iterations, _smooth(makespan), label=f"{label} (training episodes)")
        axis.plot(iterations, makespan, color=line.get_color(), alpha=0.25, linewidth=0.8)
        evaluated = _column(rows, "eval_makespan_mean_s")
        if np.isfinite(evaluated).any():
            axis.plot(iterations, evaluated, "o", color=line.get_color(), markersize=3,
                      label=f"{label} (held-out evaluation)")
    axis.set_xlabel("iteration (64 episodes each in the paper preset)")
    axis.set_ylabel("makespan T_c [s]")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    makespan_png = out / "makespan.png"
    figure.tight_layout()
    figure.savefig(makespan_png, dpi=120)
    plt.close(figure)

    figure, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for axis, agent in zip(axes.flat, AGENT_NAMES, strict=True):
        for label, rows in logs.items():
            own, shared = f"{agent}_explained_variance", "critic_explained_variance"
            if own in rows[0] or shared in rows[0]:
                values = _column(rows, own if own in rows[0] else shared)
                axis.plot(_column(rows, "iteration"), _smooth(values), "-" if own in rows[0] else "--",
                          label=label if own in rows[0] else f"{label} (shared critic)")
        axis.set_title(agent)
        axis.set_ylim(-1.0, 1.05)
        axis.grid(alpha=0.3)
    for axis in axes[1]:
        axis.set_xlabel("iteration")
    for axis in axes[:, 0]:
        axis.set_ylabel("explained variance")
    axes[0, 0].legend(fontsize=8)
    variance_png = out / "explained_variance.png"
    figure.tight_layout()
    figure.savefig(variance_png, dpi=120)
    plt.close(figure)
    return [makespan_png, variance_png]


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
