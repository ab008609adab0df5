"""The simulator node's side channel to the launcher, without ROS: files in the run directory that launch.sh reads
while the node runs (aope_agents.deploy.launch), and one it writes, written and read only here.

- results.jsonl (`results_path`): one JSON line per ended episode, appended once the episode is reported —
  episode_result's fields (the EpisodeEnd's, the episode uid, wall and CPU seconds, the refused, duplicate and
  re-sent answers, the fallback decisions per '<AGENT>.<reason>', round-trip latencies). A reader follows it line by line (ResultsFollower).
- progress.json (`progress_path`): the running episode's episode, seed, sim_s and wall_s so far, rewritten whole
  every second (a reader never sees a part).
- ended_agents.json (`ended_agents_path`, the other way: launch.sh writes it, the simulator reads it): the agents
  (FR, PC, PR1, PR2) whose node ended for good under --fallback, a JSON list rewritten whole.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_interfaces_py.files import write_text_atomic
from aope_sim_node.episode.ledger import EpisodeLedger
from aope_sim_node.sim.contract import EpisodeEnd, episode_json

__all__ = ["ENDED_AGENTS_FILE", "PROGRESS_FILE", "RESULTS_FILE", "Progress", "ResultsFollower", "append_result",
           "episode_result", "read_ended_agents", "read_progress", "write_ended_agents", "write_progress"]

RESULTS_FILE = "results.jsonl"
PROGRESS_FILE = "progress.json"
ENDED_AGENTS_FILE = "ended_agents.json"


def _percentiles(samples: list[float]) -> dict[str, float]:
    if not samples:
        return {}
    values = np.asarray(samples)
    return {f"p{q}": float(np.percentile(values, q)) for q in (50, 95, 99)} | {"max": float(values.max())}


def episode_result(end: EpisodeEnd, ledger: EpisodeLedger, wall_s: float, cpu_s: float,
                   first_request_monotonic_s: float | None, ended_monotonic_s: float,
                   round_trips_ms: list[float]) -> dict[str, Any]:
    """An ended episode's line of the results file (cpu_s: the simulator node's CPU seconds in the episode)."""
    return episode_json(end) | {
        "run": ledger.run, "episode": ledger.episode, "wall_s": wall_s, "sim_node_cpu_s": cpu_s,
        "first_request_monotonic_s": first_request_monotonic_s, "ended_monotonic_s": ended_monotonic_s,
        "rejected": ledger.rejected, "duplicates": ledger.duplicates, "resent": ledger.resent,
        "fallbacks": ledger.fallbacks,
        "round_trip_ms": _percentiles(round_trips_ms),
        "round_trip_samples_ms": [round(v, 4) for v in round_trips_ms],
    }


def append_result(path: Path, result: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as stream:
        stream.write(json.dumps(result) + "\n")


class ResultsFollower:
    """Follows a results file as the simulator appends to it: each poll gives the lines that became complete."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.results: list[dict[str, Any]] = []

    def poll(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        with self.path.open("rb") as stream:
            stream.seek(self.offset)
            data = stream.read()
        complete = data[: data.rfind(b"\n") + 1]
        self.offset += len(complete)
        new = [json.loads(line) for line in complete.decode().splitlines() if line.strip()]
        self.results += new
        return new


@dataclass(frozen=True)
class Progress:
    """The running episode so far."""

    episode: int
    seed: int
    sim_s: float
    wall_s: float


def write_progress(path: Path, progress: Progress) -> None:
    write_text_atomic(path, json.dumps({"episode": progress.episode, "seed": progress.seed, "sim_s": progress.sim_s,
                                        "wall_s": progress.wall_s}))


def write_ended_agents(path: Path, agents: list[str]) -> None:
    write_text_atomic(path, json.dumps(sorted(agents)))


def read_ended_agents(path: Path) -> set[str]:
    """The agents the ended-agents file names (none while there is no file)."""
    try:
        return set(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError):
        return set()


def read_progress(path: Path) -> Progress | None:
    """The progress file's content; None while there is none (no episode has run for a second yet)."""
    try:
        fields = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return Progress(fields["episode"], fields["seed"], fields["sim_s"], fields["wall_s"])
