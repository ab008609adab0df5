"""Benchmark the simulator on one core: ms per episode and decisions per second, median of repeated runs.

    python -m aope_trainer.bench.bench_sim --json bench.json

Paths measured for each order set:
  python-called  Simulator + a policy called from Python at every decision (the path a learned policy takes),
                 for `random` and a rule combination
  vectorised     VecSimulator with 64 episodes in lockstep, one batched random act per agent and step
                 ("policy": "random-batched")
  built-in       whole episodes inside the compiled core (first-valid, random:N and rules need no Python)
Everything runs on one thread of this process (no worker processes, the core's n_threads = 1) and the clock is
this process's CPU time, so the figures are per core and hold up on a shared machine (waiting for a CPU that
another process holds is not counted).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from aope_agents.rollout.episode import run_episode, run_vec_episodes
from aope_agents.policies.registry import resolve
from aope_sim_node.sim.contract import EpisodeEnd
from aope_sim_node.sim.simulator import Simulator, VecSimulator, run_builtin_episodes
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_interfaces_py.cli import command_main, option
from aope_interfaces_py.provenance import check_results_file, write_rows

__all__ = ["BenchConfig", "main", "measure"]

_VEC_EPISODES = 64
_WARM_UP_CPU_S = 1.0
"""CPU seconds of the first case before the first row: one warm-up run per case left the process's first row
cold (10.8–12.9 ms against 6.3–6.9 ms per random LM episode once warm)."""


def measure(run: Callable[[int], Sequence[EpisodeEnd]], repeats: int, first_seed: int = 1) -> dict[str, float]:
    """Median CPU ms per episode and decisions per CPU second over `repeats` runs (after one warm-up run).

    `run(first_seed)` plays a fixed number of episodes; each repeat uses fresh seeds.
    """
    run(first_seed)
    ms_per_episode, decisions_per_s = [], []
    for repeat in range(repeats):
        start = time.process_time()
        ends = run(first_seed + 1000 * (repeat + 1))
        elapsed = time.process_time() - start
        ms_per_episode.append(1000 * elapsed / len(ends))
        decisions_per_s.append(sum(end.n_decisions for end in ends) / elapsed)
    return {"ms_per_episode": statistics.median(ms_per_episode), "decisions_per_s": statistics.median(decisions_per_s)}


def _warm_up(run: Callable[[int], Sequence[EpisodeEnd]], cpu_s: float) -> None:
    """Run `run` on fresh seeds until it has taken `cpu_s` of this process's CPU time."""
    start, first = time.process_time(), 1
    while time.process_time() - start < cpu_s:
        run(first)
        first += 1000


def _python_called(orders: OrderSet, spec: str, episodes: int) -> Callable[[int], list[EpisodeEnd]]:
    sim = Simulator(orders)
    policy = resolve(spec, orders)
    return lambda first: [run_episode(sim, policy, seed) for seed in range(first, first + episodes)]


def _vectorised(orders: OrderSet) -> Callable[[int], list[EpisodeEnd]]:
    vec = VecSimulator(orders, _VEC_EPISODES)
    policy = resolve("random", orders)
    return lambda first: run_vec_episodes(vec, policy, range(first, first + _VEC_EPISODES))


def _built_in(orders: OrderSet, spec: str, episodes: int) -> Callable[[int], list[EpisodeEnd]]:
    policy_ids = resolve(spec, orders).builtin_ids
    if policy_ids is None:
        raise ValueError(f"policy {spec!r} has no built-in fast path")
    return lambda first: run_builtin_episodes(orders, policy_ids, range(first, first + episodes))


@dataclass(frozen=True, kw_only=True)
class BenchConfig:
    orders: str = option("LM,HM", help="comma-separated order specs")
    rules: str = option("F3-P7-R4-S2", help="the rule combination to time")
    episodes: int = option(10, help="episodes per timed run of the one-by-one paths")
    repeats: int = option(5, help="timed runs; the median is reported")
    json: str | None = option(None, help="write the rows to this JSON file")

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.repeats < 1:
            raise ValueError(f"--episodes and --repeats must be >= 1, got {self.episodes}, {self.repeats}")
        check_results_file("--json", self.json)


def _run(config: BenchConfig, argv: list[str]) -> int:
    rows: list[dict[str, Any]] = []
    for spec in config.orders.split(","):
        orders = load_orders(spec.strip())
        backend = Simulator(orders).backend
        cases: list[tuple[str, str, Callable[[int], Sequence[EpisodeEnd]]]] = [
            ("random:0", "python-called", _python_called(orders, "random", config.episodes)),
            (config.rules, "python-called", _python_called(orders, config.rules, config.episodes)),
            ("random-batched", "vectorised", _vectorised(orders)),
        ]
        if backend == "cpp":
            cases += [(policy, "built-in", _built_in(orders, policy, _VEC_EPISODES))
                      for policy in ("random:0", "first-valid", config.rules)]
        if not rows:
            _warm_up(cases[0][2], _WARM_UP_CPU_S)
        for policy, path, run in cases:
            row = {"orders": orders.name, "policy": policy, "path": path, "backend": backend,
                   **measure(run, config.repeats)}
            print(f"{row['orders']:<4} {policy:<16} {path:<14} {row['ms_per_episode']:9.3f} ms/episode"
                  f" {row['decisions_per_s']:12.0f} decisions/s", flush=True)
            rows.append(row)
    if config.json:
        write_rows(config.json, rows, "aope_trainer.bench.bench_sim", argv, config=asdict(config))
    return 0

main = command_main(BenchConfig, "bench_sim", __doc__, _run)


if __name__ == "__main__":
    raise SystemExit(main())
