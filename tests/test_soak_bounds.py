"""What a node keeps per decision or per episode stays bounded over a hundred and more episodes (issue 22; the soak
benchmark, scripts/soak.sh, measures the RSS). The Python memory allocated by our code that is still held after
the warm-up is traced (tracemalloc) while real nodes handle real messages of headless LM episodes, called
directly instead of through DDS: no timing, a few seconds."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import pytest
import rclpy
from rclpy.node import Node
from rclpy.task import Future
from ros_support import ros_environment

from aope_interfaces_py import params

from aope_agents.policies.policy import PolicyRequest
from aope_agents.policies.registry import resolve
from aope_agents.ros.node import AgentNode
from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.codec import ActionMsg, DecisionRequestMsg, decode_serialized, encode_serialized, message_types
from aope_interfaces_py.params import spin_until_done
from aope_sim_node.sim.contract import DecisionRequest
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.sim.simulator import Simulator

pytestmark = pytest.mark.ros

POLICY = "F3-P7-R4-S2"
RUN = 7
WARMUP, EPISODES = 20, 150
HELD_BYTES = 64_000
"""what our code may still hold after the warm-up's episodes, whatever the episodes after it (a list of every PC
decision's latency held 0.8 MB after 130 episodes)"""


def _held_since(start: tracemalloc.Snapshot) -> int:
    """Bytes allocated by our packages since `start` and still held."""
    ours = [tracemalloc.Filter(True, f"*/{package}/*") for package in ("aope_agents", "aope_interfaces_py",
                                                                         "aope_sim_node")]
    stats = tracemalloc.take_snapshot().filter_traces(ours).compare_to(start.filter_traces(ours), "filename")
    return sum(stat.size_diff for stat in stats)


def test_an_agent_node_holds_nothing_per_decision(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  lm: OrderSet) -> None:
    """The PC agent node answers every PC request of 150 episodes (the other agents' rules act headless)."""
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        message_types()  # first: it loads the ROS type support with its warning silenced
        rclpy.init(args=["--ros-args", "-p", "role:=PC", "-p", "orders:=LM", "-p", f"policy:={POLICY}",
                         "-p", f"run_id:={RUN}"])
        try:
            node = AgentNode("pc")
            others = resolve(POLICY, lm)
            sim = Simulator(lm)
            start = None
            answered = 0
            tracemalloc.start(1)
            for episode in range(EPISODES):
                if episode == WARMUP:
                    start = tracemalloc.take_snapshot()
                seed = 1 + episode
                step = sim.reset(seed)
                while isinstance(step, DecisionRequest):
                    features = sim.rule_features()
                    if step.agent == AgentId.PC:
                        node._on_request(encode_serialized(DecisionRequestMsg.trusted(
                            run=RUN, episode=episode, seed=seed, k=step.k, agent=step.agent, conveyor=step.conveyor,
                            frame=step.frame, attempt=0, observation=sim.observation(), mask=step.mask,
                            rule_features=features)))
                        action = decode_serialized(node._answers[(RUN, episode, seed, step.k)], ActionMsg).action
                        answered += 1
                    else:
                        action, _ = others[step.agent].act(PolicyRequest(
                            seed=seed, k=step.k, agent=step.agent, conveyor=step.conveyor, frame=step.frame,
                            mask=step.mask, rule_features=features))
                    step = sim.step(action)
            assert start is not None
            held = _held_since(start)
            tracemalloc.stop()
            assert node.refused == 0 and not node.finished.done()
            assert answered > 100 * EPISODES
            assert held < HELD_BYTES, f"the agent node holds {held} bytes more after {EPISODES - WARMUP} episodes"
            node.parameter_server.close()
            node.destroy_node()
        finally:
            tracemalloc.stop()
            rclpy.try_shutdown()


def _blocks_held_after_spin(node: Node, spin_s: float) -> int:
    """Blocks allocated by spin_until_done (its file's lines) and still held after it spun `spin_s` seconds."""
    done = Future()
    timer = node.create_timer(spin_s, lambda: done.set_result(None))
    ours = [tracemalloc.Filter(True, params.__file__)]
    gc.collect()
    start = tracemalloc.take_snapshot().filter_traces(ours)
    spin_until_done(node, done)
    node.destroy_timer(timer)
    gc.collect()
    assert done.done()
    return sum(stat.count_diff for stat in tracemalloc.take_snapshot().filter_traces(ours).compare_to(start, "lineno"))


def test_spinning_a_node_holds_nothing_per_spin_call(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """spin_until_done spins in slices of 50 ms (a stop signal is seen between two): rclpy's EventsExecutor held a
    done-callback per call of spin_until_future_complete until the future completed, 20 calls a second in every
    node. What a spin holds
    (its executor's own) does not depend on how long it spun."""
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        message_types()
        rclpy.init()
        tracemalloc.start(1)
        try:
            node = Node("soak_spin", enable_rosout=False)
            short, long = _blocks_held_after_spin(node, 0.3), _blocks_held_after_spin(node, 4.3)
            # ~40 blocks either way are the executor's own; the old spin held ~150 more here
            assert long - short < 100, f"a 4 s longer spin holds {long - short} blocks more"
            node.destroy_node()
        finally:
            tracemalloc.stop()
            rclpy.try_shutdown()
