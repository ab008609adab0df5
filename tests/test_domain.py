"""claim_domain_id: a domain whose earlier holder's processes still run is not handed out again until they end
(the test_recorder_standalone flake: a recorder of the test before, still ending, joined the next test's graph)."""

from __future__ import annotations

import os
import subprocess
import sys

from aope_interfaces_py.domain import claim_domain_id


def test_a_released_domain_waits_for_its_processes_to_end() -> None:
    with claim_domain_id() as first:
        process = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                                   env={**os.environ, "ROS_DOMAIN_ID": str(first)})
    try:
        with claim_domain_id() as while_running:
            assert while_running != first
    finally:
        process.kill()
        process.wait()
    with claim_domain_id() as after:
        assert after == first
