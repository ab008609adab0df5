"""A policy change that the agent node refuses says why to the caller (`aope_ctl.sh param set` exits 1 with the
reason), and `param get` always names the policy that answers (a real agent node and the real CLI)."""

from __future__ import annotations

import gzip
import json
import re
import threading
import time
from pathlib import Path

import pytest
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from ros_support import VECTORS, ctl, make_deployment, ros_context, ros_environment, wait_for

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import message_types
from aope_interfaces_py.qos import EPISODE_QOS
from aope_interfaces_py.topics import Topics, agent_node_name

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TOPICS = Topics("")
PC_NODE = f"{TOPICS.node_namespace}/{agent_node_name(AgentId.PC)}"


def _announced(env: dict[str, str]) -> dict[str, object]:
    echoed = ctl(env, "echo", TOPICS.policy_info(AgentId.PC), "-n", "1")
    assert echoed.returncode == 0, echoed.stderr
    return json.loads(echoed.stdout.splitlines()[0])


REFUSED = [
    ("bogus", "unknown policy 'bogus'"),
    ("F3", "rule 'F3' is a rule of FR, not of PC"),
    ("replay:/nonexistent/t.jsonl.gz", "/nonexistent/t.jsonl.gz"),
    (f"replay:{VECTORS / 'HM_seed1_first-valid.jsonl.gz'}", "recorded on orders 'HM', this agent runs 'LM'"),
]
"""(spec, part of the reason): one that does not parse, another agent's rule, a missing file, a file that does
not fit the node's orders."""


def test_a_refused_policy_says_why_and_the_old_one_keeps_answering(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = make_deployment(tmp_path, env, run_id=3)
        try:
            deployment.start("pc", "aope_agents.ros.node", {"role": "PC", "orders": "LM", "policy": "first-valid"})
            for spec, reason in REFUSED:
                refused = ctl(env, "param", "set", PC_NODE, "policy", spec)
                assert refused.returncode == 1, refused
                assert refused.stdout == ""
                [line] = refused.stderr.splitlines()
                assert line.startswith(f"aope_ctl: {PC_NODE} refused policy={spec}: ") and reason in line, line
                assert "'first-valid' keeps answering" in line
                got = ctl(env, "param", "get", PC_NODE, "policy")
                assert got.returncode == 0 and json.loads(got.stdout) == "first-valid", got
            announced = _announced(env)
            assert (announced["policy"], announced["change"]) == ("first-valid", 0)

            accepted = ctl(env, "param", "set", PC_NODE, "policy", "random:3")
            assert accepted.returncode == 0 and accepted.stdout == f'{PC_NODE}: policy = "random:3"\n', accepted
            # the parameter is stored once the new policy answers: both read the same at once
            assert json.loads(ctl(env, "param", "get", PC_NODE, "policy").stdout) == "random:3"
            wait_for(lambda: _announced(env)["change"] == 1, 30, "the re-announcement")
            assert _announced(env)["policy"] == "random:3"
        finally:
            forced = deployment.stop()
    assert not forced
    assert deployment.process("pc").handle.returncode == 0
    log = (deployment.run_dir / "pc.log").read_text()
    assert "parameter 'policy' refused" in log and "policy 'random:3' answers from k 0 (change 1)" in log


def _slow_trace(path: Path, copies: int) -> Path:
    """The HM first-valid trace with its decisions repeated `copies` times: seconds to read, and not for LM."""
    with gzip.open(VECTORS / "HM_seed1_first-valid.jsonl.gz", "rt", encoding="utf-8") as stream:
        header, *decisions, end = stream.read().splitlines()
    with gzip.open(path, "wt", encoding="utf-8", compresslevel=1) as out:
        out.write(header + "\n")
        for k, line in enumerate(decisions * copies):
            out.write(re.sub(r'"k": \d+', f'"k": {k}', line, count=1) + "\n")
        out.write(end + "\n")
    return path


def test_decisions_keep_flowing_while_a_policy_is_checked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    slow = _slow_trace(tmp_path / "slow.jsonl.gz", copies=30)
    with ros_environment(tmp_path) as env:
        deployment = make_deployment(tmp_path, env, run_id=6)
        applied: list[float] = []
        stop = threading.Event()
        try:
            with ros_context(env, monkeypatch) as context:
                float_array = message_types()[0]  # first: it loads the ROS type support with its warning silenced
                node = Node("test_applied", context=context, enable_rosout=False)
                node.create_subscription(float_array, TOPICS.applied, lambda _: applied.append(time.monotonic()),
                                         EPISODE_QOS, raw=True)
                executor = EventsExecutor(context=context)
                executor.add_node(node)
                spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05) for _ in
                                                           iter(stop.is_set, True)])
                spinner.start()
                try:
                    for agent in AgentId:
                        deployment.start(agent_node_name(agent), "aope_agents.ros.node",
                                         {"role": AGENT_NAMES[agent], "orders": "LM", "policy": "first-valid"})
                    # paced: two episodes of about 17 s of wall time each, at most 0.4 s between two decisions
                    deployment.start("sim", "aope_sim_node.ros.node", {
                        "orders": "LM", "episodes": 2, "run_id": 6, "real_time_factor": 300.0,
                        "results_path": str(deployment.results_path)})
                    wait_for(lambda: len(applied) > 10, 60, "the first decisions")
                    began = time.monotonic()
                    refused = ctl(env, "param", "set", PC_NODE, "policy", f"replay:{slow}", "--timeout-s", "100",
                                  timeout_s=120)
                    ended = time.monotonic()
                finally:
                    stop.set()
                    spinner.join()
                node.destroy_node()
        finally:
            deployment.stop(order=["sim"])
    assert refused.returncode == 1 and "recorded on orders 'HM'" in refused.stderr, refused
    during = [t for t in applied if began <= t <= ended]
    gaps = [b - a for a, b in zip([began, *during], [*during, ended])]
    # a check on the decisions' executor would stop them for as long as it reads (most of the call)
    assert during and max(gaps) < (ended - began) / 3, (ended - began, max(gaps), len(during))
