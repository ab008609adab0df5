"""Evaluate a policy spec on N episodes: a table of makespan statistics and, with --json, the full results.

    python -m aope_trainer.evaluation.evaluate --orders LM --policy F3-P7-R4-S2 --episodes 192 --seed 1 --json out.json

Seeds S..S+N−1; episodes run over --jobs processes. --swap-at "TIME:AGENT=SPEC;…" switches agents' policies at
sim times in every episode, as launch.sh --swap-at does (aope_agents.policies.schedule): the same episodes. The JSON holds orders, orders_id, t_ofs, policy, policies
(per agent: policy_id, and spec and path for learned policies), mean_s,
std_s (numpy std, ddof 0), min_s, max_s, seeds, config, command, code_revision and every episode's seed,
makespan_s, t_end and decision counts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.policies.schedule import parse_swaps, with_swaps
from aope_sim_node.sim.contract import EpisodeEnd, SimError, episode_json
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_interfaces_py.cli import command_main, option
from aope_trainer.data.ray_workers import check_address, connect
from aope_agents.rollout.headless import EpisodeRunner, ParallelConfig, Task, run_in_pool, seed_range
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.files import write_json_atomic

__all__ = ["EvaluateConfig", "agent_policy_lines", "evaluate", "format_table", "main", "makespan_summary"]

_TASKS_PER_JOB = 8
"""Work units per worker: small enough to balance the load, large enough to keep the overhead low."""


def makespan_summary(ends: Sequence[EpisodeEnd]) -> dict[str, float]:
    makespans = np.array([end.makespan_s for end in ends])
    return {"mean_s": float(makespans.mean()), "std_s": float(makespans.std()), "min_s": float(makespans.min()),
            "max_s": float(makespans.max())}


def evaluate(orders: OrderSet, policy_spec: str, seeds: Sequence[int], jobs: int,
             progress: bool = True, ray: str | None = None, swap_at: str = "") -> list[EpisodeEnd]:
    """Episode ends in seed order, with the scheduled swaps of `swap_at`; with `ray` (local or ADDRESS, see
    data.ray_workers), as Ray tasks."""
    chunk = max(1, -(-len(seeds) // (jobs * _TASKS_PER_JOB)))
    tasks = [Task(policy_spec, tuple(seeds[i:i + chunk]), swap_at) for i in range(0, len(seeds), chunk)]
    if ray is not None:
        policy = with_swaps(resolve(policy_spec, orders), parse_swaps(swap_at), orders)
        return _evaluate_on_ray(ray, orders, policy, tasks, jobs)
    by_task: dict[int, list[EpisodeEnd]] = {}
    for index, ends in run_in_pool(orders, tasks, jobs, f"evaluate {policy_spec}", progress):
        by_task[index] = ends
    return [end for index in range(len(tasks)) for end in by_task[index]]


def _run_episodes(orders: OrderSet, policy: JointPolicy, seeds: Sequence[int]) -> list[EpisodeEnd]:
    return EpisodeRunner(orders).run_policy(policy, seeds)


def _evaluate_on_ray(address: str, orders: OrderSet, policy: JointPolicy, tasks: Sequence[Task],
                     jobs: int) -> list[EpisodeEnd]:
    """The tasks as Ray tasks, given the order set and the resolved policy (its weights) rather than their names:
    a worker's machine needs no order or checkpoint files."""
    started = connect(address, jobs)
    import ray

    try:
        run = ray.remote(num_cpus=1)(_run_episodes)
        orders_ref, policy_ref = ray.put(orders), ray.put(policy)  # sent once per node, not once per task
        return [end for ends in ray.get([run.remote(orders_ref, policy_ref, task.seeds) for task in tasks])
                for end in ends]
    finally:
        if started:
            ray.shutdown()


def format_table(rows: Sequence[tuple[str, int, dict[str, float]]]) -> str:
    """One row per policy: its name, the episode count and the makespan statistics; the name column as wide as its
    longest entry."""
    width = max(len("policy"), *(len(name) for name, _, _ in rows))
    lines = [f"{'policy':<{width}} {'episodes':>8} {'mean_s':>9} {'± std_s':>9} {'min_s':>9} {'max_s':>9}"]
    for name, n, summary in rows:
        lines.append(f"{name:<{width}} {n:>8} {summary['mean_s']:>9.1f} {summary['std_s']:>9.1f}"
                     f" {summary['min_s']:>9.1f} {summary['max_s']:>9.1f}")
    return "\n".join(lines)


def agent_policy_lines(spec: str, policy: JointPolicy) -> list[str]:
    """What `spec` resolved to, one line per agent (its policy id and, for a policy read from files, the path),
    unless the spec itself names every agent's policy id (e.g. 'F3-P7-R4-S2', 'first-valid')."""
    if policy.name == spec.strip():
        return []
    return [f"policy {spec.strip()}, per agent:"] + [
        f"  {name:<3} {source['policy_id']}" + (f"  ({source['path']})" if "path" in source else "")
        for name, source in policy.provenance.items()]


@dataclass(frozen=True, kw_only=True)
class EvaluateConfig(ParallelConfig, OrdersConfig):
    policy: str = option(help="policy spec (aope_agents.policies.registry), e.g. F3-P7-R4-S2")
    seed: int = option(1, help="first episode seed S")
    episodes: int = option(192, help="number of episodes N: seeds S..S+N-1")
    json: str | None = option(None, help="write the results to this JSON file")
    ray: str | None = option(None, help="the episodes as Ray tasks: local (a private 127.0.0.1 instance) or ADDRESS")
    swap_at: str = option("", help="TIME:AGENT=SPEC;...: switch AGENT (fr, pc, pr1, pr2) to SPEC at its first request "
                                   "with frame >= 10*TIME (TIME in sim seconds), in every episode (as launch.sh)")

    def __post_init__(self) -> None:
        super().__post_init__()
        seed_range(self.seed, self.episodes)
        parse_swaps(self.swap_at)
        check_results_file("--json", self.json)
        if self.ray is not None:
            check_address(self.ray)

    @property
    def seeds(self) -> list[int]:
        return seed_range(self.seed, self.episodes)


def _run(config: EvaluateConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    policy = resolve(config.policy, orders)
    with_swaps(policy, parse_swaps(config.swap_at), orders)  # every swap's spec resolves, before any episode runs
    seeds = config.seeds
    ends = evaluate(orders, config.policy, seeds, config.jobs, progress=not config.no_progress, ray=config.ray,
                    swap_at=config.swap_at)
    summary = makespan_summary(ends)
    print(f"orders {orders.name} (sha256 {orders.sha256[:12]}), seeds {seeds[0]}..{seeds[-1]}")
    for line in agent_policy_lines(config.policy, policy):
        print(line)
    if config.swap_at:
        print(f"swaps in every episode: {config.swap_at}")
    print(format_table([(config.policy, len(ends), summary)]))
    if config.json:
        result: dict[str, Any] = {
            "orders": orders.name,
            "orders_id": orders.id(),
            "t_ofs": orders.t_ofs,
            "policy": policy.name,
            "policies": policy.provenance,
            **summary,
            "seeds": {"first": seeds[0], "count": len(seeds)},
            "config": asdict(config),
            **provenance("aope_trainer.evaluation.evaluate", argv),
            "episodes": [episode_json(end) for end in ends],
        }
        write_json_atomic(config.json, result)
    return 0


main = command_main(EvaluateConfig, "evaluate", __doc__, _run,
                    errors=(OrderDataError, PolicyError, SimError, ValueError))


if __name__ == "__main__":
    raise SystemExit(main())
