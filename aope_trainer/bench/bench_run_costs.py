"""What a training run does beside collection and the update, timed on a run's latest state: the copy of the
resume state each iteration, a `latest` checkpoint, a log row with and without TensorBoard, the sync before each
`latest`, and a held-out evaluation.

    python -m aope_trainer.bench.bench_run_costs --run RUN [--repeats 9] [--json OUT]

RUN is a run directory (train.sh --out), left as it is: the timings use a copy. Each figure is the median and the
minimum of --repeats calls, in milliseconds of wall time (the evaluation: 3 calls); they hold only when nothing
else runs (say what did, beside a figure).
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aope_interfaces_py.cli import command_main, option
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.provenance import provenance
from aope_trainer.train.log import RunLog, read_log
from aope_trainer.train.run import TrainConfig, Trainer

__all__ = ["RunCostsConfig", "main", "run_costs"]


@dataclass(frozen=True)
class RunCostsConfig:
    run: str = option(help="a run directory (train.sh --out): its latest state is timed, in a copy")
    repeats: int = option(9, help="calls per figure (the evaluation: 3)")
    json: str | None = option(None, help="write the figures to this JSON file")

    def __post_init__(self) -> None:
        if not (Path(self.run) / "run.json").is_file():
            raise ValueError(f"--run {self.run}: not a run directory (no run.json)")
        if self.repeats < 1:
            raise ValueError(f"--repeats must be >= 1, got {self.repeats}")


def _ms(call: Callable[[], object], repeats: int) -> dict[str, float]:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        call()
        times.append(time.perf_counter() - started)
    return {"median_ms": statistics.median(times) * 1e3, "min_ms": min(times) * 1e3}


def run_costs(run: Path, repeats: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench_run_costs_") as scratch:
        copy = Path(scratch) / "run"
        shutil.copytree(run, copy, ignore=shutil.ignore_patterns("bags", "tb"))
        ran = json.loads((copy / "run.json").read_text(encoding="utf-8"))["config"]
        config = TrainConfig(framework=ran["framework"], orders=ran["orders"], preset=ran["preset"], lam=ran["lam"],
                             seed=ran["seed"], iterations=ran["iterations"], out=str(copy), resume=True,
                             eval_every=ran["eval_every"], eval_episodes=ran["eval_episodes"], no_progress=True)
        trainer = Trainer(config, config.load_orders(), "bench_run_costs")
        checkpoints, iteration = trainer.checkpoints, trainer.first_iteration - 1
        snapshot = checkpoints.snapshot(trainer.learner, iteration, trainer.best)
        figures = {
            "iteration": iteration,
            "snapshot": _ms(lambda: checkpoints.snapshot(trainer.learner, iteration, trainer.best), repeats),
            "latest": _ms(lambda: checkpoints.save(snapshot, periodic=False, is_best=False, latest=True), repeats),
        }
        row = {name: (None if cell == "" else float(cell)) for name, cell in read_log(copy / "log.csv")[-1].items()}
        for tensorboard in (False, True):
            log = RunLog(Path(scratch) / f"log_{tensorboard}", tensorboard=tensorboard)
            log.path.parent.mkdir()
            steps = iter(range(1, 1 << 30))

            def write() -> None:
                log.write({**row, "iteration": next(steps)})

            write()  # the header (and TensorBoard's writer)
            figures[f"log_row{'_tensorboard' if tensorboard else ''}"] = _ms(write, repeats)
            figures[f"log_sync{'_tensorboard' if tensorboard else ''}"] = _ms(log.sync, repeats)
            log.close()
        figures["evaluation"] = {**_ms(trainer.evaluate, 3), "episodes": config.eval_episodes}
        return figures


def _run(config: RunCostsConfig, argv: list[str]) -> int:
    figures = run_costs(Path(config.run), config.repeats)
    for name, value in figures.items():
        if isinstance(value, dict):
            print(f"{name:<22} {value['median_ms']:>10.2f} ms (min {value['min_ms']:.2f})")
    if config.json:
        write_json_atomic(config.json, {**figures, **provenance("aope_trainer.bench.bench_run_costs", argv)})
    return 0


main = command_main(RunCostsConfig, "bench_run_costs", __doc__, _run)


if __name__ == "__main__":
    sys.exit(main())
