"""What the ROS tests share: an isolated domain, the deployment's processes, headless reference traces, trace
comparison and the Fast DDS shared-memory files a process owns (aope_agents.deploy.shm's, which the supervisor
uses too)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context

from aope_agents.deploy.forkserver import children, launched_nodes  # noqa: F401 (the tests take them from here)
from aope_agents.deploy.launch import Deployment, LaunchConfig
from aope_agents.deploy.shm import mapped_ports, own_segments, remove_unused_ports  # noqa: F401 (as children)
from aope_sim_node.sim.traces import Trace, read_trace
from aope_interfaces_py.domain import claim_domain_id
from aope_trainer.evaluation.trace import main as write_headless_trace

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT.parent / "shared" / "vectors"


@contextmanager
def ros_environment(tmp_path: Path) -> Iterator[dict[str, str]]:
    """Environment of a test's processes: its own ROS_DOMAIN_ID (lock-file claim), log dir, loopback only."""
    with claim_domain_id() as domain_id:
        yield {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_LOG_DIR": str(tmp_path / "ros_log"),
               "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
               "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def make_deployment(tmp_path: Path, env: dict[str, str], run_id: int, instance: str = "") -> Deployment:
    """A supervisor for the processes a test starts, logging into tmp_path/run (first-valid by default)."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    return Deployment(LaunchConfig(instance=instance, grace_s=5.0), run_dir, run_id=run_id, policy="first-valid",
                      policy_label="first-valid", env=env)


@contextmanager
def ros_context(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Iterator[Context]:
    """An rclpy context in the test's own process, on the domain of `env` (ros_environment)."""
    for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(name, env[name])
    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
        context.destroy()  # the participant (and its shared-memory port) now, not at exit


def module_command(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def ctl(env: dict[str, str], *args: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    """scripts/aope_ctl.sh ARGS as a user runs it."""
    return subprocess.run([str(ROOT / "scripts" / "aope_ctl.sh"), *args], env=env, capture_output=True, text=True,
                          timeout=timeout_s)


def watch_shm(pids: list[int], seen: set[str]) -> None:
    """Add the participant segments of these processes to `seen` (polled while they run)."""
    for pid in pids:
        seen |= own_segments(pid)


def remove_shm_left_by(segments: set[str], ports: set[str]) -> None:
    """Remove what killed processes no supervisor of ours watched could not: their participant `segments`, and
    those of the `ports` they had mapped that no one maps now (what the launcher does for its own nodes)."""
    for path in segments:
        Path(path).unlink(missing_ok=True)
    remove_unused_ports(ports)


def leftover(files: set[str]) -> set[str]:
    return {path for path in files if os.path.exists(path)}


def run_launch(command: list[str], env: dict[str, str], timeout_s: float = 120.0) -> tuple[int, str, set[str]]:
    """Run the launcher; returns (exit code, output, the shared-memory segments its nodes owned)."""
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    segments: set[str] = set()
    deadline = time.monotonic() + timeout_s
    try:
        while process.poll() is None and time.monotonic() < deadline:
            watch_shm(launched_nodes(process.pid), segments)
            time.sleep(0.05)
    finally:
        if process.poll() is None:
            process.terminate()  # the launcher stops its nodes on SIGTERM
    output = process.communicate(timeout=60)[0].decode()
    return process.returncode, output, segments


def headless_trace(tmp_path: Path, orders: str, seed: int, policy: str) -> Trace:
    out = tmp_path / f"headless_{orders}_{seed}_{re.sub(r'[^A-Za-z0-9.-]', '_', policy)}.jsonl.gz"
    if write_headless_trace(["--orders", orders, "--seed", str(seed), "--policy", policy, "--out", str(out)]) != 0:
        raise RuntimeError(f"headless trace of {orders} seed {seed} {policy} failed")
    return read_trace(out)


def assert_same_trace(ros: Trace, reference: Trace, tolerance: float = 1e-9) -> None:
    """Every decision equal (agent, frame, action, mask exactly; actor input and global state to 1e-9)."""
    assert ros.end == reference.end, (ros.path, ros.end, reference.end)
    assert len(ros.decisions) == len(reference.decisions)
    for a, b in zip(ros.decisions, reference.decisions):
        assert (a.k, a.agent, a.frame, a.action) == (b.k, b.agent, b.frame, b.action), f"{ros.path} decision {a.k}"
        assert np.array_equal(a.mask, b.mask), f"{ros.path} decision {a.k}: mask"
        np.testing.assert_allclose(a.actor_input, b.actor_input, rtol=0, atol=tolerance)
        np.testing.assert_allclose(a.global_state, b.global_state, rtol=0, atol=tolerance)


def wait_for(predicate: object, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(poll_s)
    raise TimeoutError(f"{what} not within {timeout_s} s")


def launched_node(launcher: subprocess.Popen[bytes], name: str, run_dir: Path) -> int:
    """The PID of the launcher's node `name` (aope-pc, ...) once the simulator has sent its first request."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and launcher.poll() is None:
        sim_log = run_dir / "sim.log"
        if sim_log.exists() and "first request" in sim_log.read_text():
            for pid in launched_nodes(launcher.pid):
                if Path(f"/proc/{pid}/comm").read_text().strip() == name:
                    return pid
        time.sleep(0.05)
    raise TimeoutError(f"no first request and {name}")


def launch_with_a_stopped_node(args: list[str], env: dict[str, str], run_dir: Path, node: str, after_s: float,
                               stop_s: float) -> tuple[int, str]:
    """Run launch.py with `args` (and --run-dir run_dir); after_s after the first request stop its node `node`
    (SIGSTOP, by its PID: a process of this launch) for stop_s, then continue it; (exit code, output)."""
    launcher = subprocess.Popen(module_command("aope_agents.deploy.launch", *args, "--run-dir", str(run_dir)),
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        pid = launched_node(launcher, node, run_dir)
        time.sleep(after_s)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stop_s)
        os.kill(pid, signal.SIGCONT)
        output = launcher.communicate(timeout=90)[0].decode()
    finally:
        if launcher.poll() is None:
            launcher.kill()
    return launcher.returncode, output
