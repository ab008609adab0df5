"""bench_parallel_runs: do two training runs side by side finish sooner than one after the other (issue 15)?

    scripts/bench_parallel_runs.sh --runs illr:HM,cdsc-mc:LM --iterations 100 --json /tmp/parallel.json

It trains the two runs (`--preset`, default `paper`; seed 1; each in a new directory of its own under a temporary one) first one
after the other with `--workers 2` each, then both at once with `--workers 1` each, and prints each run's wall time,
the sequential and the side-by-side total and their ratio. Nothing else should run: pause every training run first.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.cli import command_main, option
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.provenance import REPO_ROOT, check_results_file, provenance
from aope_trainer.ppo.config import FRAMEWORKS


@dataclass(frozen=True, kw_only=True)
class BenchParallelConfig:
    runs: str = option("illr:HM,cdsc-mc:LM", help="the two runs, FRAMEWORK:ORDERS,FRAMEWORK:ORDERS")
    iterations: int = option(100, help="iterations of each run")
    preset: str = option("paper", help="hyper-parameter preset of both runs")
    json: str | None = option(None, help="write the figures to this JSON file")

    def __post_init__(self) -> None:
        runs = self.runs.split(",")
        if len(runs) != 2 or any(run.count(":") != 1 for run in runs):
            raise ValueError(f"--runs must name two runs FRAMEWORK:ORDERS,FRAMEWORK:ORDERS, got {self.runs!r}")
        unknown = [run for run in runs if run.split(":")[0] not in FRAMEWORKS]
        if unknown:
            raise ValueError(f"--runs: unknown framework in {', '.join(unknown)} (known: {', '.join(FRAMEWORKS)})")
        if self.iterations < 1:
            raise ValueError(f"--iterations must be >= 1, got {self.iterations}")
        check_results_file("--json", self.json)


def _start(run: str, config: BenchParallelConfig, workers: int, out: Path) -> subprocess.Popen[bytes]:
    framework, orders = run.split(":")
    command = [sys.executable, "-m", "aope_trainer.train", "--framework", framework, "--orders", orders, "--preset",
               config.preset, "--iterations", str(config.iterations), "--seed", "1", "--out", str(out), "--workers",
               str(workers), "--no-progress"]
    return subprocess.Popen(command, cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _finish(process: subprocess.Popen[bytes], run: str) -> None:
    _, stderr = process.communicate()
    if process.returncode != 0:
        raise RuntimeError(f"the run {run} failed (exit {process.returncode}): {stderr.decode()[-2000:]}")


def _timed(runs: list[str], config: BenchParallelConfig, workers: int, scratch: Path,
           together: bool) -> dict[str, float]:
    """Each run's wall seconds and the total (`together`: all started at once; else one after the other)."""
    seconds: dict[str, float] = {}
    started = time.perf_counter()
    if together:
        processes = [(run, _start(run, config, workers, scratch / f"together_{i}"), time.perf_counter())
                     for i, run in enumerate(runs)]
        for run, process, run_started in processes:
            _finish(process, run)
            seconds[run] = time.perf_counter() - run_started
    else:
        for i, run in enumerate(runs):
            run_started = time.perf_counter()
            _finish(_start(run, config, workers, scratch / f"alone_{i}"), run)
            seconds[run] = time.perf_counter() - run_started
    seconds["total"] = time.perf_counter() - started
    return seconds


def _run(config: BenchParallelConfig, argv: list[str]) -> int:
    made_by = provenance("aope_trainer.bench.bench_parallel_runs", argv)
    runs = config.runs.split(",")
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_parallel_") as scratch:
        sequential = _timed(runs, config, 2, Path(scratch), together=False)
        side_by_side = _timed(runs, config, 1, Path(scratch), together=True)
    figures: dict[str, Any] = {
        "sequential_s": sequential, "side_by_side_s": side_by_side,
        "side_by_side_over_sequential": side_by_side["total"] / sequential["total"],
        "load_average_start": load_start, "load_average_end": os.getloadavg(), "config": asdict(config),
    }
    for name, seconds in (("one after the other, 2 workers each", sequential), ("side by side, 1 worker each",
                                                                                 side_by_side)):
        runs_text = ", ".join(f"{run} {seconds[run]:.1f} s" for run in runs)
        print(f"{name:<36} {runs_text}; total {seconds['total']:.1f} s", flush=True)
    print(f"side by side / one after the other: {figures['side_by_side_over_sequential']:.3f}", flush=True)
    if config.json:
        write_json_atomic(config.json, {**figures, **made_by})
    return 0


main = command_main(BenchParallelConfig, "bench_parallel_runs.sh", __doc__, _run)


if __name__ == "__main__":
    raise SystemExit(main())
