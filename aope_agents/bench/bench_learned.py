"""Benchmark of learned-policy inference: one act_batch (forward pass + masked sampling) per agent.

    scripts/bench_learned.sh [--orders LM,HM] [--batch 16] [--json out.json]

Networks: the §16.1 actors with random orthogonal weights (numpy, seeded; speed does not depend on the values).
Times are this process's CPU time (time.process_time, as bench_sim), so other work on the machine disturbs them
less than wall time.
Figures per order set:
  act_batch_us.<AGENT>      median CPU µs of one LearnedPolicy.act_batch call on `batch` rows (the lockstep width)
  act_us.<AGENT>            median CPU µs of one act() call (one decision, as the ROS agent node answers)
  lockstep_episodes_s       CPU time of `batch` whole episodes in one VecSimulator with the learned policies
  random_lockstep_episodes_s  the same episodes with random:0 (the simulator's share of that time)
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from aope_agents.learned.policy import learned_policy
from aope_agents.policies.policy import PolicyBatch, PolicyRequest, PolicySource
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.rollout.episode import run_vec_episodes
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.cli import option, parse_config
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Dimensions, VecSimulator

__all__ = ["BenchLearnedConfig", "main"]

_HIDDEN = 128


def _orthogonal(rng: np.random.Generator, rows: int, columns: int, gain: float) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(max(rows, columns), min(rows, columns))))
    q = q * np.sign(np.diag(r))
    return (gain * (q if rows >= columns else q.T)).astype(np.float32)


def _random_policy(orders: OrderSet, seed: int) -> JointPolicy:
    rng = np.random.default_rng(seed)
    dims = Dimensions(orders)
    policies = []
    for agent in AgentId:
        sizes = [(_HIDDEN, dims.actor_input[agent], np.sqrt(2)), (_HIDDEN, _HIDDEN, np.sqrt(2)),
                 (dims.n_actions[agent], _HIDDEN, 1.0)]
        state_dict: dict[str, np.ndarray] = {}
        for layer, (rows, columns, gain) in zip((0, 2, 4), sizes, strict=True):
            state_dict[f"actor.{layer}.weight"] = _orthogonal(rng, rows, columns, gain)
            state_dict[f"actor.{layer}.bias"] = np.zeros(rows, np.float32)
        policies.append(learned_policy(agent, "cdsc", orders.name, state_dict, False, PolicySource("bench", "")))
    return JointPolicy(tuple(policies))  # type: ignore[arg-type]


def _median_us(call: Callable[[], object], repeats: int) -> float:
    for _ in range(min(100, repeats)):
        call()
    samples = []
    for _ in range(5):
        start = time.process_time()
        for _ in range(repeats):
            call()
        samples.append((time.process_time() - start) / repeats * 1e6)
    return statistics.median(samples)


@dataclass(frozen=True, kw_only=True)
class BenchLearnedConfig:
    orders: str = option("LM,HM", help="comma-separated order specs")
    batch: int = option(16, help="rows per act_batch call and episodes per lockstep run")
    repeats: int = option(400, help="calls per timing sample (5 samples, median)")
    json: str | None = option(None, help="write the figures to this JSON file")

    def __post_init__(self) -> None:
        if self.batch < 1 or self.repeats < 1:
            raise ValueError(f"--batch and --repeats must be >= 1, got {self.batch} and {self.repeats}")


def bench_orders(orders: OrderSet, config: BenchLearnedConfig) -> dict[str, Any]:
    joint = _random_policy(orders, seed=1)
    dims = Dimensions(orders)
    rng = np.random.default_rng(2)
    rows = config.batch
    act_batch_us, act_us = {}, {}
    for agent in AgentId:
        x = rng.normal(size=(rows, dims.actor_input[agent]))
        masks = np.ones((rows, dims.n_actions[agent]), np.int8)
        batch = PolicyBatch(agent, np.arange(rows, dtype=np.int64), np.arange(rows, dtype=np.int64), masks, x)
        request = PolicyRequest(1, 0, agent, -1, 0, masks[0], x[0])
        act_batch_us[AGENT_NAMES[agent]] = _median_us(lambda: joint[agent].act_batch(batch), config.repeats)
        act_us[AGENT_NAMES[agent]] = _median_us(lambda: joint[agent].act(request), config.repeats)
    vec = VecSimulator(orders, rows)
    seeds = list(range(1, rows + 1))
    timings = {}
    for name, policy in (("lockstep_episodes_s", joint), ("random_lockstep_episodes_s", resolve("random:0", orders))):
        start = time.process_time()
        run_vec_episodes(vec, policy, seeds)
        timings[name] = time.process_time() - start
    return {"orders": orders.name, "batch": rows, "act_batch_us": act_batch_us, "act_us": act_us, **timings}


def main(argv: list[str] | None = None) -> int:
    try:
        config = parse_config(BenchLearnedConfig, argv, "bench_learned", __doc__.split("\n\n")[0])
        results = [bench_orders(load_orders(spec.strip()), config) for spec in config.orders.split(",")]
    except ValueError as error:
        print(f"bench_learned: {error}", file=sys.stderr)
        return 2
    for result in results:
        per_agent = ", ".join(f"{name} {us:.1f}" for name, us in result["act_batch_us"].items())
        single = ", ".join(f"{name} {us:.1f}" for name, us in result["act_us"].items())
        print(f"{result['orders']}: act_batch of {result['batch']} µs: {per_agent}; act µs: {single};"
              f" {result['batch']} lockstep episodes {result['lockstep_episodes_s']:.2f} s"
              f" (random:0 {result['random_lockstep_episodes_s']:.2f} s)")
    if config.json:
        write_json_atomic(config.json, results)
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
