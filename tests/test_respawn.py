"""launch.sh --respawn and the nodes' health, over real processes (issue 20 items 2 and 3): an agent SIGKILLed
mid-run is restarted with the policy swapped in before the kill and no decision is answered twice, while
`aope_ctl.sh status` shows every node with its restarts; a killed standalone recorder is restarted and its bag,
a file more, reads as one whose loss check reports what no recorder was there for; a dead simulator ends the launch
with 8 and the agents within 1 s."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np
import pytest
from ros_support import (
    ROOT,
    ctl,
    launched_nodes,
    leftover,
    mapped_ports,
    own_segments,
    remove_unused_ports,
    ros_environment,
    wait_for,
)
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_agents.policies.registry import resolve_agent
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.health import HEALTH_PERIOD_S
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.bag_episodes import read_episodes
from aope_sim_node.recording.bag_reader import bag_files, read_mcap
from aope_sim_node.recording.recovery import RECOVERED_METADATA
from aope_sim_node.sim.orders import load_orders

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SWAPPED = "random:2"


class _Launch:
    """A launcher whose output goes to a file the test reads while it runs, and the nodes the test kills (their
    shared-memory files, which the supervisor removes, are removed at the close too, should a test fail first)."""

    def __init__(self, tmp_path: Path, env: dict[str, str], *options: str) -> None:
        self.run_dir = tmp_path / "run"
        self.output_path = tmp_path / "launch.out"
        with self.output_path.open("wb") as output:
            self.process = subprocess.Popen(
                [str(ROOT / "scripts" / "launch.sh"), "--orders", "LM", "--seed", "1", "--policy", "first-valid",
                 "--run-dir", str(self.run_dir), *options], env=env, stdout=output, stderr=subprocess.STDOUT,
                cwd=ROOT)
        self.killed: set[str] = set()
        self.ports: set[str] = set()
        self.stopped: set[int] = set()

    def output(self) -> str:
        return self.output_path.read_text(errors="replace")

    def wait_for_first_request(self) -> None:
        sim_log = self.run_dir / "sim.log"
        wait_for(lambda: self.process.poll() is not None or (sim_log.exists() and "first request" in
                                                              sim_log.read_text()), 60, "the first request")
        assert self.process.poll() is None, self.output()

    def node(self, comm: str) -> int:
        return next(pid for pid in launched_nodes(self.process.pid) if _comm(pid) == comm)

    def running(self, comm: str) -> bool:
        return any(_comm(pid) == comm for pid in launched_nodes(self.process.pid))

    def stop(self, comm: str) -> None:
        """SIGSTOP: the node hangs (it answers nothing) until it is killed (at the close, should a test fail first:
        a stopped process would outlive the launch, holding its Fast DDS ports)."""
        pid = self.node(comm)
        self.stopped.add(pid)
        os.kill(pid, signal.SIGSTOP)

    def kill(self, comm: str) -> int:
        pid = self.node(comm)
        self.killed |= own_segments(pid)
        for node in launched_nodes(self.process.pid):
            self.ports |= mapped_ports(node)
        os.kill(pid, signal.SIGKILL)
        self.stopped.discard(pid)
        return pid

    def wait(self, timeout_s: float = 90) -> int:
        return self.process.wait(timeout_s)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        for pid in self.stopped:
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for path in self.killed:
            Path(path).unlink(missing_ok=True)
        remove_unused_ports(self.ports)


@contextmanager
def _launch(tmp_path: Path, *options: str) -> Iterator[tuple[_Launch, dict[str, str]]]:
    with ros_environment(tmp_path) as env:
        launch = _Launch(tmp_path, env, *options)
        try:
            yield launch, env
        finally:
            launch.close()


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def _table(text: str) -> dict[str, dict[str, str]]:
    """aope_ctl.sh status's rows by node, each cell by its column title (the message, last, may hold spaces); lines
    before the header are Fast DDS's (it logs to stdout, e.g. a port still locked by a process that hangs)."""
    lines = text.strip().splitlines()
    header, *rows = lines[next((i for i, line in enumerate(lines) if line.startswith("NODE ")), 0):]
    titles = header.replace("P50 MS", "P50_MS").replace("P99 MS", "P99_MS").replace("AGE S", "AGE_S").split()
    table = {}
    for row in rows:
        cells = row.split(None, len(titles) - 1)
        table[cells[0]] = dict(zip(titles, cells))
    return table


def _cell(env: dict[str, str], node: str, column: str) -> str:
    """A cell of a node's row in aope_ctl.sh status."""
    status = ctl(env, "status")
    row = _table(status.stdout).get(node, {})
    assert column in row, f"no {column} for {node} in:\n{status.stdout}\n{status.stderr}"
    return row[column]


def _pc_decisions(env: dict[str, str]) -> int:
    """The decisions PC has answered, by its last health report."""
    return int(_cell(env, "/aope/pc", "DECISIONS"))


def test_a_killed_agent_is_respawned_with_its_swapped_policy_and_status_shows_it(tmp_path: Path) -> None:
    bag, summary = tmp_path / "bag", tmp_path / "summary.json"
    swapped_id = resolve_agent(SWAPPED, AgentId.PC, load_orders("LM")).policy_id
    with _launch(tmp_path, "--serve", "--episodes", "2", "--real-time-factor", "1000", "--respawn", "2",
                 "--record", str(bag), "--summary", str(summary)) as (launch, env):
        launch.wait_for_first_request()
        swap = ctl(env, "param", "set", "pc", "policy", SWAPPED)
        assert swap.returncode == 0, swap.stderr
        assert (launch.run_dir / "pc.policy").read_text() == SWAPPED
        launch.kill("aope-pc")
        wait_for(lambda: "restart 1 of 2" in launch.output(), 30, "the restart line")
        wait_for(lambda: "episode 2 seed 2:" in launch.output() or launch.process.poll() is not None, 60,
                 "the second episode's end")
        status = ctl(env, "status")
        launch.process.send_signal(signal.SIGINT)
        code = launch.wait()
        output = launch.output()
    assert code == 0, output
    assert [line for line in output.splitlines() if "restart" in line] == [
        f"launch: aope-pc killed by SIGKILL (log {launch.run_dir}/pc.log): restarting it in 0.5 s (restart 1 of 2)"]
    assert status.returncode == 0, status.stderr
    table = _table(status.stdout)
    assert list(table) == ["/aope/sim", "/aope/fr", "/aope/pc", "/aope/pr1", "/aope/pr2"], status.stdout
    assert {node: row["RESTARTS"] for node, row in table.items()} == {
        "/aope/sim": "0", "/aope/fr": "0", "/aope/pc": "1", "/aope/pr1": "0", "/aope/pr2": "0"}, status.stdout
    assert table["/aope/pc"]["POLICY"] == swapped_id and table["/aope/pc"]["FALLBACK"] == "0", status.stdout
    assert {row["LEVEL"] for row in table.values()} <= {"OK", "WARN"}, status.stdout
    assert int(table["/aope/sim"]["DECISIONS"]) > 0 and table["/aope/pc"]["P99_MS"] != "-", status.stdout
    restarts = json.loads(summary.read_text())["restarts"]
    assert [(r["node"], r["restart"]) for r in restarts] == [("pc", 1)]
    # the respawned agent answered with the policy swapped in before the kill: it announced it (as change 0)
    assert f"PC announced policy {swapped_id!r} (change 0" in (launch.run_dir / "sim.log").read_text()
    recorded = read_episodes(bag)
    assert [episode.seed for episode in recorded.episodes] == [1, 2]
    assert all(episode.complete for episode in recorded.episodes), [e.problems for e in recorded.episodes]
    assert recorded.lost_messages() == 0  # every decision applied once, none answered twice
    last = recorded.episodes[-1].applied
    assert last is not None and last.policy[last.agent == AgentId.PC][-1] == swapped_id
    assert sum(end.resent for end in (e.end for e in recorded.episodes) if end is not None) >= 1
    assert recorded.topic_counts[Topics("").diagnostics] > 0  # the recorder records the nodes' health


def test_under_fallback_a_killed_agent_is_respawned_and_answers_with_its_swapped_policy(tmp_path: Path) -> None:
    """The issue's Done-when: PC hung (SIGSTOP) and SIGKILLed mid-episode under --respawn 3 --fallback best, a live
    swap before."""
    bag, summary = tmp_path / "bag", tmp_path / "summary.json"
    swapped_id = resolve_agent(SWAPPED, AgentId.PC, load_orders("LM")).policy_id
    # paced: the LM episode takes ~15 s of wall time, for the swap, its first answers, the kill and the status to
    # land in it
    with _launch(tmp_path, "--episodes", "1", "--real-time-factor", "200", "--respawn", "3", "--fallback", "best",
                 "--record", str(bag), "--summary", str(summary)) as (launch, env):
        launch.wait_for_first_request()
        swap = ctl(env, "param", "set", "pc", "policy", SWAPPED)
        assert swap.returncode == 0, swap.stderr
        # kill only once PC has answered under the swap: a report taken a health period after it, then a later
        # one with more decisions (killed at once, PC could lose the swap's first answer to the kill)
        time.sleep(HEALTH_PERIOD_S + 0.2)
        swapped_at = _pc_decisions(env)
        wait_for(lambda: _pc_decisions(env) > swapped_at, 30, "a PC answer under the swapped policy")
        # hung, then killed: a kill alone can fall between two of PC's decisions (up to ~430 s of sim time apart,
        # longer than the respawn takes here), and then no decision needs the fallback
        launch.stop("aope-pc")
        wait_for(lambda: int(_cell(env, "/aope/sim", "FALLBACK")) >= 1, 30, "a fallback answer for the hung PC")
        launch.kill("aope-pc")
        wait_for(lambda: "restart 1 of 3" in launch.output(), 30, "the restart line")
        wait_for(lambda: launch.running("aope-pc"), 30, "the respawned PC")
        status = ctl(env, "status")  # while the episode runs on
        code = launch.wait()
        output = launch.output()
    assert code == 0, output
    assert "episode 1/1 seed 1:" in output, output
    assert launch.killed and not leftover(launch.killed), sorted(leftover(launch.killed))  # the supervisor's work
    table = _table(status.stdout)
    assert table["/aope/pc"]["RESTARTS"] == "1" and int(table["/aope/pc"]["FALLBACK"]) >= 1, status.stdout
    assert table["/aope/pc"]["POLICY"] == swapped_id, status.stdout
    data = json.loads(summary.read_text())
    assert [(r["node"], r["restart"]) for r in data["restarts"]] == [("pc", 1)] and data["left_to_fallback"] == []
    [record] = read_episodes(bag).episodes
    assert record.complete, record.problems  # every decision once, none answered twice
    applied = record.applied
    # (an answer that came twice, to the re-sent request, is refused as a duplicate: applied once all the same)
    assert applied is not None and len(np.unique(applied.k)) == len(applied.k) == sum(record.decisions.values())
    pc_runs = record.policy_ranges()["PC"]
    flagged = [run for run in pc_runs if run["fallback"] != codec.FALLBACK_NONE]
    assert flagged and {run["policy"] for run in flagged} == {"P7"}, pc_runs  # LM's best rule for PC
    assert sum(run["decisions"] for run in flagged) == sum(data["ros"]["fallbacks"].values())
    after = pc_runs[pc_runs.index(flagged[-1]) + 1:]
    # the swapped policy before the kill, and the respawned PC's answers after the fallbacks: the same id
    assert swapped_id in [run["policy"] for run in pc_runs[:pc_runs.index(flagged[0])]], pc_runs
    assert after and {(run["policy"], run["fallback"]) for run in after} == {(swapped_id, "none")}, pc_runs


@pytest.mark.parametrize(("respawn", "kills"), [(0, 1), (1, 2)])
def test_under_fallback_an_agent_with_no_restart_left_leaves_the_warehouse_running(
        tmp_path: Path, respawn: int, kills: int) -> None:
    summary = tmp_path / "summary.json"
    with _launch(tmp_path, "--episodes", "1", "--real-time-factor", "500", "--respawn", str(respawn),
                 "--fallback", "best", "--summary", str(summary)) as (launch, _):
        launch.wait_for_first_request()
        for kill in range(kills):
            if kill:
                wait_for(lambda: f"restart {kill} of {respawn}" in launch.output(), 30, "the restart line")
                wait_for(lambda: launch.running("aope-pc"), 30, "the respawned PC")
            launch.kill("aope-pc")
        code = launch.wait()
        output = launch.output()
    assert code == 0, output
    assert "episode 1/1 seed 1:" in output, output
    last = "pc.log" if kills == 1 else f"pc.{kills - 1}.log"
    assert f"launch: aope-pc killed by SIGKILL (log {launch.run_dir}/{last}): the simulator's fallback answers its " \
           "decisions from now on" in output, output
    assert not leftover(launch.killed), sorted(leftover(launch.killed))
    data = json.loads(summary.read_text())
    [left] = data["left_to_fallback"]
    assert (left["node"], left["restarts"]) == ("pc", respawn) and "SIGKILL" in left["reason"]
    # its decisions after its end: lost at once (launch told the simulator), not after --agent-lost-timeout-s (60 s)
    fallbacks = data["ros"]["fallbacks"]
    assert fallbacks.get("PC.lost", 0) >= 1, fallbacks
    if respawn == 0:
        assert fallbacks.get("PC.deadline", 0) <= 1, fallbacks  # at most the one pending at the kill


def test_a_killed_standalone_recorder_is_respawned_and_the_bag_reads_as_one(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    with _launch(tmp_path, "--episodes", "3", "--real-time-factor", "1000", "--respawn", "1", "--record", str(bag),
                 "--recorder", "standalone") as (launch, env):
        launch.wait_for_first_request()
        time.sleep(0.5)
        launch.kill("aope-recorder")
        wait_for(lambda: "episode 1/3 seed 1:" in launch.output() or launch.process.poll() is not None, 60,
                 "the first episode's end")
        status = ctl(env, "status")  # while the second episode runs
        code = launch.wait()
        output = launch.output()
    assert f"launch: aope-recorder killed by SIGKILL (log {launch.run_dir}/recorder.log): restarting it in 0.5 s " \
           "(restart 1 of 1)" in output, output
    # what was published while no recorder ran is lost, and said so: the recording is incomplete
    assert code == 1 and "the recorder exited with code 1" in output, output
    row = _table(status.stdout)["/aope/recorder"]
    assert (row["LEVEL"], row["RESTARTS"]) == ("WARN", "1") and "messages lost in the episodes ended so far" in \
        row["MESSAGE"], status.stdout  # said at once, not only at the end
    assert [path.name for path in bag_files(bag)] == ["bag_0.mcap", "bag_1.mcap"]
    recovered = read_mcap(bag / "bag_0.mcap")  # an indexed read: the cut file was recovered
    assert RECOVERED_METADATA in recovered.metadata
    recorded = read_episodes(bag)  # one bag, no salvaging
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:  # an independent reader
        assert Counter(connection.topic for connection, _, _ in reader.messages()) == {
            topic: n for topic, n in recorded.topic_counts.items() if n}
    assert [episode.seed for episode in recorded.episodes] == [1, 2, 3]
    assert not recorded.episodes[0].complete and recorded.episodes[-1].complete
    [report] = recorded.recorder_reports()
    lost = recorded.lost_messages()
    assert lost > 0 and report["lost_messages"] == str(lost), report
    assert report["episodes_checked"] == "3"


def test_a_dead_simulator_ends_the_launch_with_8_and_the_agents_within_1_s(tmp_path: Path) -> None:
    with _launch(tmp_path, "--episodes", "1", "--real-time-factor", "500", "--respawn", "2") as (launch, _):
        launch.wait_for_first_request()
        agents = [launch.node(f"aope-{name}") for name in ("fr", "pc", "pr1", "pr2")]
        launch.kill("aope-sim")
        killed_s = time.monotonic()
        wait_for(lambda: not any(Path(f"/proc/{pid}").exists() for pid in agents), 30, "the agents' end")
        agents_gone_s = time.monotonic() - killed_s
        code = launch.wait()
        output = launch.output()
    assert code == 8 and "launch: aope-sim killed by SIGKILL" in output and "restarting" not in output, output
    assert agents_gone_s < 1.0, agents_gone_s
