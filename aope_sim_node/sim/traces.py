"""Decision traces in the format of ../shared/vectors/README.md (gzip'd JSON lines: header, decisions, end).

Reading is used by `replay:FILE`; writing by `python -m aope_trainer.evaluation.trace`. Both live here, in one place, so
the two cannot drift apart.
"""

from __future__ import annotations

import gzip
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from aope_interfaces_py.agents import AGENT_NAMES, AgentId

__all__ = ["TRACE_FORMAT", "Trace", "TraceDecision", "TraceFormatError", "TraceWriter", "read_trace"]

TRACE_FORMAT = 1


class TraceFormatError(ValueError):
    """A trace file that is not in the format of ../shared/vectors/README.md (names file and line)."""


@dataclass(frozen=True)
class TraceDecision:
    k: int
    agent: AgentId
    frame: int
    action: int
    mask: np.ndarray
    """int8 0/1"""
    actor_input: np.ndarray
    global_state: np.ndarray


@dataclass(frozen=True)
class Trace:
    path: Path
    header: dict[str, Any]
    decisions: tuple[TraceDecision, ...]
    """decisions[k] is decision k"""
    end: dict[str, Any]


def _field(path: Path, line_no: int, record: dict[str, Any], name: str) -> Any:
    if name not in record:
        raise TraceFormatError(f"{path} line {line_no}: missing field {name!r} in a {record.get('kind')!r} line")
    return record[name]


def _decision(path: Path, line_no: int, record: dict[str, Any], expected_k: int) -> TraceDecision:
    k = _field(path, line_no, record, "k")
    if k != expected_k:
        raise TraceFormatError(f"{path} line {line_no}: decision k must be {expected_k} (decisions in order),"
                               f" got {k!r}")
    agent_name = _field(path, line_no, record, "agent")
    if agent_name not in AGENT_NAMES:
        raise TraceFormatError(f"{path} line {line_no}: agent must be one of {', '.join(AGENT_NAMES)},"
                               f" got {agent_name!r}")
    try:
        return TraceDecision(
            k=k,
            agent=AgentId[agent_name],
            frame=int(_field(path, line_no, record, "frame")),
            action=int(_field(path, line_no, record, "action")),
            mask=np.asarray(_field(path, line_no, record, "mask"), dtype=np.int8),
            actor_input=np.asarray(_field(path, line_no, record, "actor_input"), dtype=np.float64),
            global_state=np.asarray(_field(path, line_no, record, "global_state"), dtype=np.float64),
        )
    except (TypeError, ValueError) as error:
        raise TraceFormatError(f"{path} line {line_no}: decision {k}: {error}") from None


def read_trace(path: str | Path) -> Trace:
    """Load a whole trace; TraceFormatError names the file, the line and the problem."""
    path = Path(path)
    header: dict[str, Any] | None = None
    end: dict[str, Any] | None = None
    decisions: list[TraceDecision] = []
    try:
        with gzip.open(path, "rt", encoding="utf-8") as stream:
            for line_no, line in enumerate(stream, start=1):
                try:
                    record = json.loads(line)
                except json.JSONDecodeError as error:
                    raise TraceFormatError(f"{path} line {line_no}: not JSON ({error.msg})") from None
                kind = record.get("kind") if isinstance(record, dict) else None
                if end is not None:
                    raise TraceFormatError(f"{path} line {line_no}: a {kind!r} line after the end line")
                if kind == "header":
                    if line_no != 1:
                        raise TraceFormatError(f"{path} line {line_no}: a second header line")
                    header = record
                elif header is None:
                    raise TraceFormatError(f"{path} line {line_no}: the first line must be the header, got {kind!r}")
                elif kind == "decision":
                    decisions.append(_decision(path, line_no, record, len(decisions)))
                elif kind == "end":
                    end = record
                else:
                    raise TraceFormatError(f"{path} line {line_no}: kind must be header, decision or end,"
                                           f" got {kind!r}")
    except (OSError, EOFError) as error:
        raise TraceFormatError(f"{path}: cannot read the trace ({error})") from None
    if header is None or end is None:
        raise TraceFormatError(f"{path}: incomplete trace: {'no header' if header is None else 'no end line'}")
    if header.get("format") != TRACE_FORMAT:
        raise TraceFormatError(f"{path} line 1: format must be {TRACE_FORMAT}, got {header.get('format')!r}")
    return Trace(path=path, header=header, decisions=tuple(decisions), end=end)


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in values]


class TraceWriter:
    """Writes one episode: header on open, decision() per decision, end() once, then close (use `with`).

    The lines go to a side file that replaces `path` only when the end line was written, so a failed run
    never leaves a truncated trace that looks complete.
    """

    def __init__(self, path: str | Path, dataset: str, seed: int, policy: str) -> None:
        self.path = Path(path)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._stream: IO[str] = gzip.open(self._partial, "wt", encoding="utf-8")
        self._k = 0
        self._ended = False
        self._write({"kind": "header", "dataset": dataset, "seed": seed, "policy": policy, "format": TRACE_FORMAT})

    def _write(self, record: dict[str, Any]) -> None:
        self._stream.write(json.dumps(record) + "\n")

    def decision(self, agent: AgentId, frame: int, action: int, mask: np.ndarray, actor_input: np.ndarray,
                 global_state: np.ndarray) -> None:
        self._write({"kind": "decision", "k": self._k, "agent": AGENT_NAMES[agent], "frame": int(frame),
                     "action": int(action), "mask": [int(m) for m in mask], "actor_input": _floats(actor_input),
                     "global_state": _floats(global_state)})
        self._k += 1

    def end(self, t_end: int, makespan_s: float, decisions: dict[str, int]) -> None:
        self._write({"kind": "end", "t_end": int(t_end), "makespan_s": makespan_s, "decisions": dict(decisions)})
        self._ended = True

    def close(self) -> None:
        self._stream.close()
        if self._ended:
            os.replace(self._partial, self.path)
        else:
            self._partial.unlink(missing_ok=True)

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
