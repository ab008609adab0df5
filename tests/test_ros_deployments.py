"""Deployments on one ROS domain and nodes that fail (real launch.sh processes, an isolated domain per test).

Two launches without --instance each give exactly their headless results and say once that they share the
topics; a second simulator or a second agent of a role in one deployment ends both, naming both; a node that
fails stops the launch at once with that node's reason, and a failed simulator's code passes through."""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path

import pytest
from ros_support import (ROOT, VECTORS, launched_nodes, mapped_ports, module_command, own_segments,
                         remove_shm_left_by, ros_environment)

from aope_agents.deploy.forkserver import ForkServerError
from aope_agents.deploy.launch import Deployment, LaunchConfig
from aope_agents.ros.node import EXIT_POLICY_FAILED
from aope_agents.rollout.headless import EpisodeRunner
from aope_sim_node.sim.contract import episode_json
from aope_interfaces_py.deployment import EXIT_CONFLICT
from aope_sim_node.sim.orders import load_orders

pytestmark = [pytest.mark.ros, pytest.mark.slow]

_LAUNCH = "aope_agents.deploy.launch"


def _start_launch(tmp_path: Path, env: dict[str, str], name: str, *options: str) -> subprocess.Popen[str]:
    return subprocess.Popen(module_command(_LAUNCH, "--run-dir", str(tmp_path / name), *options), env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _deployment(tmp_path: Path, env: dict[str, str], name: str, run_id: int) -> Deployment:
    """Nodes started by the test (not by a launcher) as members of the deployment of `run_id`."""
    run_dir = tmp_path / name
    run_dir.mkdir()
    return Deployment(LaunchConfig(grace_s=5.0), run_dir, run_id=run_id, policy="first-valid",
                      policy_label="first-valid", env=env)


def test_two_launches_on_one_domain_give_their_solo_results(tmp_path: Path) -> None:
    # different policies and seeds: an answer taken from the other deployment would change the makespans; paced
    # (about 1 s of wall time per episode) so that the two runs overlap
    runs = {"a": (11, "F3-P7-R4-S2", 1), "b": (12, "F1-P6-R5-S2", 5)}
    with ros_environment(tmp_path) as env:
        launches = {name: _start_launch(tmp_path, env, name, "--run-id", str(run_id), "--policy", policy, "--seed",
                                        str(seed), "--episodes", "2", "--real-time-factor", "3500", "--summary",
                                        str(tmp_path / f"{name}.json"))
                    for name, (run_id, policy, seed) in runs.items()}
        outputs = {name: launch.communicate(timeout=180)[0] for name, launch in launches.items()}
    runner = EpisodeRunner(load_orders("LM"))
    windows = []
    for name, (run_id, policy, seed) in runs.items():
        assert launches[name].returncode == 0, outputs[name]
        summary = json.loads((tmp_path / f"{name}.json").read_text())
        assert summary["episodes"] == [episode_json(end) for end in runner.run(policy, [seed, seed + 1])]
        ros = summary["ros"]
        assert sum(ros["rejected"].values()) == 0 and ros["duplicates"] == 0, outputs[name]
        other = next(other_id for other, (other_id, _, _) in runs.items() if other != name)
        for node in ("sim", "fr", "pc", "pr1", "pr2"):
            log = (tmp_path / name / f"{node}.log").read_text()
            assert log.count("another deployment") == 1 and f"another deployment (run {other})" in log, log
        rows = [json.loads(line) for line in (tmp_path / name / "results.jsonl").read_text().splitlines()]
        windows.append((rows[0]["first_request_monotonic_s"], rows[-1]["ended_monotonic_s"]))
    (a_from, a_to), (b_from, b_to) = windows
    assert a_from < b_to and b_from < a_to, f"the two runs did not overlap: {windows}"


def test_a_second_simulator_of_a_deployment_ends_both_naming_both(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        other = _deployment(tmp_path, env, "other", 21)
        try:
            other.start("sim", "aope_sim_node.ros.node", {"orders": "LM"})
            started = time.monotonic()
            launch = _start_launch(tmp_path, env, "run", "--run-id", "21")
            output = launch.communicate(timeout=120)[0]
            took_s = time.monotonic() - started
            other_code = other.process("sim").handle.wait(60)
        finally:
            other.stop()
    assert launch.returncode == EXIT_CONFLICT, output
    other_log = (other.run_dir / "sim.log").read_text()
    pids = {other.process("sim").handle.pid, *map(int, re.findall(r"pid (\d+)", output))}
    assert f"the simulator exited with code {EXIT_CONFLICT}: [FATAL] [aope.sim]: two sim nodes in the deployment " \
           "of run 21" in output
    assert len(pids) == 2 and all(f"pid {pid}" in output and f"pid {pid}" in other_log for pid in pids), output
    assert other_code == EXIT_CONFLICT and took_s < 30  # long before the 30 s announcement timeout


def test_a_second_agent_of_a_role_ends_both_naming_both(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env, "run", 22)
        try:
            for name in ("pc", "pc_again"):
                deployment.start(name, "aope_agents.ros.node", {"role": "PC", "orders": "LM"})
            codes = [deployment.process(name).handle.wait(60) for name in ("pc", "pc_again")]
        finally:
            deployment.stop()
    assert codes == [EXIT_CONFLICT, EXIT_CONFLICT]
    pids = [deployment.process(name).handle.pid for name in ("pc", "pc_again")]
    for name in ("pc", "pc_again"):
        log = (deployment.run_dir / f"{name}.log").read_text()
        assert "two PC nodes in the deployment of run 22" in log and all(f"pid {pid}" in log for pid in pids), log


def test_a_replay_that_does_not_fit_stops_the_launch_at_once_with_the_agents_reason(tmp_path: Path) -> None:
    trace = VECTORS / "LM_seed1_first-valid.jsonl.gz"
    with ros_environment(tmp_path) as env:
        started = time.monotonic()
        launch = _start_launch(tmp_path, env, "run", "--seed", "2", "--policy", f"replay:{trace}")
        output = launch.communicate(timeout=120)[0]
        took_s = time.monotonic() - started
    assert launch.returncode == 1, output
    # the headless run names the same decision
    with pytest.raises(Exception, match=r"decision k=(\d+)") as headless:
        EpisodeRunner(load_orders("LM")).run(f"replay:{trace}", [2])
    k = re.search(r"decision k=(\d+)", str(headless.value)).group(1)  # type: ignore[union-attr]
    match = re.search(rf"node (\w+) exited with code {EXIT_POLICY_FAILED} before the end: \[FATAL\] "
                      rf"\[aope\.\1\]: /aope/\1/request: policy 'replay:{re.escape(str(trace))}' failed on k {k}: "
                      rf"replay of .*, decision k={k}: ", output)
    assert match is not None and match.group(1) in {"fr", "pc", "pr1", "pr2"}, output
    assert took_s < 30, f"{took_s:.1f} s: the launch waited for the simulator's 60 s timeout"
    assert "exited with code" in output and output.count("exited with code") == 1, output


def test_a_failed_simulator_passes_its_code_through(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        launch = _start_launch(tmp_path, env, "run", "--backend", "bogus")
        output = launch.communicate(timeout=120)[0]
    assert launch.returncode == 2, output
    assert "parameter 'backend' must be '', 'cpp' or 'python', got 'bogus'" in output, output



def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_the_nodes_are_processes_of_their_own_that_end_with_a_killed_launcher(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        launch = _start_launch(tmp_path, env, "run", "--serve", "--episodes", "0")
        try:
            sim_log = tmp_path / "run" / "sim.log"
            deadline = time.monotonic() + 60
            while not (sim_log.exists() and sim_log.read_text().count("announced policy") == 4):
                assert launch.poll() is None and time.monotonic() < deadline, launch.stdout.read()  # type: ignore
                time.sleep(0.1)
            nodes = {Path(f"/proc/{pid}/comm").read_text().strip(): pid for pid in launched_nodes(launch.pid)}
            assert sorted(nodes) == ["aope-fr", "aope-pc", "aope-pr1", "aope-pr2", "aope-sim"]
            assert all(os.getsid(pid) == pid for pid in nodes.values())  # Ctrl-C in a terminal reaches only the launcher
            segments = {path for pid in nodes.values() for path in own_segments(pid)}
            ports = {port for pid in nodes.values() for port in mapped_ports(pid)}
        finally:
            launch.kill()
            launch.communicate()
        deadline = time.monotonic() + 20
        while any(map(_alive, nodes.values())) and time.monotonic() < deadline:
            time.sleep(0.1)
        # the nodes end on their death signal with no supervisor left to remove what they could not: that is ours
        remove_shm_left_by(segments, ports)
        assert not [name for name, pid in nodes.items() if _alive(pid)]


def test_a_node_that_cannot_be_started_is_an_error_naming_it_and_the_others_run_on(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env, "run", run_id=9)
        try:
            deployment.start("fr", "aope_agents.ros.node", {"role": "FR", "policy": "first-valid"})
            fr_log, deadline = tmp_path / "run" / "fr.log", time.monotonic() + 60
            while "config AgentConfig" not in fr_log.read_text():  # up (a stop before its start-up ends races it)
                assert time.monotonic() < deadline, fr_log.read_text()
                time.sleep(0.05)
            with pytest.raises(ForkServerError, match=r"cannot start pc: module aope_agents\.no_such_node: "
                                                      r"ModuleNotFoundError"):
                deployment.start("pc", "aope_agents.no_such_node", {})
            assert deployment.process("fr").handle.poll() is None
        finally:
            deployment.stop()
    assert deployment.process("fr").handle.returncode == 0
