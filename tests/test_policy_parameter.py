"""A policy change that the agent node refuses says why to the caller (`aope_ctl.sh param set` exits 1 with the
reason), and `param get` always names the policy that answers (a real agent node and the real CLI)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from ros_support import VECTORS, ctl, ros_environment, wait_for

from aope_agents.deploy.launch import Deployment, LaunchConfig
from aope_interfaces_py.agents import AgentId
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
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with ros_environment(tmp_path) as env:
        deployment = Deployment(LaunchConfig(grace_s=5.0), run_dir, run_id=3, policy="first-valid",
                                policy_label="first-valid", env=env)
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
    assert deployment.process("pc").popen.returncode == 0
    log = (run_dir / "pc.log").read_text()
    assert "parameter 'policy' refused" in log and "policy 'random:3' answers from k 0 (change 1)" in log
