"""A learned policy over ROS: launch.sh with `ckpt:` (five real processes, each agent node loading its actor)
gives the headless trace of the same checkpoint and seeds, and its summary names the resolved ids and their
checkpoint."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import pytest
from learned_support import make_checkpoint
from ros_support import (
    ROOT,
    assert_same_trace,
    headless_trace,
    launched_nodes,
    module_command,
    ros_environment,
    run_launch,
    wait_for,
)

from aope_agents.policies.registry import resolve
from aope_sim_node.ros.node import trace_file_name
from aope_sim_node.sim.orders import load_orders
from aope_sim_node.sim.traces import read_trace

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_learned_policy_over_ros_gives_the_headless_trace(tmp_path: Path) -> None:
    lm = load_orders("LM")
    checkpoint = tmp_path / "ckpt"
    make_checkpoint(checkpoint, lm, seed=12, output_gain=1.0)
    spec = f"ckpt:{checkpoint}"
    joint = resolve(spec, lm)
    traces, summary = tmp_path / "traces", tmp_path / "summary.json"
    with ros_environment(tmp_path) as env:
        code, output, _ = run_launch(
            module_command("aope_agents.deploy.launch", "--orders", "LM", "--seed", "5", "--episodes", "2",
                           "--policy", spec, "--trace", str(traces), "--summary", str(summary),
                           "--run-dir", str(tmp_path / "run")), env, timeout_s=180.0)
    assert code == 0, output
    for seed in (5, 6):
        assert_same_trace(read_trace(traces / trace_file_name("LM", seed, joint.name)),
                          headless_trace(tmp_path, "LM", seed, spec))
    data = json.loads(summary.read_text())
    assert data["policy"] == joint.name and data["policies"] == joint.provenance


def _mapped_libraries(pid: int) -> set[str]:
    return {Path(line.split()[-1]).name for line in Path(f"/proc/{pid}/maps").read_text().splitlines()
            if line.endswith(".so") or ".so." in line}


def test_agent_nodes_act_with_the_bundled_policy_without_torch(tmp_path: Path) -> None:
    """torch's import was most of a learned launch's start-up, four times over: no node of a `--policy cdsc`
    deployment loads it (its libraries would be mapped)."""
    run_dir = tmp_path / "run"
    with ros_environment(tmp_path) as env:
        launcher = subprocess.Popen(
            module_command("aope_agents.deploy.launch", "--policy", "cdsc", "--seed", "10001", "--real-time-factor",
                           "100", "--run-dir", str(run_dir)),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            wait_for(lambda: "first request" in (run_dir / "sim.log").read_text(errors="replace")
                     if (run_dir / "sim.log").exists() else False, 60, "the first request")
            nodes = launched_nodes(launcher.pid)
            libraries = {Path(f"/proc/{pid}/comm").read_text().strip(): _mapped_libraries(pid) for pid in nodes}
            launcher.send_signal(signal.SIGINT)
            output = launcher.communicate(timeout=60)[0].decode()
        finally:
            if launcher.poll() is None:
                launcher.kill()
    assert launcher.returncode == 130, output
    assert sorted(libraries) == ["aope-fr", "aope-pc", "aope-pr1", "aope-pr2", "aope-sim"]
    for node, names in libraries.items():
        assert any(name.startswith("_core.") for name in names), (node, sorted(names))  # the actors' forward pass
        assert not any(name.startswith(("libtorch", "libc10")) for name in names), (node, sorted(names))

