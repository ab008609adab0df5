"""Collection workers as Ray actors (`CollectorConfig.ray`): the way to spread collection over several machines.

Each actor holds one worker made by the factory it is given (the collector's own, with its simulators), writes its share of the episodes to a
file of its own machine and sends the file's bytes back, so the bag directory is complete on the trainer's machine
whatever storage the workers have. The episodes are those of the process pool bit for bit: every episode depends
only on its seed and the policies handed over with the call.

`ray="local"` starts a private Ray instance on 127.0.0.1 with one CPU per worker, no dashboard and no usage
statistics (nothing leaves the machine); any other value is the address HOST:PORT of a running cluster
(`ray.init(address)`, e.g. one of scripts/ray_cluster.sh), and one where nothing answers is a ValueError naming it.
Everything a worker needs travels with the actor and its tasks (the order set, the policies' weights): the
workers' machines need the installed project only.
"""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

__all__ = ["LOCAL", "FileTask", "RayPool", "TaskRunner", "check_address", "connect", "ray_environment"]

LOCAL = "local"
_CONNECT_TIMEOUT_S = 5.0


def ray_environment(address: str) -> dict[str, str]:
    """What Ray must find in the environment before it is imported: no usage statistics, and for a cluster on
    this machine, a one-machine Ray — Ray 2.60 otherwise replaces 127.0.0.1 by the machine's non-loopback
    address, in the address it connects to and in the address it advertises."""
    host = address.rsplit(":", 1)[0]
    loopback = address == LOCAL or host == "localhost" or host.startswith("127.")
    return {"RAY_USAGE_STATS_ENABLED": "0", **({"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"} if loopback else {})}


def check_address(address: str) -> None:
    """ValueError naming the address unless it is local or something listens there (ray.init would retry for a
    minute): what a command checks before it starts any work."""
    if address == LOCAL:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--ray {address}: expected local or HOST:PORT of a running Ray cluster")
    try:
        socket.create_connection((host, int(port)), timeout=_CONNECT_TIMEOUT_S).close()
    except OSError as error:
        raise ValueError(f"--ray {address}: no Ray cluster answers there ({error.strerror or error})") from None


def connect(address: str, cpus: int) -> bool:
    """Make this process a Ray driver: of a private instance with `cpus` CPUs (address local) or of the cluster
    at `address`; False if it was one already (then the caller must not shut Ray down)."""
    for name, value in ray_environment(address).items():
        os.environ.setdefault(name, value)
    check_address(address)
    import ray

    if ray.is_initialized():
        return False
    if address == LOCAL:
        ray.init(num_cpus=cpus, include_dashboard=False, _node_ip_address="127.0.0.1", configure_logging=False,
                 log_to_driver=False)
        return True
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError) as error:  # e.g. not a Ray cluster, or a token that is not its own
        raise ValueError(f"--ray {address}: {str(error).splitlines()[0]}") from None
    return True


class FileTask(Protocol):
    """A frozen dataclass task whose worker writes one file, at `path`."""

    path: Path


class TaskRunner(Protocol):
    def run(self, task: Any) -> Any: ...


class _RayWorker:
    """The body of one Ray actor: a worker that writes to its own machine and returns the file's bytes."""

    def __init__(self, make_worker: Callable[[], TaskRunner]) -> None:
        self._worker = make_worker()

    def run(self, task: FileTask) -> tuple[bytes, Any]:
        # a directory per task, not per actor: a killed actor would leave its directory behind
        with tempfile.TemporaryDirectory(prefix="aope_ray_worker_") as scratch:
            local = Path(scratch) / task.path.name
            result = self._worker.run(replace(task, path=local))  # type: ignore[type-var]
            return local.read_bytes(), result


class RayPool:
    """`workers` Ray actors, each holding a worker of `make_worker` (picklable) and running tasks one after another."""

    def __init__(self, address: str, workers: int, make_worker: Callable[[], TaskRunner]) -> None:
        self._started = connect(address, workers)
        import ray

        self._ray = ray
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
