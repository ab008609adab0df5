"""Opt-in tracemalloc snapshots of a node at chosen episode counts: how the soak benchmark finds what grows.

    AOPE_TRACEMALLOC=DIR:500,5000 scripts/launch.sh ...     (or scripts/soak.sh --tracemalloc 500,5000)

With the variable set, each node (simulator, agents, standalone recorder) traces its Python allocations from its
start (tracemalloc, TRACE_FRAMES frames) and, when the episodes it has seen reach each count, dumps a snapshot to
DIR/<node>-<pid>-ep<count>.snapshot (tracemalloc.Snapshot.load reads it; the soak benchmark diffs the first and
the last per node). Unset, nothing is traced. Tracing slows a node several times (an LM episode took 3-4 s
instead of ~0.5 s on the loaded two cores): for diagnosis only.
"""

from __future__ import annotations

import gc
import os
import tracemalloc
from pathlib import Path

__all__ = ["ENV", "TRACE_FRAMES", "EpisodeSnapshots", "snapshot_name"]

ENV = "AOPE_TRACEMALLOC"
TRACE_FRAMES = 6
"""frames kept per allocation: enough to see which node code a library allocation came from"""


def snapshot_name(node: str, pid: int, episodes: int) -> str:
    return f"{node}-{pid}-ep{episodes}.snapshot"


class EpisodeSnapshots:
    """Dumps a snapshot at each episode count asked for by ENV; `from_env` gives None when the variable is unset."""

    def __init__(self, node: str, directory: Path, counts: list[int]) -> None:
        self.node = node
        self.directory = directory
        self._due = sorted(set(counts))
        tracemalloc.start(TRACE_FRAMES)

    @classmethod
    def from_env(cls, node: str) -> EpisodeSnapshots | None:
        value = os.environ.get(ENV)
        if not value:
            return None
        directory, sep, counts = value.rpartition(":")
        try:
            episodes = [int(count) for count in counts.split(",")]
        except ValueError:
            episodes = []
        if not sep or not directory or not episodes or min(episodes) < 0:
            raise ValueError(f"{ENV} must be DIR:COUNT[,COUNT...] (episode counts >= 0), got {value!r}")
        return cls(node, Path(directory), episodes)

    def episodes_seen(self, count: int) -> None:
        """The node has seen `count` episodes: dump the snapshots that are due."""
        while self._due and count >= self._due[0]:
            gc.collect()  # what is still held, not what awaits the cycle collector
            self.directory.mkdir(parents=True, exist_ok=True)
            tracemalloc.take_snapshot().dump(str(self.directory / snapshot_name(self.node, os.getpid(),
                                                                                 self._due.pop(0))))
