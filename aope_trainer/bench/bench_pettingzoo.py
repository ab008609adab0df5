"""Benchmark the PettingZoo AEC environment against our own episode driver: CPU µs per decision, median of rounds.

    scripts/bench_pettingzoo.sh [--orders LM,HM] [--episodes 10] [--repeats 5] [--json out.json]

Cases per order set, all with random:0's draws (the same episodes):
  driver         aope_agents.rollout.episode.run_episode (our loop; random:0 reads only the mask)
  driver+inputs  the same, with the actor input built at every decision (what the environment hands out)
  aec-global     the AEC loop: agent_iter, last() (builds the observation), turn_request, act, step
  aec-local      the same with the ILLR rewards (reward="local")
The overhead per decision is an AEC case's µs minus driver+inputs' µs: the environment's own bookkeeping
(PettingZoo's last() and order-enforcing wrapper, our dicts and rewards, the float32 copies). The clock is this
process's CPU time (as bench_sim's); the cases take turns in each round and the median of the rounds is given.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from aope_agents.policies.basic import RandomPolicy
from aope_agents.policies.registry import JointPolicy
from aope_agents.rollout.episode import run_episode
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.cli import command_main, option
from aope_sim_node.sim.contract import EpisodeEnd
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_sim_node.sim.simulator import Simulator
from aope_trainer.envs.pettingzoo import env, turn_request

__all__ = ["BenchPettingZooConfig", "main"]


class _InputReadingRandom(RandomPolicy):
    """random:0 that asks for the actor input, so the driver builds it at every decision as the environment does."""

    needs_actor_input = True


def _driver(orders: OrderSet, policy: RandomPolicy, episodes: int) -> Callable[[int], list[EpisodeEnd]]:
    sim = Simulator(orders)
    joint = JointPolicy((policy,) * len(AGENT_NAMES))
    return lambda first: [run_episode(sim, joint, seed) for seed in range(first, first + episodes)]


def _aec(orders: OrderSet, reward: str, episodes: int) -> Callable[[int], list[EpisodeEnd]]:
    warehouse = env(orders, reward=reward)
    policy = RandomPolicy(0)

    def run(first: int) -> list[EpisodeEnd]:
        ends = []
        for seed in range(first, first + episodes):
            warehouse.reset(seed=seed)
            for agent in warehouse.agent_iter():
                observation, _, terminated, _, info = warehouse.last()
                if terminated and agent == AGENT_NAMES[0]:
                    ends.append(EpisodeEnd(seed, info["t_end"],
                                           {name: warehouse.infos[name]["decisions"] for name in AGENT_NAMES}))
                warehouse.step(None if terminated else policy.act(turn_request(agent, observation, info))[0])
        return ends

    return run


@dataclass(frozen=True, kw_only=True)
class BenchPettingZooConfig:
    orders: str = option("LM,HM", help="comma-separated order specs")
    episodes: int = option(10, help="episodes per timed run")
    repeats: int = option(7, help="timed rounds (each runs every case once); the medians are reported")
    json: str | None = option(None, help="write the rows to this JSON file")

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.repeats < 1:
            raise ValueError(f"--episodes and --repeats must be >= 1, got {self.episodes}, {self.repeats}")
        check_results_file("--json", self.json)


def _interleaved(cases: list[tuple[str, Callable[[int], list[EpisodeEnd]]]], repeats: int) -> dict[str, float]:
    """Median CPU µs per decision of each case, the cases run in turn in every round (after one warm-up round), so
    that the machine's drift (shared cores) reaches them all alike."""
    samples: dict[str, list[float]] = {case: [] for case, _ in cases}
    for round_index in range(repeats + 1):
        for case, run in cases:
            start = time.process_time()
            ends = run(1 + 1000 * round_index)
            elapsed = time.process_time() - start
            if round_index:
                samples[case].append(1e6 * elapsed / sum(end.n_decisions for end in ends))
    return {case: statistics.median(values) for case, values in samples.items()}


def _run(config: BenchPettingZooConfig, argv: list[str]) -> int:
    rows: list[dict[str, Any]] = []
    for spec in config.orders.split(","):
        orders = load_orders(spec.strip())
        cases = [("driver", _driver(orders, RandomPolicy(0), config.episodes)),
                 ("driver+inputs", _driver(orders, _InputReadingRandom(0), config.episodes)),
                 ("aec-global", _aec(orders, "global", config.episodes)),
                 ("aec-local", _aec(orders, "local", config.episodes))]
        medians = _interleaved(cases, config.repeats)
        baseline = medians["driver+inputs"]
        for case, us in medians.items():
            row = {"orders": orders.name, "case": case, "us_per_decision": us}
            line = f"{orders.name:<4} {case:<14} {us:8.2f} µs/decision"
            if case.startswith("aec"):
                row["overhead_us_per_decision"] = us - baseline
                line += f"  overhead {us - baseline:+.2f} µs/decision ({us / baseline:.2f}× driver+inputs)"
            print(line, flush=True)
            rows.append(row)
    if config.json:  # one provenance for the whole run: the rounds interleave the cases
        write_json_atomic(config.json, {"rows": rows, "config": asdict(config),
                                        **provenance("aope_trainer.bench.bench_pettingzoo", argv)})
    return 0


main = command_main(BenchPettingZooConfig, "bench_pettingzoo", __doc__, _run)


if __name__ == "__main__":
    raise SystemExit(main())
