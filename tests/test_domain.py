"""claim_domain_id and the recorder announcements, without ROS: a domain whose earlier holder's processes still
run is not handed out again until they end, and an announcement counts only while the process that wrote it runs,
not once its pid is another process's (both were CI flakes: an earlier test's recorder joined the next test's
graph; a killed recorder's file made a serving simulator wait for a pid reused by an unrelated process)."""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import ExitStack

import pytest

from aope_interfaces_py.domain import RECORDER_DIR, announce_recorder, announced_recorders, claim_domain_id

TOPIC = "/aope/recorder/ready"


def _sleeper(**env: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env={**os.environ, **env})


def _claims_up_to(domain_id: int) -> list[int]:
    """The ids that claims, each held while the next is made, hand out until one passes `domain_id` (an earlier
    test's lingering process may free a lower id meanwhile, so the first claim alone proves nothing)."""
    with ExitStack() as held:
        claimed = [held.enter_context(claim_domain_id())]
        while claimed[-1] <= domain_id:
            claimed.append(held.enter_context(claim_domain_id()))
    return claimed


def test_a_released_domain_waits_for_its_processes_to_end() -> None:
    with claim_domain_id() as first:
        process = _sleeper(ROS_DOMAIN_ID=str(first))
    try:
        assert first not in _claims_up_to(first)
    finally:
        process.kill()
        process.wait()
    assert first in _claims_up_to(first)


def test_an_announcement_counts_only_while_its_own_process_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    with claim_domain_id() as domain_id:
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
        other = _sleeper()
        try:
            RECORDER_DIR.mkdir(exist_ok=True)
            reused = RECORDER_DIR / f"{domain_id}-{other.pid}"  # a killed recorder's file, its pid now other's
            reused.write_text(f"{TOPIC}\n1")
            with announce_recorder(TOPIC):
                assert announced_recorders(TOPIC) == {os.getpid()}
                assert announced_recorders("/other/ready") == set()
            assert not reused.exists()
            reused.write_text(TOPIC)  # the format before start times: it cannot show whose it was
            assert announced_recorders(TOPIC) == set() and not reused.exists()
        finally:
            other.kill()
            other.wait()
        assert announced_recorders(TOPIC) == set()
