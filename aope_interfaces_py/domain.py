"""Claiming a ROS_DOMAIN_ID of one's own (no ROS import): tests and benchmarks isolate their deployments this way.

Processes on different domain ids do not see each other (STACK.md); a lock file per id in the temporary directory
makes the claim exclusive among everyone who claims through this function, in any process.
"""

from __future__ import annotations

import fcntl
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ["DOMAIN_LOCK_DIR", "claim_domain_id"]

DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "aope-ros-domains"


@contextmanager
def claim_domain_id() -> Iterator[int]:
    """A ROS_DOMAIN_ID in 1..100 that no other holder of the same lock files uses, for the block's duration."""
    DOMAIN_LOCK_DIR.mkdir(exist_ok=True)
    for domain_id in range(1, 101):
        handle: IO[str] = open(DOMAIN_LOCK_DIR / f"{domain_id}.lock", "w")  # noqa: SIM115 - held while in use
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        try:
            yield domain_id
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    raise RuntimeError(f"no free ROS domain id in 1..100 (locks in {DOMAIN_LOCK_DIR})")
