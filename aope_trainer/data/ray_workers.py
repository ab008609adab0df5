"""Collection workers as Ray actors (`CollectorConfig.ray`): the way to spread collection over several machines.

Each actor holds the simulators of one worker (the collector's own `_Worker`), writes its share of the episodes to a
file of its own machine and sends the file's bytes back, so the bag directory is complete on the trainer's machine
whatever storage the workers have. The episodes are those of the process pool bit for bit: every episode depends
only on its seed and the policies handed over with the call.

`ray="local"` starts a private Ray instance on 127.0.0.1 with one CPU per worker, no dashboard and no usage
statistics (nothing leaves the machine); any other value is the address of a running cluster (`ray.init(address)`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from aope_trainer.data.collector import CollectorConfig, TaskResult, _Task

__all__ = ["LOCAL", "RayPool"]

LOCAL = "local"


class _RayWorker:
    """The body of one Ray actor: a collector worker that returns its file's bytes."""

    def __init__(self, config: CollectorConfig) -> None:
        from aope_trainer.data.collector import _Worker

        self._worker = _Worker(config)
        self._scratch = Path(tempfile.mkdtemp(prefix="aope_ray_worker_"))

    def run(self, task: _Task) -> tuple[bytes, TaskResult]:
        local = self._scratch / task.path.name
        try:
            result = self._worker.run(replace(task, path=local))
            return local.read_bytes(), result
        finally:
            local.unlink(missing_ok=True)


class RayPool:
    """`workers` Ray actors, each running tasks one after another."""

    def __init__(self, config: CollectorConfig) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        import ray

        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            if config.ray == LOCAL:
                ray.init(num_cpus=config.workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                         configure_logging=False, log_to_driver=False)
            else:
                ray.init(address=config.ray, log_to_driver=False)
        actor = ray.remote(num_cpus=1)(_RayWorker)
        self._actors = [actor.remote(config) for _ in range(config.workers)]

    def run(self, tasks: Sequence[_Task]) -> list[TaskResult]:
        """Run the tasks, task i on actor i mod workers, and write each returned file to its task's path."""
        futures = [self._actors[i % len(self._actors)].run.remote(task) for i, task in enumerate(tasks)]
        results: list[Any] = []
        for task, (data, result) in zip(tasks, self._ray.get(futures), strict=True):
            task.path.write_bytes(data)
            results.append(result)
        return results

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self._started:
            self._ray.shutdown()
            self._started = False
