"""Collection over ROS 2 (train.sh --collect ros): a serving deployment that stays up across iterations.

The first collection starts `launch.sh --serve --episodes 0 --record DIR --bag-per-request` (the simulator, the
four agent nodes, the composed recorder) in an instance namespace of its own, bound by a run id, with the
iteration's acting checkpoint as the agents' policy. Each iteration then:

1. the new acting checkpoint is set as the `policy` parameter of the four agent nodes (a refusal is an error
   with the node's reason);
2. the collector waits until all four announce (policy_info) the policy ids of the run's current actors;
3. it sends the iteration's seeds on run_episodes (request id = the iteration);
4. the simulator says on run_episodes_done that the request's last episode ended, naming the request's bag,
   which the recorder closed before; the bag is moved to the trainer's place for the iteration's bag.

The deployment's logs stay in <RUN>/ros/<run id>/logs; it is stopped (SIGINT) when the run ends. A deployment
that exits, or a wait that runs out, is an error naming the deployment's log.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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
    PolicyInfoMsg,
    RunEpisodesDoneMsg,
    RunEpisodesMsg,
    decode_serialized,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.params import default_discovery_to_localhost
from aope_interfaces_py.qos import COMMAND_QOS, LATCHED_READER_QOS
from aope_interfaces_py.topics import SIM_NODE, Topics, agent_node_name

__all__ = ["RosCollectionError", "RosCollector", "RosDeploymentConfig"]

_SPIN_SLICE_S = 0.05
_START_TIMEOUT_S = 120.0
"""the deployment's start-up (five interpreters, torch in four) and the agents' first announcements"""
_SWAP_TIMEOUT_S = 60.0
_REQUEST_TIMEOUT_S = 120.0
_EPISODE_TIMEOUT_S = 10.0
"""a request may take _REQUEST_TIMEOUT_S plus this per episode (a lockstep LM episode takes ~0.3 s)"""
_STOP_TIMEOUT_S = 30.0


class RosCollectionError(RuntimeError):
    """The deployment failed, refused a policy or did not answer in time."""


@dataclass(frozen=True)
class RosDeploymentConfig:
    """What the deployment is started with: the run's order set (as train.sh got it) and where it works."""

    orders: str
    locations: str | None
    t_ofs: float | None
    directory: Path
    """<RUN>/ros: one sub-directory per deployment (logs, the bags being recorded, the acting checkpoints)"""


class RosCollector:
    """Collects an iteration's episodes with a serving deployment; see the module docstring."""

    def __init__(self, config: RosDeploymentConfig) -> None:
        self.config = config
        self.run_id = secrets.randbelow(2**53)
        self.home = config.directory / f"{self.run_id:x}"
        self.instance = f"/aope_train_{self.run_id:x}"
        self.topics = Topics(self.instance)
        self._launch: subprocess.Popen[bytes] | None = None
        self._node: Node | None = None
        self._executor: SingleThreadedExecutor | None = None
        self._announced: dict[AgentId, str] = {}
        self._done: dict[int, RunEpisodesDoneMsg] = {}
        self._previous_acting: Path | None = None

    def acting_dir(self, iteration: int) -> Path:
        """Where the acting checkpoint of an iteration goes (one per iteration: a new spec for the agents)."""
        return self.home / "acting" / f"iter_{iteration:06d}"

    def collect(self, acting: Path, policy: JointPolicy, seeds: list[int], bag: Path, request_id: int) -> float:
        """Run `seeds` with the checkpoint in `acting` (whose actors are `policy`) and move their bag to `bag`;
        returns the wall seconds from the policy change to the closed bag."""
        started = time.perf_counter()
        spec = f"ckpt:{acting.resolve()}"
        if self._launch is None:
            self._start(spec)
        else:
            self._set_policies(spec)
        expected = {agent: policy[agent].policy_id for agent in AgentId}
        self._wait(lambda: self._announced == expected, _START_TIMEOUT_S if self._previous_acting is None
                   else _SWAP_TIMEOUT_S, lambda: f"the agents to announce {expected} (they announce "
                                                 f"{self._announced})")
        if self._previous_acting is not None:
            shutil.rmtree(self._previous_acting, ignore_errors=True)
        self._previous_acting = acting
        done = self._run(request_id, seeds)
        bag.parent.mkdir(parents=True, exist_ok=True)
        Path(done.bag).rename(bag)
        return time.perf_counter() - started

    def close(self) -> None:
        """Stop the deployment (SIGINT, as Ctrl-C) and drop what it recorded after the last request."""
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
        for leftover in ("bags", "acting"):
            shutil.rmtree(self.home / leftover, ignore_errors=True)

    # ---- the deployment ---------------------------------------------------------------------------------

    def _start(self, spec: str) -> None:
        config = self.config
        (self.home / "logs").mkdir(parents=True, exist_ok=True)
        command = [sys.executable, "-m", "aope_agents.deploy.launch", "--serve", "--episodes", "0",
                   "--orders", config.orders, "--policy", spec, "--record", str(self.home / "bags"),
                   "--bag-per-request", "--run-dir", str(self.home / "logs"), "--run-id", str(self.run_id),
                   "--instance", self.instance, "--quiet"]
        if config.locations is not None:
            command += ["--locations", config.locations]
        if config.t_ofs is not None:
            command += ["--t-ofs", str(config.t_ofs)]
        default_discovery_to_localhost()
        with (self.home / "logs" / "launch.log").open("wb") as log:
            self._launch = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=os.environ.copy(), start_new_session=True)
        rclpy.init(args=["aope_trainer"])
        node = self._node = Node(f"aope_trainer_{os.getpid()}", enable_rosout=False,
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
        self._request_pub = node.create_publisher(float_array, self.topics.run_episodes, COMMAND_QOS)
        self._parameter_clients = {
            agent: AsyncParameterClient(node, f"{self.topics.node_namespace}/{agent_node_name(agent)}")
            for agent in AgentId}

    def _on_policy_info(self, agent: AgentId, message: bytes) -> None:
        try:
            info = decode_serialized(message, PolicyInfoMsg)
        except CodecError:
            return  # the simulator logs a bad announcement; here only the deployment's own ones count
        if info.run == self.run_id:
            self._announced[agent] = info.policy

    def _on_done(self, message: bytes) -> None:
        try:
            done = decode_serialized(message, RunEpisodesDoneMsg)
        except CodecError:
            return
        if done.run == self.run_id:
            self._done[done.request_id] = done

    def _set_policies(self, spec: str) -> None:
        """Set `policy` on the four agent nodes; each checks the spec completely before it answers."""
        futures = {agent: client.set_parameters([Parameter("policy", value=spec)])
                   for agent, client in self._parameter_clients.items()}
        self._wait(lambda: all(future.done() for future in futures.values()), _SWAP_TIMEOUT_S,
                   lambda: f"the agent nodes to answer the change of their policy to {spec}")
        for agent, future in futures.items():
            result = future.result().results[0]
            if not result.successful:
                raise RosCollectionError(f"{AGENT_NAMES[agent]} refused policy {spec}: {result.reason}")

    def _run(self, request_id: int, seeds: list[int]) -> RunEpisodesDoneMsg:
        self._wait(lambda: self._request_pub.get_subscription_count() > 0
                   and self._done_subscription.get_publisher_count() > 0, _START_TIMEOUT_S,
                   lambda: f"the simulator on {self.topics.run_episodes}")
        self._request_pub.publish(encode_serialized(RunEpisodesMsg(request_id=request_id, seeds=tuple(seeds))))
        self._wait(lambda: request_id in self._done, _REQUEST_TIMEOUT_S + _EPISODE_TIMEOUT_S * len(seeds),
                   lambda: f"request {request_id} ({len(seeds)} episodes) to be done")
        done = self._done.pop(request_id)
        if done.bag == RunEpisodesDoneMsg.NO_BAG:
            raise RosCollectionError(f"request {request_id} was done without a bag (is the recorder splitting "
                                     "its bags by request?)")
        return done

    def _wait(self, condition: Callable[[], bool], timeout_s: float, what: Callable[[], str]) -> None:
        """Spin until `condition` holds; an error if the deployment exits first or `timeout_s` passes."""
        assert self._executor is not None and self._launch is not None
        deadline = time.monotonic() + timeout_s
        while not condition():
            if self._launch.poll() is not None:
                raise RosCollectionError(f"the ROS deployment exited with code {self._launch.returncode}: "
                                         f"{self._deployment_reason()}")
            if time.monotonic() > deadline:
                raise RosCollectionError(f"waited {timeout_s:.0f} s for {what()} (logs in {self.home / 'logs'})")
            self._executor.spin_once(timeout_sec=_SPIN_SLICE_S)

    def _deployment_reason(self) -> str:
        logs = self.home / "logs"
        launch = (logs / "launch.log").read_text(errors="replace").strip().splitlines()
        sim = logs / f"{SIM_NODE}.log"
        reason = failure_reason(sim) if sim.exists() else "no simulator log"
        return f"{launch[-1] if launch else 'launch.log is empty'}; simulator: {reason} (logs in {logs})"
