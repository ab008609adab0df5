"""What a node keeps per decision or per episode stays bounded over a hundred and more episodes (issue 22; the soak
benchmark, scripts/soak.sh, measures the RSS). The Python memory allocated by our code that is still held after
the warm-up is traced (tracemalloc) while real nodes handle real messages of headless LM episodes, called
directly instead of through DDS: no timing, a few seconds."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.node import Node
from rclpy.task import Future
from ros_support import ros_environment

from aope_interfaces_py import params

from aope_agents.policies.policy import PolicyRequest
from aope_agents.policies.registry import resolve
from aope_agents.ros.node import AgentNode
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, OBS_DIMS, AgentId
from aope_interfaces_py.codec import ActionMsg, DecisionRequestMsg, decode_serialized, encode_serialized, message_types
from aope_interfaces_py.params import spin_until_done
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.recorder import RecorderNode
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


def _episode_messages(topics: Topics, orders: OrderSet, episode: int, decisions: int) -> list[tuple[str, bytes]]:
    """(topic, CDR bytes) of a small episode as the simulator node hands them to a composed recorder: its start,
    per decision PR1's request, the /clock, the answer and the decision applied, then the last /clock and the end."""
    agent, seed = AgentId.PR1, 1000 + episode
    uid = {"run": RUN, "episode": episode, "seed": seed}
    messages = [(topics.episode_start, encode_serialized(codec.EpisodeStartMsg(
        **uid, t_ofs=orders.t_ofs, n_ship=orders.n_ship, n_type=orders.n_type, n_items=orders.n_items,
        n_orders=orders.n_orders, orders=orders.name, orders_sha256=orders.sha256, sim_version="soak",
        backend="cpp", policies=dict.fromkeys(AGENT_NAMES, "first-valid"))))]
    for k in range(decisions):
        decision = {**uid, "k": k, "agent": agent, "conveyor": codec.NO_CONVEYOR, "frame": 10 * (k + 1)}
        messages += [
            (topics.request(agent), encode_serialized(DecisionRequestMsg(
                **decision, attempt=0, observation=np.zeros(OBS_DIMS[agent]), mask=np.ones(3, np.int8)))),
            (topics.clock, codec.encode_clock(10 * (k + 1))),
            (topics.action(agent), encode_serialized(ActionMsg(
                **{key: decision[key] for key in ("run", "episode", "seed", "k", "agent")}, action=1,
                log_prob=-1.0, policy="first-valid"))),
            (topics.applied, encode_serialized(codec.DecisionAppliedMsg(
                **decision, applied_frame=decision["frame"], action=1, log_prob=-1.0, global_state=np.zeros(4),
                policy="first-valid")))]
    t_end = 10 * (decisions + 1)
    published = {topics.request(a): decisions if a == agent else 0 for a in AgentId}
    published |= {topics.applied: decisions, topics.episode_start: 1, topics.episode_end: 1,
                  topics.clock: decisions + 1}
    messages += [(topics.clock, codec.encode_clock(t_end)), (topics.episode_end, encode_serialized(codec.EpisodeEndMsg(
        **uid, t_end=t_end, makespan_s=t_end / 10, decisions={name: decisions if name == "PR1" else 0
                                                            for name in AGENT_NAMES},
        rejected=dict.fromkeys(codec.REJECT_REASONS, 0), duplicates=0, resent=0, published=published,
        received={topics.action(a): decisions if a == agent else 0 for a in AgentId})))]
    return messages


def test_a_recording_holds_nothing_per_episode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               lm: OrderSet) -> None:
    """The composed recorder records 300 small episodes into one bag (bursts of 10): its loss check, the
    episode starts and the chunk indexes held per episode until the bag was finished (~6 kB an episode here)."""
    topics = Topics("")
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        message_types()
        rclpy.init(args=["--ros-args", "-p", f"output:={out}"])
        tracemalloc.start(1)
        try:
            recorder = RecorderNode(in_process_topics=list(topics.per_episode()))
            reported = []
            start = None
            for burst in range(0, EPISODES * 2, 10):
                if burst == WARMUP:
                    gc.collect()
                    start = tracemalloc.take_snapshot()
                for episode in range(burst, burst + 10):
                    recorder.when_recorded((RUN, episode, 1000 + episode), lambda e=episode: reported.append(e))
                    for topic, payload in _episode_messages(topics, lm, episode, 5):
                        recorder.deliver(topic, payload)
                recorder.take_waiting()
            assert start is not None
            gc.collect()
            held = _held_since(start)
            report = recorder.finish()
            recorder.destroy_node()
        finally:
            tracemalloc.stop()
            rclpy.try_shutdown()
    assert reported == list(range(EPISODES * 2))
    assert report == {"lost_messages": "0", "episodes_checked": str(EPISODES * 2), "episodes_unfinished": "0"}
    assert held < 2 * HELD_BYTES, f"the recorder holds {held} bytes more after {EPISODES * 2 - WARMUP} episodes"
