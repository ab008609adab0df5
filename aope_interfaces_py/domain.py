"""Claiming a ROS_DOMAIN_ID of one's own (no ROS import): tests and benchmarks isolate their deployments this way.
And announcing a recorder to the simulators started later on the same machine and domain.

Processes on different domain ids do not see each other (STACK.md); a lock file per id in the temporary directory
makes the claim exclusive among everyone who claims through this function, in any process.

A recorder started before a deployment must record it whole, so the simulator waits for it before its first
episode; but DDS finds a participant that was there first only at its next announcement (STACK.md: ~1.5 s), later
than the agents are there. So a recorder also announces itself with a file (announce_recorder), which a starting
simulator reads at once (announced_recorders).
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ["DOMAIN_LOCK_DIR", "RECORDER_DIR", "announce_recorder", "announced_recorders", "claim_domain_id"]

DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "aope-ros-domains"
RECORDER_DIR = Path(tempfile.gettempdir()) / "aope-recorders"
"""One file per running recorder: '<ROS_DOMAIN_ID>-<pid>', holding its ready topic and its start time."""


@contextmanager
def claim_domain_id() -> Iterator[int]:
    """A ROS_DOMAIN_ID in 1..100 that no other holder of the same lock files uses, for the block's duration, and on
    which no process of this machine runs (an earlier holder's may outlive its claim for a moment)."""
    DOMAIN_LOCK_DIR.mkdir(exist_ok=True)
    in_use = _domains_in_use()  # once: an earlier holder's processes only end, none starts on a free id
    for domain_id in range(1, 101):
        handle: IO[str] = open(DOMAIN_LOCK_DIR / f"{domain_id}.lock", "w")  # noqa: SIM115 - held while in use
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        if domain_id in in_use:  # a released claim's processes, still ending, would join this one's graph
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
            continue
        try:
            yield domain_id
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    raise RuntimeError(f"no free ROS domain id in 1..100 (each locked in {DOMAIN_LOCK_DIR} or in use by a process)")


def _domains_in_use() -> set[int]:
    """The ROS_DOMAIN_IDs that processes of this machine were started with (in their environment)."""
    in_use = set()
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            entries = environ.read_bytes().split(b"\0")
        except OSError:  # ended meanwhile, or another user's
            continue
        for entry in entries:
            if entry.startswith(b"ROS_DOMAIN_ID=") and entry[14:].isdigit():
                in_use.add(int(entry[14:]))
    return in_use


def _domain_id() -> str:
    return os.environ.get("ROS_DOMAIN_ID") or "0"


@contextmanager
def announce_recorder(ready_topic: str) -> Iterator[None]:
    """While the block runs, this process is announced as a recorder whose ready announcement comes on
    `ready_topic` (the file is removed at the end; one left by a killed process counts for nothing)."""
    RECORDER_DIR.mkdir(exist_ok=True)
    path = RECORDER_DIR / f"{_domain_id()}-{os.getpid()}"
    path.write_text(f"{ready_topic}\n{_start_time(os.getpid())}")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def announced_recorders(ready_topic: str) -> set[int]:
    """The pids of the running processes of this machine and ROS_DOMAIN_ID announced as recorders on this topic.
    A file whose process has gone is removed: its pid may be another process's by now (pids are reused)."""
    pids = set()
    for path in RECORDER_DIR.glob(f"{_domain_id()}-*"):
        try:
            pid = int(path.name.rpartition("-")[2])
            topic, _, started = path.read_text().partition("\n")
        except (OSError, ValueError):
            continue
        if not started or started != _start_time(pid):  # gone, or a file of the format without start times
            path.unlink(missing_ok=True)
        elif topic == ready_topic:
            pids.add(pid)
    return pids


def _start_time(pid: int) -> str:
    """When the process started, in clock ticks since boot ('' if there is none): with the pid, a process's
    identity."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rpartition(")")[2].split()[19]  # field 22; the name before ")" may hold spaces
