"""RUN/run.json: what a run is (its settings, order set, seed rule) and how it was made — its segments, one per
start or resume, each with the iterations it trained and the code revision that trained them.

    "segments": [{"first_iteration": 1, "last_iteration": 311, "code_revision": "999f0c2…", "command": "…"},
                 {"first_iteration": 312, "last_iteration": 843, "code_revision": "cb4a81c…+dirty", …}]

`code_revision` is aope_interfaces_py.provenance.code_revision()'s (`+dirty`: tracked files differed from it). A
segment's `last_iteration` is that of the run's latest checkpoint when it last wrote one (first_iteration − 1 for
none): the iterations after it, lost to a kill, are trained again by the next segment, and the resume sets it to
the checkpoint it resumes from. A run.json written before segments (`code_revision` and `resumes` only) gets them
from those at its next resume; `code_revision` (the first segment's) and `resumes` (each resume's iteration,
command and revision) are still written for the readers of that form. `early_stop` (the fields of
aope_trainer.train.early_stop.Plateau) says where --early-stop ended the run; a resume that trains on drops it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from aope_interfaces_py.files import write_json_atomic

__all__ = ["RUN_JSON", "RunRecord", "read_record"]

RUN_JSON = "run.json"


def read_record(run_dir: Path) -> dict[str, Any]:
    path = run_dir / RUN_JSON
    if not path.is_file():
        raise ValueError(f"--resume: {path} does not exist (nothing to resume)")
    return json.loads(path.read_text(encoding="utf-8"))


def _segment(first: int, last: int, revision: str, command: str) -> dict[str, Any]:
    return {"first_iteration": first, "last_iteration": last, "code_revision": revision, "command": command}


def _past_segments(record: dict[str, Any], resumed_from: int) -> list[dict[str, Any]]:
    """The segments of a run resumed from its checkpoint at `resumed_from`, the last one ending there."""
    if "segments" in record:
        segments = [dict(segment) for segment in record["segments"]]
    else:  # a run.json written before segments: its start, then one segment per resume
        starts = [{"iteration": 0, "command": record["command"], "code_revision": record["code_revision"]},
                  *record.get("resumes", [])]
        ends = [start["iteration"] for start in starts[1:]] + [resumed_from]
        segments = [_segment(start["iteration"] + 1, end, start["code_revision"], start["command"])
                    for start, end in zip(starts, ends)]
    if segments:
        segments[-1]["last_iteration"] = resumed_from
    return segments


class RunRecord:
    """run.json of one call: written when the call opens the run and each time the run's latest checkpoint moves."""

    def __init__(self, run_dir: Path, record: dict[str, Any]) -> None:
        self.path = run_dir / RUN_JSON
        self.record = record

    @classmethod
    def new(cls, run_dir: Path, description: dict[str, Any], command: str, revision: str) -> RunRecord:
        """A new run's record: its description, then its first segment (from iteration 1)."""
        return cls(run_dir, {**description, "command": command, "code_revision": revision, "resumes": [],
                             "segments": [_segment(1, 0, revision, command)]})

    @classmethod
    def resumed(cls, run_dir: Path, recorded: dict[str, Any], changed: dict[str, Any], resumed_from: int,
                command: str, revision: str) -> RunRecord:
        """A resumed run's record: the settings a resume may change updated, this call added as a resume and as a
        segment from the iteration after its checkpoint."""
        recorded = {key: value for key, value in recorded.items() if key != "early_stop"}  # it trains on
        return cls(run_dir, {
            **recorded, "config": {**recorded["config"], **changed},
            "resumes": [*recorded.get("resumes", []),
                        {"iteration": resumed_from, "command": command, "code_revision": revision}],
            "segments": [*_past_segments(recorded, resumed_from), _segment(resumed_from + 1, resumed_from, revision,
                                                                           command)]})

    def write(self) -> None:
        write_json_atomic(self.path, self.record)

    def stopped_early(self, plateau: dict[str, Any]) -> None:
        """--early-stop ended the run: where and why (aope_trainer.train.early_stop.Plateau's fields)."""
        self.record["early_stop"] = plateau
        self.write()

    def trained_until(self, iteration: int) -> None:
        """The run's latest checkpoint is now at `iteration`: this call's segment ends there."""
        self.record["segments"][-1]["last_iteration"] = iteration
        self.write()
