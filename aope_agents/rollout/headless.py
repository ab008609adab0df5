"""What the headless commands (evaluate, rule_sweep, swap_study) share: episode runs in a process pool with a progress
bar, and the seed options. Their order options are aope_sim_node.sim.orders.OrdersConfig, the provenance of their
results aope_interfaces_py.provenance.

Seeds: `--seed S --episodes N` always means the episode seeds S, S+1, …, S+N−1.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context

from tqdm import tqdm

from aope_agents.rollout.episode import run_episode
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.policies.schedule import parse_swaps, with_swaps
from aope_sim_node.sim.contract import EpisodeEnd, episode_seeds
from aope_sim_node.sim.simulator import Simulator, run_builtin_episodes
from aope_sim_node.sim.orders import OrderSet
from aope_interfaces_py.cli import option

__all__ = ["EpisodeRunner", "ParallelConfig", "Task", "run_in_pool", "seed_range"]


@dataclass(frozen=True, kw_only=True)
class ParallelConfig:
    """How the episodes are spread over processes."""

    jobs: int = option(min(2, os.cpu_count() or 1), help="worker processes; 1 runs in this process")
    no_progress: bool = option(False, help="no progress bar")

    def __post_init__(self) -> None:
        if self.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {self.jobs}")


def seed_range(first: int, count: int, option_prefix: str = "") -> list[int]:
    """Seeds first .. first+count−1 (episode_seeds' rule), with errors naming the options (e.g. --screen-seed)."""
    if count < 1:
        raise ValueError(f"--{option_prefix}episodes must be >= 1, got {count}")
    return list(episode_seeds(first, count, f"--{option_prefix}seed", f"--{option_prefix}episodes"))


class EpisodeRunner:
    """One simulator reused for many episodes of one order set (one per worker process).

    Built-in policies run inside the compiled core when the simulator uses it (`fast_path=False` forces the
    Python-called path, e.g. to compare the two).
    """

    def __init__(self, orders: OrderSet, fast_path: bool = True) -> None:
        self.orders = orders
        self.sim = Simulator(orders)
        self.fast_path = fast_path and self.sim.backend == "cpp"
        self._policies: dict[tuple[str, str], JointPolicy] = {}
        """Resolved once per spec and swap schedule: a learned spec reads its checkpoint once per worker, not once
        per task."""

    def run(self, policy_spec: str, seeds: Sequence[int], swap_at: str = "") -> list[EpisodeEnd]:
        """The episodes of the spec, with the scheduled swaps of `swap_at` (aope_agents.policies.schedule)."""
        key = (policy_spec, swap_at)
        if key not in self._policies:
            self._policies[key] = with_swaps(resolve(policy_spec, self.orders), parse_swaps(swap_at), self.orders)
        return self.run_policy(self._policies[key], seeds)

    def run_policy(self, policy: JointPolicy, seeds: Sequence[int]) -> list[EpisodeEnd]:
        if self.fast_path and policy.builtin_ids is not None:
            return run_builtin_episodes(self.orders, policy.builtin_ids, seeds)
        return [run_episode(self.sim, policy, seed) for seed in seeds]


_WORKER_RUNNER: EpisodeRunner | None = None
"""The runner of this worker process, made once by the pool's initializer."""


def _init_worker(orders: OrderSet) -> None:
    global _WORKER_RUNNER
    _WORKER_RUNNER = EpisodeRunner(orders)


def _run_task(task: Task) -> list[EpisodeEnd]:
    if _WORKER_RUNNER is None:
        raise RuntimeError("worker used before its initializer ran")
    return _WORKER_RUNNER.run(task.policy_spec, task.seeds, task.swap_at)


@dataclass(frozen=True)
class Task:
    """Episodes of one policy: the unit of work handed to a worker."""

    policy_spec: str
    seeds: tuple[int, ...]
    swap_at: str = ""
    """scheduled swaps (aope_agents.policies.schedule), '' = none"""


def run_in_pool(orders: OrderSet, tasks: Sequence[Task], jobs: int, description: str,
                progress: bool = True) -> Iterator[tuple[int, list[EpisodeEnd]]]:
    """Run the tasks over `jobs` processes; yields (task index, episode ends) as tasks complete, in any order.

    The results do not depend on jobs or order: every episode is determined by orders, seed and policy alone.
    """
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if not tasks:
        return
    bar = tqdm(total=sum(len(task.seeds) for task in tasks), desc=description, unit="ep", disable=not progress,
               mininterval=0.5, smoothing=0.05)
    with bar:
        if jobs == 1:
            runner = EpisodeRunner(orders)
            for index, task in enumerate(tasks):
                ends = runner.run(task.policy_spec, task.seeds, task.swap_at)
                bar.update(len(ends))
                yield index, ends
            return
        # spawn, not fork: workers start clean whatever threads the parent runs (rclpy, torch)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_init_worker,
                                 initargs=(orders,)) as pool:
            futures = {pool.submit(_run_task, task): index for index, task in enumerate(tasks)}
            try:
                for future in as_completed(futures):
                    ends = future.result()
                    bar.update(len(ends))
                    yield futures[future], ends
            finally:
                for future in futures:
                    future.cancel()
