"""Benchmark training iterations: seconds per iteration and its split, per framework and order set.

    python -m aope_trainer.bench.bench_train --json bench_train.json [--frameworks cdsc,illr] [--orders LM,HM]
        [--real-run 100]

Each row runs train.sh's own Trainer in a temporary run directory (preset `paper` by default: 64 episodes
collected headless with the current learned policies by --workers processes, written as a bag, read back, one
PPO update, log row and checkpoints, as a real run writes them) for --warmup + --iterations iterations and reports
the median of the timed ones: iteration_s (iter_s: the loop's wall time per iteration), collect_s, write_s,
read_s, update_s and the transitions per iteration, and iteration_mean_s. `--real-run N` then runs train.sh itself
for the row, in its own process and directory, as a paper run is started (`--eval-every 25 --eval-episodes 64
--no-progress`), for N iterations: real_iter_s is its iter_s averaged over iterations 2 … N (the first starts the
workers), real_ratio that over iteration_s (the goal: at most 1.15). The figures are wall time on this machine:
they hold only when nothing else runs (say what did, beside a figure).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.provenance import write_rows
from aope_interfaces_py.cli import command_main, option
from aope_trainer.train.learning import FRAMEWORKS
from aope_trainer.train.log import read_log
from aope_trainer.train.run import TrainConfig, Trainer

__all__ = ["BenchTrainConfig", "bench_row", "main"]

_SPLIT = ("collect_s", "write_s", "read_s", "update_s")


@dataclass(frozen=True)
class BenchTrainConfig:
    frameworks: str = option(",".join(FRAMEWORKS), help="comma-separated frameworks")
    orders: str = option("LM,HM", help="comma-separated order sets")
    preset: str = option("paper", help="hyper-parameter preset")
    iterations: int = option(5, help="timed iterations per row (the median is reported)")
    warmup: int = option(1, help="untimed iterations first")
    workers: int = option(2, help="collection worker processes")
    real_run: int = option(0, help="also run train.sh itself for N iterations per row (--eval-every 25"
                                   " --eval-episodes 64) and report its mean iter_s beside the benchmark's (0: no)")
    json: str | None = option(None, help="write the rows to this JSON file")

    def __post_init__(self) -> None:
        unknown = [name for name in self.frameworks.split(",") if name not in FRAMEWORKS]
        if unknown:
            raise ValueError(f"--frameworks: unknown {', '.join(unknown)} (known: {', '.join(FRAMEWORKS)})")
        if self.iterations < 1 or self.warmup < 0:
            raise ValueError(f"--iterations must be >= 1 and --warmup >= 0, got {self.iterations}, {self.warmup}")
        if self.real_run != 0 and self.real_run < 2:
            raise ValueError(f"--real-run must be 0 or >= 2 (its first iteration is not counted), got {self.real_run}")


def bench_row(framework: str, orders: str, config: BenchTrainConfig) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench_train_") as run_dir:
        train = TrainConfig(framework=framework, orders=orders, preset=config.preset,
                            iterations=config.warmup + config.iterations, out=str(Path(run_dir) / "run"),
                            workers=config.workers, no_progress=True)
        rows = []
        with Trainer(train, train.load_orders(), "bench") as trainer:
            for iteration in range(1, train.iterations + 1):
                rows.append(trainer.collect_and_update(iteration)[1])
    timed = rows[config.warmup:]
    row: dict[str, Any] = {"framework": framework, "orders": orders, "preset": config.preset,
                           "iteration_s": statistics.median(r["iter_s"] for r in timed)}
    row.update({name: statistics.median(r[name] for r in timed) for name in _SPLIT})
    row["transitions"] = int(statistics.median(r["transitions"] for r in timed))
    row["iteration_mean_s"] = statistics.mean(r["iter_s"] for r in timed)
    if config.real_run:
        row["real_iter_s"] = real_run_iter_s(framework, orders, config)
        row["real_ratio"] = row["real_iter_s"] / row["iteration_s"]
    return row


def real_run_iter_s(framework: str, orders: str, config: BenchTrainConfig) -> float:
    """train.sh's mean iter_s over iterations 2 … --real-run, run as a paper run is, in a temporary directory."""
    with tempfile.TemporaryDirectory(prefix="bench_train_real_") as run_dir:
        out = Path(run_dir) / "run"
        subprocess.run([sys.executable, "-m", "aope_trainer.train", "--framework", framework, "--orders", orders,
                        "--preset", config.preset, "--iterations", str(config.real_run), "--seed", "1", "--out",
                        str(out), "--workers", str(config.workers), "--eval-every", "25", "--eval-episodes", "64",
                        "--no-progress"], check=True, stdout=subprocess.DEVNULL)
        return statistics.mean(float(row["iter_s"]) for row in read_log(out / "log.csv")[1:])


def _run(config: BenchTrainConfig, argv: list[str]) -> int:
    real = f" {'real_iter_s':>11} {'real_ratio':>10}" if config.real_run else ""
    print(f"{'framework':<9} {'orders':<6} {'iteration_s':>11} " + " ".join(f"{n:>9}" for n in _SPLIT)
          + f" {'transitions':>11} {'mean_s':>7}" + real)
    rows = []
    for orders in config.orders.split(","):
        for framework in config.frameworks.split(","):
            row = bench_row(framework, orders, config)
            rows.append(row)
            print(f"{framework:<9} {orders:<6} {row['iteration_s']:>11.3f} "
                  + " ".join(f"{row[n]:>9.3f}" for n in _SPLIT) + f" {row['transitions']:>11}"
                  + f" {row['iteration_mean_s']:>7.3f}"
                  + (f" {row['real_iter_s']:>11.3f} {row['real_ratio']:>10.2f}" if config.real_run else ""),
                  flush=True)
    if config.json:
        write_rows(config.json, rows, "aope_trainer.bench.bench_train", argv)
    return 0

main = command_main(BenchTrainConfig, "bench_train.sh", __doc__, _run)


if __name__ == "__main__":
    sys.exit(main())
