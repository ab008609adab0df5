"""The simulator node under bad answers, lost answers, a killed agent and a missing agent (real processes, an
isolated domain). In every case the decisions that count are exactly the headless ones."""

from __future__ import annotations

import array
import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from ros_support import (
    VECTORS,
    assert_same_trace,
    leftover,
    mapped_ports,
    own_segments,
    remove_unused_ports,
    ros_context,
    ros_environment,
    wait_for,
)
from std_msgs.msg import MultiArrayDimension, MultiArrayLayout

from aope_sim_node.sim.traces import read_trace
from aope_interfaces_py.agents import AGENT_NAMES, OBS_DIMS, RULE_FEATURE_DIMS, AgentId
from aope_interfaces_py.codec import (
    ActionMsg,
    DecisionRequestMsg,
    PolicyInfoMsg,
    decode,
    encode,
    layout_of,
    message_types,
)
from aope_interfaces_py.qos import DECISION_QOS, LATCHED_QOS
from aope_interfaces_py.topics import Topics, agent_node_name
from aope_agents.deploy.launch import Deployment, LaunchConfig
from aope_sim_node.episode.tracing import trace_file_name
from aope_sim_node.ros.node import EXIT_AGENT_LOST, EXIT_AGENTS_MISSING
from aope_sim_node.sim.orders import load_orders

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TOPICS = Topics("")
_RUN_ID = 5
REFERENCE = VECTORS / "LM_seed1_first-valid.jsonl.gz"


def _deployment(tmp_path: Path, env: dict[str, str]) -> Deployment:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    return Deployment(LaunchConfig(grace_s=5.0), run_dir, run_id=_RUN_ID, policy="first-valid",
                      policy_label="first-valid", env=env)


def _start_agents(deployment: Deployment, agents: list[AgentId]) -> None:
    for agent in agents:
        deployment.start(AGENT_NAMES[agent].lower(), "aope_agents.ros.node",
                         {"role": AGENT_NAMES[agent], "orders": "LM", "policy": "first-valid"})


def _start_sim(deployment: Deployment, tmp_path: Path, **parameters: Any) -> None:
    deployment.start("sim", "aope_sim_node.ros.node", {
        "orders": "LM", "seed": 1, "episodes": 1, "trace_dir": str(tmp_path),
        "results_path": str(deployment.results_path), "policy_label": "first-valid", **parameters})


def _result(deployment: Deployment) -> dict[str, Any]:
    [line] = deployment.results_path.read_text().splitlines()
    return json.loads(line)


class _HandMadePc:
    """The PC agent played by the test: first-valid, plus the bad answers of the first decision whose mask
    excludes an action; that decision's first request goes unanswered, so the simulator has to send it again."""

    def __init__(self, context: Context) -> None:
        float_array = message_types()[0]  # first: the codec keeps rosidl's code generator (lark, which warns) out
        self.node = Node(agent_node_name(AgentId.PC), namespace=TOPICS.node_namespace, context=context,
                         enable_rosout=False)
        self.actions = self.node.create_publisher(float_array, TOPICS.action(AgentId.PC), DECISION_QOS)
        info = self.node.create_publisher(float_array, TOPICS.policy_info(AgentId.PC), LATCHED_QOS)
        orders = load_orders("LM")
        info.publish(encode(PolicyInfoMsg(
            run=_RUN_ID, agent=AgentId.PC, change=0, k_from=0, obs_dim=OBS_DIMS[AgentId.PC], n_actions=orders.n_type,
            rule_feature_dim=RULE_FEATURE_DIMS[AgentId.PC], needs_actor_input=False, needs_rule_features=False,
            n_ship=orders.n_ship, n_type=orders.n_type, n_items=orders.n_items, policy="first-valid",
            orders=orders.name, orders_sha256=orders.sha256)))
        self.node.create_subscription(float_array, TOPICS.request(AgentId.PC), self._on_request, DECISION_QOS)
        self.n_type = orders.n_type
        self.target_k: int | None = None
        self.attempts_seen: list[int] = []

    def _answer(self, request: DecisionRequestMsg, **changes: Any) -> Any:
        fields = {"run": request.run, "episode": request.episode, "seed": request.seed, "k": request.k,
                  "agent": AgentId.PC, "action": int(np.flatnonzero(request.mask)[0]), "log_prob": 0.0,
                  "policy": "first-valid"} | changes
        return encode(ActionMsg(**fields))

    def _on_request(self, message: Any) -> None:
        request = decode(message, DecisionRequestMsg)
        if self.target_k is None and not request.mask.all():
            self.target_k = request.k
            self._send_bad_answers(request)
            return  # no answer: the request must come again
        if request.k == self.target_k:
            self.attempts_seen.append(request.attempt)
        good = self._answer(request)
        self.actions.publish(good)
        if request.k == self.target_k:
            self.actions.publish(good)  # a duplicate: it arrives after the decision was applied

    def _send_bad_answers(self, request: DecisionRequestMsg) -> None:
        garbage = message_types()[0]()
        garbage.layout = MultiArrayLayout(dim=[MultiArrayDimension(label="wire_version", size=1, stride=0)])
        garbage.data = array.array("d", [1.0])
        with_nan = self._answer(request)
        strides = {label: stride for label, _, stride in layout_of(decode(with_nan, ActionMsg))}
        with_nan.data[strides["log_prob"]] = np.nan
        for bad in (
            garbage,
            with_nan,
            self._answer(request, k=request.k + 3),
            self._answer(request, run=request.run + 1),  # another deployment's, twice: ignored, said once
            self._answer(request, run=request.run + 1),
            self._answer(request, action=self.n_type),
            self._answer(request, action=int(np.flatnonzero(request.mask == 0)[0])),
        ):
            self.actions.publish(bad)


def run_with_hand_made_pc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                          **sim_parameters: Any) -> tuple[Deployment, Any, _HandMadePc]:
    """One episode with _HandMadePc in this process, the other agents and the simulator (with `sim_parameters`) as
    processes: the deployment, the simulator's process handle (ended) and the PC."""
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env)
        try:
            with ros_context(env, monkeypatch) as context:
                pc = _HandMadePc(context)
                executor = EventsExecutor(context=context)
                executor.add_node(pc.node)
                _start_agents(deployment, [AgentId.FR, AgentId.PR1, AgentId.PR2])
                _start_sim(deployment, tmp_path, **sim_parameters)
                sim = deployment.process("sim").handle
                deadline = time.monotonic() + 90
                while sim.poll() is None and time.monotonic() < deadline:
                    executor.spin_once(timeout_sec=0.05)
                executor.shutdown()
                pc.node.destroy_node()
        finally:
            deployment.stop(order=["sim"])
    return deployment, sim, pc


def test_bad_answers_are_rejected_counted_and_resent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    deployment, sim, pc = run_with_hand_made_pc(tmp_path, monkeypatch, answer_timeout_s=0.3)
    sim_log = (deployment.run_dir / "sim.log").read_text()
    assert sim.returncode == 0, sim_log
    result = _result(deployment)
    assert result["rejected"] == {"malformed": 1, "unknown": 1, "stale": 0, "out_of_range": 1, "masked": 1,
                                  "nan": 1}, sim_log
    assert sim_log.count(f"another deployment (run {_RUN_ID + 1})") == 1, sim_log
    assert result["duplicates"] >= 1 and result["resent"] >= 1 and pc.attempts_seen[0] >= 1
    for problem in ("(malformed): not an AOPE message", "(nan): action message: field 'log_prob' holds nan",
                    "(unknown): answer for", "(out_of_range): answer for",
                    "is outside 0..15", "(masked): answer for", "duplicate answer ignored", "sending it again"):
        assert problem in sim_log, problem
    # none of it changed what counted
    assert result["makespan_s"] == 5118.9
    assert_same_trace(read_trace(tmp_path / trace_file_name("LM", 1, "first-valid")), read_trace(REFERENCE))


def test_agent_killed_and_restarted_mid_episode(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env)
        ports: set[str] = set()
        try:
            _start_agents(deployment, list(AgentId))
            # paced (≈ 3.4 s of wall time for the episode), so that the kill lands in the middle
            _start_sim(deployment, tmp_path, answer_timeout_s=0.3, real_time_factor=1500.0)
            sim_log = deployment.run_dir / "sim.log"
            wait_for(lambda: "first request" in sim_log.read_text(), 60, "the first request")
            time.sleep(1.0)
            victim = deployment.process("pr2")
            segments = own_segments(victim.handle.pid)
            ports = mapped_ports(victim.handle.pid)
            victim.handle.send_signal(signal.SIGKILL)
            victim.handle.wait()
            victim.name = "pr2 (killed)"
            # a SIGKILLed process cannot remove its shared-memory files: remove exactly the ones it owned
            for path in segments:
                Path(path).unlink(missing_ok=True)
            _start_agents(deployment, [AgentId.PR2])
            deployment.process("sim").handle.wait(90)
        finally:
            for process in deployment.processes:  # the survivors share the victim's ports
                ports |= mapped_ports(process.handle.pid)
            deployment.stop(order=["sim"])
            # and the port segments it had mapped, once every node of the deployment is gone
            remove_unused_ports(ports)
    log = sim_log.read_text()
    assert deployment.process("sim").handle.returncode == 0, log
    assert f"{TOPICS.request(AgentId.PR2)}: no answer for decision" in log and "sending it again" in log, log
    result = _result(deployment)
    assert result["makespan_s"] == 5118.9 and sum(result["rejected"].values()) == 0 and result["resent"] >= 1
    assert_same_trace(read_trace(tmp_path / trace_file_name("LM", 1, "first-valid")), read_trace(REFERENCE))
    assert segments and not leftover(segments)
    assert ports  # what the cleanup above removed: without it, each stayed in /dev/shm with its mutex


def test_missing_agent_fails_with_a_clear_message(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env)
        try:
            _start_agents(deployment, [AgentId.FR, AgentId.PC, AgentId.PR1])
            started = time.monotonic()
            _start_sim(deployment, tmp_path, announce_timeout_s=3.0)
            code = deployment.process("sim").handle.wait(60)
            waited = time.monotonic() - started
        finally:
            deployment.stop(order=["sim"])
    log = (deployment.run_dir / "sim.log").read_text()
    assert code == EXIT_AGENTS_MISSING, log
    assert "no policy announcement from PR2 within 3.0 s" in log and TOPICS.policy_info(AgentId.PR2) in log
    assert waited < 30
    assert not os.path.exists(tmp_path / trace_file_name("LM", 1, "first-valid"))


def test_an_agent_that_stays_away_ends_the_episode_with_a_clear_message(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        deployment = _deployment(tmp_path, env)
        try:
            _start_agents(deployment, list(AgentId))
            _start_sim(deployment, tmp_path, answer_timeout_s=0.3, agent_lost_timeout_s=2.0, real_time_factor=1500.0)
            sim_log = deployment.run_dir / "sim.log"
            wait_for(lambda: "first request" in sim_log.read_text(), 60, "the first request")
            deployment.process("pr1").handle.send_signal(signal.SIGINT)  # it stops for good, cleanly
            code = deployment.process("sim").handle.wait(60)
        finally:
            deployment.stop(order=["sim"])
    log = sim_log.read_text()
    assert code == EXIT_AGENT_LOST, log
    assert "no valid answer from PR1 for decision" in log and "within 2.0 s" in log and "giving up" in log
    assert not deployment.results_path.exists()
