"""What the headless commands (evaluate, rule_sweep, trace, bench_sim) share: the order options, episode runs in
a process pool with a progress bar, and the provenance written into every result file.

Seeds: `--seed S --episodes N` always means the episode seeds S, S+1, …, S+N−1.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm import tqdm

from aope_agents.rollout.episode import run_episode
from aope_agents.policies.registry import JointPolicy, resolve
from aope_sim_node.sim.contract import EpisodeEnd, episode_seeds
from aope_sim_node.sim.simulator import Simulator, run_builtin_episodes
from aope_sim_node.sim.orders import OrderSet, load_orders
from aope_interfaces_py.cli import check_output_file, option

__all__ = [
    "EpisodeRunner",
    "OrdersConfig",
    "ParallelConfig",
    "COMMITTED_RESULTS",
    "Task",
    "check_results_file",
    "code_revision",
    "command_line",
    "episode_json",
    "provenance",
    "run_in_pool",
    "seed_range",
    "write_json_atomic",
]

REPO_ROOT = Path(__file__).resolve().parents[2]
COMMITTED_RESULTS = REPO_ROOT / "aope_trainer" / "results"
"""Where the measured results that the README quotes are committed."""
_DIRTY = "+dirty"


@dataclass(frozen=True, kw_only=True)
class OrdersConfig:
    """Which order set the episodes run on."""

    orders: str = option("LM", help="LM | HM | PATH.csv | generated:low-mix:SEED | generated:high-mix:SEED")
    locations: str | None = option(None, help="storage-location file (one integer 0..5 per type) for PATH.csv")
    t_ofs: float | None = option(None, help="t_ofs in ksec of the terminal reward for user data (LM/HM: their own)")

    def load_orders(self) -> OrderSet:
        return load_orders(self.orders, locations=self.locations, t_ofs=self.t_ofs)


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


def code_revision() -> str:
    """`git rev-parse HEAD` of the repository, with '+dirty' when tracked files differ from it — the committed
    results (aope_trainer/results/) aside: they are what the code makes (a training run beside keeps changing its
    state there), not code."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        changes = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                  f":(exclude){COMMITTED_RESULTS.relative_to(REPO_ROOT)}"], cwd=REPO_ROOT,
                                 capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (_DIRTY if changes else "")


def command_line(module: str, argv: Sequence[str]) -> str:
    return shlex.join(["python", "-m", module, *argv])


def provenance(module: str, argv: Sequence[str]) -> dict[str, str]:
    """What every results file carries: the command that made it and the code revision it ran."""
    return {"command": command_line(module, argv), "code_revision": code_revision()}


def check_results_file(flag: str, path: str | None) -> None:
    """A results file to write (cli.check_output_file), and one in COMMITTED_RESULTS only from committed code:
    a figure must name the revision that made it, so a tree with uncommitted changes is refused before any
    work starts (ValueError naming the flag and the value)."""
    check_output_file(flag, path)
    if path is not None and Path(path).resolve().is_relative_to(COMMITTED_RESULTS.resolve()):
        revision = code_revision()
        if revision.endswith(_DIRTY) or revision == "unknown":
            raise ValueError(f"{flag} {path}: results committed in {COMMITTED_RESULTS.relative_to(REPO_ROOT)}/ must "
                             f"come from committed code, but the revision is {revision} (commit first)")


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write through a side file and rename, so a reader (or a resumed run) never sees half a file."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    os.replace(partial, path)


def episode_json(end: EpisodeEnd) -> dict[str, Any]:
    return {"seed": end.seed, "makespan_s": end.makespan_s, "t_end": end.t_end, "decisions": dict(end.decisions)}


class EpisodeRunner:
    """One simulator reused for many episodes of one order set (one per worker process).

    Built-in policies run inside the compiled core when the simulator uses it (`fast_path=False` forces the
    Python-called path, e.g. to compare the two).
    """

    def __init__(self, orders: OrderSet, fast_path: bool = True) -> None:
        self.orders = orders
        self.sim = Simulator(orders)
        self.fast_path = fast_path and self.sim.backend == "cpp"
        self._policies: dict[str, JointPolicy] = {}
        """Resolved once per spec: a learned spec reads its checkpoint once per worker, not once per task."""

    def run(self, policy_spec: str, seeds: Sequence[int]) -> list[EpisodeEnd]:
        if policy_spec not in self._policies:
            self._policies[policy_spec] = resolve(policy_spec, self.orders)
        return self.run_policy(self._policies[policy_spec], seeds)

    def run_policy(self, policy: JointPolicy, seeds: Sequence[int]) -> list[EpisodeEnd]:
        if self.fast_path and policy.builtin_ids is not None:
            return run_builtin_episodes(self.orders, policy.builtin_ids, seeds)
        return [run_episode(self.sim, policy, seed) for seed in seeds]


_WORKER_RUNNER: EpisodeRunner | None = None
"""The runner of this worker process, made once by the pool's initializer."""


def _init_worker(orders: OrderSet) -> None:
    global _WORKER_RUNNER
    _WORKER_RUNNER = EpisodeRunner(orders)


def _run_task(policy_spec: str, seeds: Sequence[int]) -> list[EpisodeEnd]:
    if _WORKER_RUNNER is None:
        raise RuntimeError("worker used before its initializer ran")
    return _WORKER_RUNNER.run(policy_spec, seeds)


@dataclass(frozen=True)
class Task:
    """Episodes of one policy: the unit of work handed to a worker."""

    policy_spec: str
    seeds: tuple[int, ...]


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
                ends = runner.run(task.policy_spec, task.seeds)
                bar.update(len(ends))
                yield index, ends
            return
        # spawn, not fork: workers start clean whatever threads the parent runs (rclpy, torch)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_init_worker,
                                 initargs=(orders,)) as pool:
            futures = {pool.submit(_run_task, task.policy_spec, task.seeds): index for index, task in enumerate(tasks)}
            try:
                for future in as_completed(futures):
                    ends = future.result()
                    bar.update(len(ends))
                    yield futures[future], ends
            finally:
                for future in futures:
                    future.cancel()
