"""A client of one serving ROS deployment (`launch.sh --serve --episodes 0`) that it starts, drives and stops: the
training collection over ROS and the live swap study use it.

The deployment (simulator, four agent nodes, optionally the composed recorder with one bag per request) runs in an
instance namespace of its own, bound by a run id. Between requests the client

1. sets a policy spec as the `policy` parameter of the four agent nodes (each plays its role's part of a joint spec,
   and checks it completely before it answers: a refusal is an error with the node's reason), live;
2. waits until the four announce (policy_info) the policy ids expected;
3. sends seeds on run_episodes and waits for run_episodes_done, collecting the request's episode ends.

The deployment's logs stay in <directory>/<run id>/logs; it is stopped (SIGINT, as Ctrl-C) by close(). A deployment that
exits, or a wait that runs out, is an error naming the deployment's log.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from aope_agents.deploy.launch import failure_reason
from aope_agents.policies.registry import JointPolicy
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import (
    CodecError,
    EpisodeEndMsg,
    PolicyInfoMsg,
    RunEpisodesDoneMsg,
    RunEpisodesMsg,
    decode_serialized,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.params import default_discovery_to_localhost
from aope_interfaces_py.qos import COMMAND_QOS, EPISODE_QOS, LATCHED_READER_QOS
from aope_interfaces_py.topics import SIM_NODE, Topics, agent_node_name

__all__ = ["DeploymentError", "ServedRequest", "ServingDeployment"]

_SPIN_SLICE_S = 0.05
_START_TIMEOUT_S = 120.0
"""the start-up (forking the nodes, loading their policies) and the agents' first announcements, on a loaded machine"""
_SWAP_TIMEOUT_S = 60.0
_REQUEST_TIMEOUT_S = 120.0
_EPISODE_TIMEOUT_S = 10.0
"""a request may take _REQUEST_TIMEOUT_S plus this per episode (a lockstep LM episode takes ~0.3 s)"""
_STOP_TIMEOUT_S = 30.0
_RunMessage = TypeVar("_RunMessage", EpisodeEndMsg, PolicyInfoMsg, RunEpisodesDoneMsg)


class DeploymentError(RuntimeError):
    """The deployment failed, refused a policy or did not answer in time."""


@dataclass(frozen=True)
class ServedRequest:
    """What a request gave: the simulator's word that it is done, and its episodes' ends in seed order."""

    done: RunEpisodesDoneMsg
    ends: list[EpisodeEndMsg]


class ServingDeployment:
    """One serving deployment and the client node that drives it; see the module docstring."""

    def __init__(self, directory: Path, orders: str, locations: str | None = None, t_ofs: float | None = None,
                 record: bool = False) -> None:
        """The deployment works in directory/<run id in hex> (logs/, and bags/ when it records one bag per
        request)."""
        self.orders, self.locations, self.t_ofs, self.record = orders, locations, t_ofs, record
        self.run_id = secrets.randbelow(2**53)
        self.home = directory / f"{self.run_id:x}"
        self.instance = f"/aope_serve_{self.run_id:x}"
        self.topics = Topics(self.instance)
        self._launch: subprocess.Popen[bytes] | None = None
        self._node: Node | None = None
        self._executor: SingleThreadedExecutor | None = None
        self._announced: dict[AgentId, str] = {}
        self._done: dict[int, RunEpisodesDoneMsg] = {}
        self._ends: dict[int, EpisodeEndMsg] = {}
        """seed → the last episode end of this run with that seed"""

    @property
    def started(self) -> bool:
        return self._launch is not None

    @property
    def launch_pid(self) -> int | None:
        """The PID of the deployment's launch supervisor (its nodes are its fork server's children)."""
        return None if self._launch is None else self._launch.pid

    def use_policy(self, spec: str, policy: JointPolicy) -> None:
        """Make `spec` (whose policies are `policy`) the agents' policy: the deployment starts with it, or the four
        agent nodes take it live; returns once all four announce its ids."""
        first = self._launch is None
        if first:
            self._start(spec)
        else:
            self._set_policies(spec)
        expected = {agent: policy[agent].policy_id for agent in AgentId}
        self._wait(lambda: self._announced == expected, _START_TIMEOUT_S if first else _SWAP_TIMEOUT_S,
                   lambda: f"the agents to announce {expected} (they announce {self._announced})")

    def run(self, request_id: int, seeds: Sequence[int]) -> ServedRequest:
        """Run one episode per seed (distinct seeds); returns once the simulator says the request is done."""
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"request {request_id}: its seeds must be distinct (an episode's end is known by its seed)")
        self._wait(lambda: self._request_pub.get_subscription_count() > 0
                   and self._done_subscription.get_publisher_count() > 0
                   and self._end_subscription.get_publisher_count() > 0, _START_TIMEOUT_S,
                   lambda: f"the simulator on {self.topics.run_episodes}")
        for seed in seeds:
            self._ends.pop(seed, None)
        request = encode_serialized(RunEpisodesMsg(request_id=request_id, seeds=tuple(seeds)))
        self._request_pub.publish(request)
        assert self._node is not None
        repeats = self._node.create_timer(RunEpisodesMsg.REPEAT_S, lambda: self._request_pub.publish(request))
        try:
            self._wait(lambda: request_id in self._done, _REQUEST_TIMEOUT_S + _EPISODE_TIMEOUT_S * len(seeds),
                       lambda: f"request {request_id} ({len(seeds)} episodes) to be done")
        finally:
            self._node.destroy_timer(repeats)
        done = self._done.pop(request_id)
        # the ends come on their own (reliable) topic before the done word; wait for any still on the way
        self._wait(lambda: all(seed in self._ends for seed in seeds), _SWAP_TIMEOUT_S,
                   lambda: f"the episode ends of request {request_id} (seeds without one: "
                           f"{[seed for seed in seeds if seed not in self._ends]})")
        return ServedRequest(done, [self._ends.pop(seed) for seed in seeds])

    def close(self) -> None:
        """Stop the deployment (SIGINT, as Ctrl-C) and the client node."""
        if self._node is not None:
            self._node.destroy_node()
            self._node = None
            rclpy.try_shutdown()
        if self._launch is not None:
            self._launch.send_signal(signal.SIGINT)
            try:
                self._launch.wait(_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._launch.kill()
                self._launch.wait()
            self._launch = None

    def __enter__(self) -> ServingDeployment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the deployment ---------------------------------------------------------------------------------

    def _start(self, spec: str) -> None:
        (self.home / "logs").mkdir(parents=True, exist_ok=True)
        command = [sys.executable, "-m", "aope_agents.deploy.launch", "--serve", "--episodes", "0",
                   "--orders", self.orders, "--policy", spec, "--run-dir", str(self.home / "logs"),
                   "--run-id", str(self.run_id), "--instance", self.instance, "--quiet"]  # never --fallback: training
        # reads every decision's log_prob (read_dataset refuses fallback decisions)
        if self.record:
            command += ["--record", str(self.home / "bags"), "--bag-per-request"]
        if self.locations is not None:
            command += ["--locations", self.locations]
        if self.t_ofs is not None:
            command += ["--t-ofs", str(self.t_ofs)]
        default_discovery_to_localhost()
        with (self.home / "logs" / "launch.log").open("wb") as log:
            self._launch = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=os.environ.copy(), start_new_session=True)
        rclpy.init(args=["aope_serving_client"])
        node = self._node = Node(f"aope_serving_client_{os.getpid()}", enable_rosout=False,
                                 start_parameter_services=False)
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(node)
        float_array = message_types()[0]
        for agent in AgentId:
            node.create_subscription(float_array, self.topics.policy_info(agent),
                                     lambda message, agent=agent: self._on_policy_info(agent, message),
                                     LATCHED_READER_QOS, raw=True)
        self._done_subscription = node.create_subscription(float_array, self.topics.run_episodes_done,
                                                           self._on_done, COMMAND_QOS, raw=True)
        self._end_subscription = node.create_subscription(float_array, self.topics.episode_end, self._on_end,
                                                          EPISODE_QOS, raw=True)
        self._request_pub = node.create_publisher(float_array, self.topics.run_episodes, COMMAND_QOS)
        self._parameter_clients = {
            agent: AsyncParameterClient(node, f"{self.topics.node_namespace}/{agent_node_name(agent)}")
            for agent in AgentId}

    def _on_policy_info(self, agent: AgentId, message: bytes) -> None:
        info = self._decoded(message, PolicyInfoMsg)
        if info is not None:
            self._announced[agent] = info.policy

    def _on_done(self, message: bytes) -> None:
        done = self._decoded(message, RunEpisodesDoneMsg)
        if done is not None:
            self._done[done.request_id] = done

    def _on_end(self, message: bytes) -> None:
        end = self._decoded(message, EpisodeEndMsg)
        if end is not None:
            self._ends[end.seed] = end

    def _decoded(self, message: bytes, message_class: type[_RunMessage]) -> _RunMessage | None:
        """The message if it is one of this deployment's (its run id), else None; the simulator logs bad ones."""
        try:
            decoded = decode_serialized(message, message_class)
        except CodecError:
            return None
        return decoded if decoded.run == self.run_id else None

    def _set_policies(self, spec: str) -> None:
        """Set `policy` on the four agent nodes; each checks the spec completely before it answers."""
        futures = {agent: client.set_parameters([Parameter("policy", value=spec)])
                   for agent, client in self._parameter_clients.items()}
        self._wait(lambda: all(future.done() for future in futures.values()), _SWAP_TIMEOUT_S,
                   lambda: f"the agent nodes to answer the change of their policy to {spec}")
        for agent, future in futures.items():
            result = future.result().results[0]
            if not result.successful:
                raise DeploymentError(f"{AGENT_NAMES[agent]} refused policy {spec}: {result.reason}")

    def _wait(self, condition: Callable[[], bool], timeout_s: float, what: Callable[[], str]) -> None:
        """Spin until `condition` holds; an error if the deployment exits first or `timeout_s` passes."""
        assert self._executor is not None and self._launch is not None
        deadline = time.monotonic() + timeout_s
        while not condition():
            if self._launch.poll() is not None:
                raise DeploymentError(f"the ROS deployment exited with code {self._launch.returncode}: "
                                      f"{self._deployment_reason()}")
            if time.monotonic() > deadline:
                raise DeploymentError(f"waited {timeout_s:.0f} s for {what()} (logs in {self.home / 'logs'})")
            self._executor.spin_once(timeout_sec=_SPIN_SLICE_S)

    def _deployment_reason(self) -> str:
        logs = self.home / "logs"
        launch = (logs / "launch.log").read_text(errors="replace").strip().splitlines()
        sim = logs / f"{SIM_NODE}.log"
        reason = failure_reason(sim) if sim.exists() else "no simulator log"
        return f"{launch[-1] if launch else 'launch.log is empty'}; simulator: {reason} (logs in {logs})"
