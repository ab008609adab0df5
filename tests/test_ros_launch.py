"""scripts/launch.sh end to end: five real processes on an isolated domain reproduce the headless decision traces
(first-valid against the original's trace, random and a rule combination against our headless run), write the
summary of evaluate.sh --json, and leave no Fast DDS file of theirs in /dev/shm after the clean stop."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from ros_support import (
    ROOT,
    VECTORS,
    assert_same_trace,
    children,
    headless_trace,
    launched_nodes,
    leftover,
    mapped_ports,
    module_command,
    own_segments,
    remove_shm_left_by,
    run_launch,
    ros_environment,
    wait_for,
    watch_shm,
)

from aope_sim_node.sim.traces import read_trace
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.bag_reader import read_bag
from aope_sim_node.episode.tracing import trace_file_name
from aope_sim_node.sim.orders import load_orders
from aope_agents.deploy.launch import EXIT_NODE_KILLED
from aope_agents.policies.defaults import default_policy
from aope_agents.rollout.headless import EpisodeRunner
from aope_sim_node.sim.contract import episode_json

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_launch_sh_first_valid_reproduces_the_original(tmp_path: Path) -> None:
    summary, traces = tmp_path / "summary.json", tmp_path / "traces"
    with ros_environment(tmp_path) as env:
        code, output, segments = run_launch(
            [str(ROOT / "scripts" / "launch.sh"), "--orders", "LM", "--seed", "1", "--policy", "first-valid",
             "--summary", str(summary), "--trace", str(traces), "--run-dir", str(tmp_path / "run")], env)
    assert code == 0, output
    result_lines = [line for line in output.splitlines() if line.startswith("episode ")]
    assert len(result_lines) == 1 and "makespan 5118.9 s" in result_lines[0], output
    assert_same_trace(read_trace(traces / trace_file_name("LM", 1, "first-valid")),
                      read_trace(VECTORS / "LM_seed1_first-valid.jsonl.gz"))
    data = json.loads(summary.read_text())
    headless = EpisodeRunner(load_orders("LM")).run("first-valid", [1])
    assert data["episodes"] == [episode_json(end) for end in headless]
    assert data["policy"] == "first-valid" and data["orders_id"]["name"] == "LM"
    assert data["ros"]["round_trip"]["decisions"] == 613 and data["ros"]["startup_s"] > 0
    assert {p.name for p in (tmp_path / "run").iterdir()} >= {"sim.log", "fr.log", "pc.log", "pr1.log", "pr2.log"}
    assert segments, "no Fast DDS segment seen: the shared-memory check would prove nothing"
    assert not leftover(segments), f"Fast DDS files left after a clean stop: {sorted(leftover(segments))}"


@pytest.mark.parametrize(("orders", "policy", "episodes"), [("LM", "random:3", 2), ("HM", "F3-P7-R4-S2", 1)])
def test_ros_traces_equal_headless(tmp_path: Path, orders: str, policy: str, episodes: int) -> None:
    traces = tmp_path / "traces"
    with ros_environment(tmp_path) as env:
        code, output, _ = run_launch(
            module_command("aope_agents.deploy.launch", "--orders", orders, "--seed", "7", "--episodes", str(episodes),
                           "--policy", policy, "--trace", str(traces), "--run-dir", str(tmp_path / "run")), env)
    assert code == 0, output
    for seed in range(7, 7 + episodes):
        assert_same_trace(read_trace(traces / trace_file_name(orders, seed, policy)),
                          headless_trace(tmp_path, orders, seed, policy))


def _start_paced_launch(tmp_path: Path, env: dict[str, str], *options: str) -> subprocess.Popen[bytes]:
    """A launcher whose episode takes about 50 s of wall time (real-time factor 100), so it is stopped midway."""
    return subprocess.Popen(
        module_command("aope_agents.deploy.launch", "--policy", "first-valid", "--real-time-factor", "100",
                       "--run-dir", str(tmp_path / "run"), "--grace-s", "5", *options),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)


def _wait_for_first_request(launcher: subprocess.Popen[bytes], run_dir: Path, segments: set[str]) -> list[int]:
    deadline = time.monotonic() + 60
    sim_log = run_dir / "sim.log"
    while time.monotonic() < deadline and launcher.poll() is None:
        nodes = launched_nodes(launcher.pid)
        watch_shm(nodes, segments)
        if sim_log.exists() and "first request" in sim_log.read_text():
            return nodes
        time.sleep(0.05)
    raise TimeoutError(f"no first request: {sim_log.read_text() if sim_log.exists() else 'no sim log'}")


def _gone(pids: list[int]) -> bool:
    return not any(Path(f"/proc/{pid}").exists() for pid in pids)


def _comm(pid: int) -> str:
    return Path(f"/proc/{pid}/comm").read_text().strip()


def _interrupt_paced_launch(tmp_path: Path, *options: str, after_s: float = 0.0,
                            look: Callable[[list[int]], None] | None = None) -> tuple[int, str, list[int], set[str]]:
    """SIGINT to a paced launcher `after_s` after its first request (once `look` has seen its nodes): its exit code
    and output, the node pids, the Fast DDS shared-memory files its nodes had open."""
    segments: set[str] = set()
    with ros_environment(tmp_path) as env:
        launcher = _start_paced_launch(tmp_path, env, *options)
        try:
            nodes = _wait_for_first_request(launcher, tmp_path / "run", segments)
            if look is not None:
                look(nodes)
            time.sleep(after_s)
            launcher.send_signal(signal.SIGINT)
            output = launcher.communicate(timeout=60)[0].decode()
        finally:
            if launcher.poll() is None:
                launcher.kill()
    return launcher.returncode, output, nodes, segments


def test_ctrl_c_stops_every_node_cleanly(tmp_path: Path) -> None:
    code, output, nodes, segments = _interrupt_paced_launch(tmp_path)
    assert len(nodes) == 5
    assert code == 130, output
    assert "SIGINT received: stopping the nodes" in output and "had to force" not in output
    assert _gone(nodes) and segments and not leftover(segments)


def test_sigterm_while_the_first_node_starts_stops_it_too(tmp_path: Path) -> None:
    """SIGTERM while the launcher waits for the fork server to start its first node (the server imports the
    node's module first): that node, started after the launcher stopped asking, is stopped too — it was left
    running, and the launcher waited for it forever."""
    run_dir = tmp_path / "run"
    seen: set[int] = set()
    with ros_environment(tmp_path) as env:
        launcher = subprocess.Popen(
            module_command("aope_agents.deploy.launch", "--policy", "first-valid", "--run-dir", str(run_dir)),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            wait_for(lambda: (run_dir / "fr.log").exists(), 60, "the request for the first node", poll_s=0.002)
            launcher.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 30
            while launcher.poll() is None and time.monotonic() < deadline:
                seen.update(launched_nodes(launcher.pid))
                time.sleep(0.01)
            output = launcher.communicate(timeout=1)[0].decode() if launcher.poll() is not None else ""
        finally:
            if launcher.poll() is None:
                for pid in seen:  # what the launcher would not stop
                    os.kill(pid, signal.SIGTERM)
                launcher.kill()
    assert launcher.returncode == 143, output
    assert "SIGTERM received: stopping the nodes" in output
    assert _gone(list(seen))


def _mapped_libraries(pid: int) -> set[str]:
    return {Path(line.split()[-1]).name for line in Path(f"/proc/{pid}/maps").read_text().splitlines()
            if line.endswith(".so") or ".so." in line}


def test_no_node_of_a_learned_launch_loads_torch(tmp_path: Path) -> None:
    """torch's import was most of a `--policy cdsc` launch's start-up, once in each agent: no node loads it now
    (its libraries would be mapped)."""
    libraries: dict[str, set[str]] = {}
    code, output, _, _ = _interrupt_paced_launch(
        tmp_path, "--policy", "cdsc", "--seed", "10001",
        look=lambda nodes: libraries.update({_comm(pid): _mapped_libraries(pid) for pid in nodes}))
    assert code == 130, output
    assert sorted(libraries) == ["aope-fr", "aope-pc", "aope-pr1", "aope-pr2", "aope-sim"]
    for node, names in libraries.items():
        assert any(name.startswith("_core.") for name in names), (node, sorted(names))  # the actors' forward pass
        assert not any(name.startswith(("libtorch", "libc10")) for name in names), (node, sorted(names))


@pytest.mark.parametrize("recorder", ["composed", "standalone"])
def test_ctrl_c_while_recording_leaves_a_finished_bag(tmp_path: Path, recorder: str) -> None:
    out = tmp_path / "bag"
    # 1 s: ~100 s of sim time, decisions of every agent
    code, output, nodes, segments = _interrupt_paced_launch(tmp_path, "--record", str(out), "--recorder", recorder,
                                                            after_s=1.0)
    assert len(nodes) == (5 if recorder == "composed" else 6)
    assert code == 130, output
    assert "had to force" not in output and _gone(nodes) and not leftover(segments)
    [file] = read_bag(out)
    assert file.damage is None
    bag = read_episodes(out)
    [episode] = bag.episodes
    assert not episode.complete and sum(episode.decisions.values()) > 0
    assert bag.recorder_reports() == [{"lost_messages": "0", "episodes_checked": "0", "episodes_unfinished": "1"}]


def test_a_failing_node_stops_the_deployment(tmp_path: Path) -> None:
    segments: set[str] = set()
    with ros_environment(tmp_path) as env:
        launcher = _start_paced_launch(tmp_path, env)
        try:
            nodes = _wait_for_first_request(launcher, tmp_path / "run", segments)
            pr2 = next(pid for pid in nodes if Path(f"/proc/{pid}/comm").read_text().strip() == "aope-pr2")
            os.kill(pr2, signal.SIGTERM)  # the agent ends cleanly, but before the episode does
            output = launcher.communicate(timeout=60)[0].decode()
        finally:
            if launcher.poll() is None:
                launcher.kill()
    assert launcher.returncode == 1, output
    assert "node pr2 exited with code 0 before the end" in output
    assert _gone(nodes) and not leftover(segments)


@pytest.mark.parametrize(("victim", "code", "line"), [
    ("aope-sim", EXIT_NODE_KILLED, "launch: aope-sim killed by SIGKILL (log {run}/sim.log)"),
    ("aope-pr1", EXIT_NODE_KILLED, "launch: aope-pr1 killed by SIGKILL (log {run}/pr1.log)"),
    # its nodes end too (SIGTERM), but no one saw how: no signal is named for them
    ("fork server", 1, "launch: the fork server ended, and with it aope-{first} (see {run}/forkserver.log)"),
])
def test_a_node_killed_by_a_signal_makes_launch_exit_8(tmp_path: Path, victim: str, code: int, line: str) -> None:
    segments: set[str] = set()
    killed: set[str] = set()
    ports: set[str] = set()
    with ros_environment(tmp_path) as env:
        launcher = _start_paced_launch(tmp_path, env)
        try:
            nodes = _wait_for_first_request(launcher, tmp_path / "run", segments)
            pid = children(launcher.pid)[0] if victim == "fork server" else next(
                pid for pid in nodes if _comm(pid) == victim)
            killed = own_segments(pid)
            ports = {port for node in nodes for port in mapped_ports(node)}
            os.kill(pid, signal.SIGKILL)
            output = launcher.communicate(timeout=60)[0].decode()
            # a SIGKILLed node cannot remove its shared-memory files: the supervisor removed those it owned, and
            # the ports it had mapped once no one mapped them (aope_agents.deploy.shm)
            left_by_launch = leftover(killed | ports)
            if victim == "fork server":
                # its nodes end on its death signal, unwatched, and do not all remove their shared-memory files
                wait_for(lambda: _gone(nodes), 10, "the nodes' end")
                killed = set(segments)
        finally:
            if launcher.poll() is None:
                launcher.kill()
            remove_shm_left_by(killed, ports)  # what the supervisor could not see
    assert launcher.returncode == code, output
    said = [text for text in output.splitlines() if "killed by" in text or "fork server ended" in text]
    assert said == [line.format(run=tmp_path / "run", first="fr")], output
    assert _gone(nodes) and not leftover(segments)
    if victim != "fork server":
        assert killed and not left_by_launch, sorted(left_by_launch)


def test_a_slow_start_says_what_it_waits_for(tmp_path: Path) -> None:
    """An agent held back (stopped before it could announce) keeps the simulator from its first request: launch
    says so, once, naming it; continued, the run ends normally."""
    errors = tmp_path / "launch.err"
    with ros_environment(tmp_path) as env, errors.open("wb") as stderr:
        launcher = subprocess.Popen(
            module_command("aope_agents.deploy.launch", "--policy", "first-valid", "--run-dir", str(tmp_path / "run")),
            env=env, stdout=subprocess.PIPE, stderr=stderr, cwd=ROOT)
        try:
            held = []
            wait_for(lambda: held.extend(pid for pid in launched_nodes(launcher.pid) if _comm(pid) == "aope-pr2")
                     or held, 60, "the pr2 node", poll_s=0.005)
            os.kill(held[0], signal.SIGSTOP)
            try:
                wait_for(lambda: "waits for" in errors.read_text(), 30, "launch's line")
            finally:
                os.kill(held[0], signal.SIGCONT)
            output = launcher.communicate(timeout=60)[0].decode()
        finally:
            if launcher.poll() is None:
                launcher.kill()
    said = errors.read_text()
    assert launcher.returncode == 0, said
    [line] = [text for text in said.splitlines() if "waits for" in text]
    assert re.fullmatch(r"launch: no request \d+\.\d s after the launch: the simulator waits for the policy "
                        r"announcements of (\w+, )*pr2 \(loading their policies, or discovery; logs .*\)", line)
    assert len([text for text in output.splitlines() if text.startswith("episode 1/1 ")]) == 1, output



def test_launch_without_a_policy_runs_the_bundled_cdsc_else_the_best_rules(tmp_path: Path) -> None:
    """The main command: the bundled CDSC on LM (its headless episode); an order set with none bundled, its best
    rules and one line saying so."""
    generated = load_orders("generated:high-mix:3")
    for orders, expected in (("LM", "cdsc"), ("generated:high-mix:3", default_policy(generated))):
        summary = tmp_path / f"summary_{expected}.json"
        with ros_environment(tmp_path) as env:
            code, output, _ = run_launch([str(ROOT / "scripts" / "launch.sh"), "--orders", orders, "--seed", "10001",
                                          "--summary", str(summary), "--run-dir", str(tmp_path / expected)], env)
        assert code == 0, output
        data = json.loads(summary.read_text())
        headless = EpisodeRunner(load_orders(orders)).run(expected, [10001])
        assert data["episodes"] == [episode_json(end) for end in headless]
        notes = [line for line in output.splitlines() if "is bundled" in line]
        if expected == "cdsc":
            assert {agent["spec"] for agent in data["policies"].values()} == {"cdsc"} and not notes, output
        else:
            assert notes == [f"launch: no cdsc policy is bundled for {generated.name}; running the best rules "
                             f"{expected}"], output
