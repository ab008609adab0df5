"""Collection workers as Ray actors (`CollectorConfig.ray`): the way to spread collection over several machines.

Each actor holds one worker made by the factory it is given (the collector's own, with its simulators), writes its share of the episodes to a
file of its own machine and sends the file's bytes back, so the bag directory is complete on the trainer's machine
whatever storage the workers have. The episodes are those of the process pool bit for bit: every episode depends
only on its seed and the policies handed over with the call.

`ray="local"` starts a private Ray instance on 127.0.0.1 with one CPU per worker, no dashboard and no usage
statistics (nothing leaves the machine); any other value is the address of a running cluster (`ray.init(address)`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

__all__ = ["LOCAL", "FileTask", "RayPool", "TaskRunner"]

LOCAL = "local"


class FileTask(Protocol):
    """A frozen dataclass task whose worker writes one file, at `path`."""

    path: Path


class TaskRunner(Protocol):
    def run(self, task: Any) -> Any: ...


class _RayWorker:
    """The body of one Ray actor: a worker that writes to its own machine and returns the file's bytes."""

    def __init__(self, make_worker: Callable[[], TaskRunner]) -> None:
        self._worker = make_worker()
        self._scratch = Path(tempfile.mkdtemp(prefix="aope_ray_worker_"))

    def run(self, task: FileTask) -> tuple[bytes, Any]:
        local = self._scratch / task.path.name
        try:
            result = self._worker.run(replace(task, path=local))  # type: ignore[type-var]
            return local.read_bytes(), result
        finally:
            local.unlink(missing_ok=True)


class RayPool:
    """`workers` Ray actors, each holding a worker of `make_worker` (picklable) and running tasks one after another."""

    def __init__(self, address: str, workers: int, make_worker: Callable[[], TaskRunner]) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        import ray

        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            if address == LOCAL:
                ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                         configure_logging=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        actor = ray.remote(num_cpus=1)(_RayWorker)
        self._actors = [actor.remote(make_worker) for _ in range(workers)]

    def run(self, tasks: Sequence[FileTask]) -> list[Any]:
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
