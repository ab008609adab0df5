"""bench_update: the time of one PPO update per framework on a realistic iteration (issue 12 item 6).

    python -m aope_trainer.bench.bench_update [--orders LM] [--episodes 64] [--repeats 5] [--json out.json]

The iteration's data: `episodes` episodes collected once with the random policy by the headless collector into a
temporary bag and read back with read_dataset. Per framework, a learner (paper preset, seed 1) takes one warm-up
update, then `repeats` timed updates (the median is reported: update_s) on the same data, and a fresh learner takes
one update with the plain reference implementation (reference_s). Learner.update is timed whole: critic values,
returns and advantages, and the PPO steps.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from aope_agents.policies.registry import resolve
from aope_interfaces_py.provenance import provenance
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.cli import command_main, option
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import Dataset, read_dataset
from aope_trainer.ppo.config import FRAMEWORKS, make_config
from aope_trainer.ppo.learner import Learner

__all__ = ["BenchUpdateConfig", "main", "time_updates"]


@dataclass(frozen=True)
class BenchUpdateConfig:
    orders: str = option("LM", help="order set of the collected episodes")
    episodes: int = option(64, help="episodes of the timed iteration")
    frameworks: str = option(",".join(FRAMEWORKS), help="comma-separated frameworks to time")
    repeats: int = option(5, help="timed updates after the warm-up; the median is reported")
    reference: bool = option(False, help="also time the plain reference implementation once per framework")
    json: str | None = option(None, help="write the rows to this JSON file")

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.repeats < 1:
            raise ValueError(f"--episodes and --repeats must be >= 1, got {self.episodes} and {self.repeats}")
        for name in self.frameworks.split(","):
            make_config(name)


def time_updates(framework: str, dims: Dimensions, data: Dataset, repeats: int, reference: bool) -> dict[str, Any]:
    """One warm-up and `repeats` timed fast updates (and optionally one reference update) of a fresh learner."""
    config = make_config(framework, "paper")
    learner = Learner(framework, dims, config, seed=1)
    learner.update(data)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        learner.update(data)
        times.append(time.perf_counter() - start)
    row: dict[str, Any] = {"framework": framework, "episodes": len(data.episodes),
                           "transitions": data.n_transitions, "update_s": statistics.median(times),
                           "update_s_all": times}
    if reference:
        start = time.perf_counter()
        Learner(framework, dims, config, seed=1).update(data, reference=True)
        row["reference_s"] = time.perf_counter() - start
    return row


def _run(config: BenchUpdateConfig, argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp, Collector(CollectorConfig(orders=config.orders)) as collector:
        collector.collect(resolve("random"), range(1, config.episodes + 1), Path(tmp) / "bag")
        data = read_dataset(Path(tmp) / "bag")
    dims = Dimensions(CollectorConfig(orders=config.orders).load_orders())
    rows = []
    print(f"{'framework':<9} {'transitions':>11} {'update_s':>9} {'reference_s':>11}")
    for framework in config.frameworks.split(","):
        row = {"orders": config.orders, **time_updates(framework, dims, data, config.repeats, config.reference)}
        reference = f"{row['reference_s']:11.3f}" if "reference_s" in row else f"{'-':>11}"
        print(f"{framework:<9} {row['transitions']:>11} {row['update_s']:9.3f} {reference}", flush=True)
        rows.append(row)
    if config.json:
        for row in rows:
            row["config"] = asdict(config)
            row.update(provenance("aope_trainer.bench.bench_update", argv))
            row["load_average"] = os.getloadavg()  # other processes share the two cores
        write_json_atomic(config.json, rows)
    return 0

main = command_main(BenchUpdateConfig, "bench_update", __doc__, _run)


if __name__ == "__main__":
    sys.exit(main())
