"""A serving simulator node runs the episodes asked for on run_episodes; aope_ctl.sh lists, echoes and sets a
parameter, and an agent's policy changed at run time — to a rule, then to a learned checkpoint — answers the next
episode (real processes, own domain); a recorder announced before a later episode is waited for, at most its
timeout."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import pytest
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from learned_support import make_checkpoint
from ros_support import ctl, make_deployment, ros_context, ros_environment

from aope_agents.learned.checkpoint import read_checkpoint
from aope_agents.learned.onnx_file import export_onnx
from aope_agents.rollout.episode import run_episode
from aope_agents.policies.registry import resolve
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import (
    EpisodeEndMsg,
    PolicyInfoMsg,
    RunEpisodesMsg,
    decode_serialized,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.domain import announce_recorder
from aope_interfaces_py.qos import COMMAND_QOS, EPISODE_QOS, LATCHED_QOS
from aope_interfaces_py.topics import FLOAT64_MULTI_ARRAY_TYPE, Topics, agent_node_name
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.orders import load_orders

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TOPICS = Topics("")


class _Client:
    """What a trainer collecting over ROS does: ask for seeds, wait for their episode ends."""

    def __init__(self, context: Context) -> None:
        float_array = message_types()[0]  # first: the codec keeps rosidl's code generator (lark, which warns) out
        self.node = Node("test_client", context=context, enable_rosout=False)
        self.requests = self.node.create_publisher(float_array, TOPICS.run_episodes, COMMAND_QOS)
        self.ends: list[EpisodeEndMsg] = []
        self.pc_info: list[PolicyInfoMsg] = []
        self.node.create_subscription(float_array, TOPICS.episode_end,
                                      lambda m: self.ends.append(decode_serialized(m, EpisodeEndMsg)), EPISODE_QOS,
                                      raw=True)
        self.node.create_subscription(float_array, TOPICS.policy_info(AgentId.PC),
                                      lambda m: self.pc_info.append(decode_serialized(m, PolicyInfoMsg)),
                                      LATCHED_QOS, raw=True)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)

    def spin_until(self, done: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        if not done():
            raise TimeoutError(f"{what} not within {timeout_s} s")

    def run(self, request_id: int, seeds: tuple[int, ...]) -> list[EpisodeEndMsg]:
        before = len(self.ends)
        # the client is no recorder: a matched subscription is the readiness it needs
        self.spin_until(lambda: self.requests.get_subscription_count() > 0, 30, "the simulator's subscription")
        request = encode_serialized(RunEpisodesMsg(request_id=request_id, seeds=seeds))
        for _ in range(2):  # as a sender repeats it (RunEpisodesMsg.REPEAT_S): the simulator runs it once
            self.requests.publish(request)
        self.spin_until(lambda: len(self.ends) >= before + len(seeds), 60, f"episodes {seeds}")
        return self.ends[before:]


def _ctl(env: dict[str, str], *args: str) -> str:
    done = ctl(env, *args)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _headless_makespan(policy: str, seed: int) -> float:
    lm = load_orders("LM")
    return run_episode(Simulator(lm), resolve(policy, lm), seed).makespan_s


def test_serving_node_runs_requested_seeds_and_follows_a_live_policy_change(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    with ros_environment(tmp_path) as env:
        deployment = make_deployment(tmp_path, env, run_id=9)
        try:
            with ros_context(env, monkeypatch) as context:
                for agent in AgentId:
                    deployment.start(AGENT_NAMES[agent].lower(), "aope_agents.ros.node",
                                     {"role": AGENT_NAMES[agent], "orders": "LM", "policy": "first-valid"})
                deployment.start("sim", "aope_sim_node.ros.node", {
                    "orders": "LM", "episodes": 0, "serve": True, "run_id": 9, "recorder_timeout_s": 1.0,
                    "results_path": str(deployment.results_path)})
                client = _Client(context)
                first = client.run(1, (1, 2))
                assert [(end.seed, end.episode) for end in first] == [(1, 0), (2, 1)]
                assert first[0].makespan_s == 5118.9 == _headless_makespan("first-valid", 1)

                # a listing is a snapshot of discovery, which trickles in under load: ask again, at most 3 times
                applied = f"{TOPICS.applied}  [{FLOAT64_MULTI_ARRAY_TYPE}]"
                listings = []
                while len(listings) < 3 and (not listings or applied not in listings[-1]):
                    listings.append(_ctl(env, "topics"))
                assert applied in listings[-1], listings
                pc_node = f"{TOPICS.node_namespace}/{agent_node_name(AgentId.PC)}"
                assert json.loads(_ctl(env, "param", "get", pc_node, "policy")) == "first-valid"
                assert f'{pc_node}: policy = "random:3"' in _ctl(env, "param", "set", pc_node, "policy", "random:3")
                client.spin_until(lambda: client.pc_info and client.pc_info[-1].change == 1, 30, "the re-announcement")
                assert client.pc_info[-1].policy == "random:3"
                echoed = json.loads(_ctl(env, "echo", TOPICS.policy_info(AgentId.PC), "-n", "1").splitlines()[0])
                assert echoed["msg"] == "policy_info" and echoed["policy"] == "random:3"

                [again] = client.run(2, (1,))
                assert again.episode == 2
                mixed = "fr=first-valid,pc=random:3,pr1=first-valid,pr2=first-valid"
                assert again.makespan_s == _headless_makespan(mixed, 1) != 5118.9

                # a learned checkpoint set live, as a trainer collecting over ROS does every iteration
                make_checkpoint(tmp_path / "ckpt", load_orders("LM"), seed=2, output_gain=1.0)
                _ctl(env, "param", "set", pc_node, "policy", f"ckpt:{tmp_path / 'ckpt'}")
                client.spin_until(lambda: client.pc_info[-1].change == 2, 60, "the checkpoint's announcement")
                assert client.pc_info[-1].policy.startswith("cdsc:LM@") and client.pc_info[-1].needs_actor_input
                [learned] = client.run(3, (1,))
                assert learned.makespan_s == _headless_makespan(mixed.replace("random:3", f"ckpt:{tmp_path / 'ckpt'}"), 1)

                # the same weights exported to ONNX, set live: the agent process loads ONNX Runtime only now
                export_onnx(read_checkpoint(tmp_path / "ckpt"), tmp_path / "onnx")
                _ctl(env, "param", "set", pc_node, "policy", f"onnx:{tmp_path / 'onnx'}:greedy")
                client.spin_until(lambda: client.pc_info[-1].change == 3, 60, "the ONNX policy's announcement")
                assert client.pc_info[-1].policy.startswith("onnx:cdsc:LM@")
                with announce_recorder(TOPICS.recorder_ready):  # a recorder that never gets ready: waited for 1 s
                    [exported] = client.run(4, (1,))
                greedy = mixed.replace("random:3", f"ckpt:{tmp_path / 'ckpt'}:greedy")  # the checkpoint, greedy
                assert exported.makespan_s == _headless_makespan(greedy, 1)
                client.node.destroy_node()
        finally:
            forced = deployment.stop(order=["sim"])
    assert not forced
    assert deployment.process("sim").handle.returncode == 0
    results = [json.loads(line) for line in deployment.results_path.read_text().splitlines()]
    assert [r["seed"] for r in results] == [1, 2, 1, 1, 1]
    assert (f"1 recorder(s) (pid {os.getpid()}) did not announce within 1.0 s: starting without them"
            in (deployment.run_dir / "sim.log").read_text())
    pc_log = (deployment.run_dir / "pc.log").read_text()
    assert "policy 'random:3' answers from k" in pc_log
