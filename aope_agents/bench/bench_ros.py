"""Benchmark of the ROS deployment: decision round trips and episode wall time over ROS against headless.

    scripts/bench_ros.sh --json out.json

Runs scripts/launch.sh's deployment (five processes, a rule policy or --policy) on a domain id of its own, for
each of --orders (LM and HM; a policy bundled for LM only, `--policy cdsc`, needs `--orders LM`), and the same
episodes headless in this process. Figures:
  p50_ms, p95_ms, p99_ms       round trip of a decision as the simulator node sees it (request published →
                               valid answer received), over every decision of the runs
  LM_s_per_episode, HM_s_...   median wall time from an episode's first request to its end
  launch_to_first_request_s    median over every launch (the ones above and --launches short ones of the first
                               order set) from starting the processes to the first request (imports, policy
                               loading, discovery, announcements); goal ≤ 1 s
  last_episode_to_exit_s       median over the same launches from the last episode's end to every process
                               stopped (the simulator's delivery wait, the nodes' shut-down); goal ≤ 0.3 s
  headless_<O>_s_per_episode   median wall time of the first order set's episodes headless (Simulator + policy
                               in Python)
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.rollout.episode import run_episode
from aope_agents.policies.defaults import default_policy
from aope_agents.policies.registry import resolve
from aope_sim_node.sim.simulator import Simulator
from aope_agents.deploy.launch import LaunchConfig, run
from aope_sim_node.sim.orders import load_orders
from aope_interfaces_py.domain import claim_domain_id
from aope_interfaces_py.cli import command_main, option
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.files import write_json_atomic

__all__ = ["BenchRosConfig", "main"]


@dataclass(frozen=True)
class BenchRosConfig:
    """Options of scripts/bench_ros.sh."""

    json: str | None = option(None, help="write the figures to this JSON file")
    policy: str | None = option(None, help="policy spec of the agents (default: the best rule combination of each "
                                           "order set, as the agent node)")
    orders: str = option("LM,HM", help="the order sets, comma-separated (the start-up launches and the headless "
                                       "reference use the first)")
    episodes: int = option(10, help="episodes per order set over ROS (seeds 1..N)")
    headless_episodes: int = option(20, help="episodes of the headless LM reference")
    launches: int = option(5, help="extra one-episode LM launches for the start-up and exit figures")

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.headless_episodes < 1 or self.launches < 0:
            raise ValueError(f"--episodes and --headless-episodes must be >= 1 and --launches >= 0, got "
                             f"{self.episodes}, {self.headless_episodes}, {self.launches}")
        check_results_file("--json", self.json)
        if not self.order_sets:
            raise ValueError(f"--orders must name at least one order set, got {self.orders!r}")
        for name in self.order_sets:  # a policy that does not fit an order set: said before any launch
            orders = load_orders(name)
            resolve(self.policy or default_policy(orders), orders)

    @property
    def order_sets(self) -> list[str]:
        return [name.strip() for name in self.orders.split(",") if name.strip()]


def _ros_run(config: BenchRosConfig, orders: str, episodes: int, run_dir: Path) -> tuple[list[dict[str, Any]],
                                                                                         dict[str, Any]]:
    """(the simulator's result lines, the summary's ROS figures) of one deployment run."""
    summary = run_dir / "summary.json"
    code = run(LaunchConfig(orders=orders, episodes=episodes, policy=config.policy, run_dir=str(run_dir),
                            summary=str(summary), quiet=True), [])
    if code != 0:
        raise RuntimeError(f"the {orders} deployment failed with exit code {code} (logs in {run_dir})")
    rows = [json.loads(line) for line in (run_dir / "results.jsonl").read_text().splitlines()]
    return rows, json.loads(summary.read_text())["ros"]


def _headless_s_per_episode(config: BenchRosConfig) -> float:
    """The policy called from Python at each decision, as the agent nodes do (no built-in fast path)."""
    orders = load_orders(config.order_sets[0])
    sim, policy = Simulator(orders), resolve(config.policy or default_policy(orders), orders)
    run_episode(sim, policy, 1)  # warm-up: first allocations
    times = []
    for seed in range(1, config.headless_episodes + 1):
        start = time.perf_counter()
        run_episode(sim, policy, seed)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _run(config: BenchRosConfig, argv: list[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="aope-bench-ros-") as work, claim_domain_id() as domain_id:
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        results = {orders: _ros_run(config, orders, config.episodes, Path(work) / orders)
                   for orders in config.order_sets}
        launches = [ros for _, ros in results.values()]
        launches += [_ros_run(config, config.order_sets[0], 1, Path(work) / f"short{i}")[1]
                     for i in range(config.launches)]
    samples = np.asarray([v for rows, _ in results.values() for r in rows for v in r["round_trip_samples_ms"]])
    figures: dict[str, Any] = {f"p{q}_ms": round(float(np.percentile(samples, q)), 4) for q in (50, 95, 99)}
    for orders, (rows, _) in results.items():
        figures[f"{orders}_s_per_episode"] = round(float(np.median([r["wall_s"] for r in rows])), 4)
    for name, key in (("launch_to_first_request_s", "startup_s"), ("last_episode_to_exit_s", "shutdown_s")):
        values = [ros[key] for ros in launches]
        figures[name] = round(float(np.median(values)), 3)
        figures[f"{name}_all"] = [round(value, 3) for value in values]
    figures[f"headless_{config.order_sets[0]}_s_per_episode"] = round(_headless_s_per_episode(config), 5)
    figures["decisions"] = int(samples.size)
    figures["policy"] = {orders: config.policy or default_policy(load_orders(orders)) for orders in results}
    figures.update(provenance("aope_agents.bench.bench_ros", argv))
    print(json.dumps(figures, indent=1))
    if config.json:
        write_json_atomic(config.json, figures)
    return 0

main = command_main(BenchRosConfig, "bench_ros.sh", __doc__, _run)


if __name__ == "__main__":
    raise SystemExit(main())
