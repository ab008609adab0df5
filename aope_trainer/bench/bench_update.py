"""bench_update: the time of one PPO update per framework on a realistic iteration, against this machine's peak
(issues 12 item 6, 17 item 1).

    python -m aope_trainer.bench.bench_update [--orders LM] [--episodes 64] [--repeats 5] [--json out.json]

The machine's float32 peak first: a 2048³ torch matmul on 1 and on 2 intra-op threads (the best of 3, GFLOP/s).
The iteration's data: `episodes` episodes collected once with the random policy by the headless collector into a
temporary bag and read back with read_dataset. Per framework, a learner (paper preset, seed 1) takes one warm-up
update, then `repeats` timed updates (the median is reported: update_s) on the same data, and with --reference a
fresh learner takes one update with the plain reference implementation (reference_s). Learner.update is timed
whole: critic values, returns and advantages, and the PPO steps. The achieved rate is the PPO steps' products
(update.plan_flops: forward, weight gradients, input gradients of layers 2 and 3) over update_s, also given as a
share of the two-thread peak.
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

import numpy as np
import torch

from aope_agents.policies.registry import resolve
from aope_interfaces_py.provenance import write_rows
from aope_interfaces_py.cli import command_main, option
from aope_sim_node.sim.simulator import Dimensions
from aope_trainer.data.collector import Collector, CollectorConfig
from aope_trainer.data.dataset import Dataset, read_dataset
from aope_trainer.ppo.config import FRAMEWORKS, make_config
from aope_trainer.ppo.learner import Learner
from aope_trainer.ppo.update import draw_plan, plan_flops

__all__ = ["BenchUpdateConfig", "main", "matmul_peak", "time_updates"]

PEAK_SIZE = 2048
"""the peak's square float32 matmul"""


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


def matmul_peak(threads: int, size: int = PEAK_SIZE, repeats: int = 3) -> float:
    """GFLOP/s of a size³ float32 torch matmul on `threads` intra-op threads (the best of `repeats` after a warm-up)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.mm(a, b)
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous)
    return 2 * size**3 / best / 1e9


def time_updates(framework: str, dims: Dimensions, data: Dataset, repeats: int, reference: bool) -> dict[str, Any]:
    """One warm-up and `repeats` timed fast updates (and optionally one reference update) of a fresh learner, and
    the update's flops (the plan's shapes do not depend on the shuffles)."""
    config = make_config(framework, "paper")
    learner = Learner(framework, dims, config, seed=1)
    prepared = learner.prepare(data)[0]
    flops = plan_flops(prepared, draw_plan(prepared, config, np.random.default_rng(0)), config.hidden)
    learner.update(data)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        learner.update(data)
        times.append(time.perf_counter() - start)
    row: dict[str, Any] = {"framework": framework, "episodes": len(data.episodes),
                           "transitions": data.n_transitions, "update_s": statistics.median(times),
                           "update_s_all": times, "update_gflop": flops / 1e9,
                           "update_gflops_per_s": flops / 1e9 / statistics.median(times)}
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
    peak = {str(threads): matmul_peak(threads) for threads in (1, 2)}
    print(f"float32 peak (torch matmul {PEAK_SIZE}³): {peak['1']:.1f} GFLOP/s on 1 thread, {peak['2']:.1f} on 2")
    rows = []
    print(f"{'framework':<9} {'transitions':>11} {'update_s':>9} {'GFLOP':>7} {'GFLOP/s':>8} {'of 2-thr peak':>13} "
          f"{'reference_s':>11}")
    for framework in config.frameworks.split(","):
        row = {"orders": config.orders, **time_updates(framework, dims, data, config.repeats, config.reference)}
        row["peak_gflops_per_s"] = peak
        row["share_of_two_thread_peak"] = row["update_gflops_per_s"] / peak["2"]
        reference = f"{row['reference_s']:11.3f}" if "reference_s" in row else f"{'-':>11}"
        print(f"{framework:<9} {row['transitions']:>11} {row['update_s']:9.3f} {row['update_gflop']:7.1f} "
              f"{row['update_gflops_per_s']:8.1f} {row['share_of_two_thread_peak']:13.0%} {reference}", flush=True)
        rows.append(row)
    if config.json:  # the load average: other processes share the two cores
        write_rows(config.json, rows, "aope_trainer.bench.bench_update", argv, config=asdict(config),
                   load_average=os.getloadavg())
    return 0

main = command_main(BenchUpdateConfig, "bench_update", __doc__, _run)


if __name__ == "__main__":
    sys.exit(main())
