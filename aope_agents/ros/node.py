"""One agent (FR, PC, PR1 or PR2) as a ROS 2 node: answers the simulator's decision requests with its policy.

    python -m aope_agents.ros.node --ros-args -p role:=PC -p orders:=LM -p policy:=F3-P7-R4-S2

`policy` is any spec of aope_agents.policies.registry (a joint spec gives this role's part); by default the rule sweep's
best combination for the orders (aope_agents.policies.defaults), else F3-P7-R4-S2. The node
announces its policy on the latched policy_info topic, which is how the simulator knows it is there and what it
needs (rule features are sent only to a policy that reads them). Each decision k is answered once; a request sent again
gets the same answer again (from a cache, without asking the policy twice).

Live policy changes: setting the `policy` parameter checks the new spec completely before the set is answered —
it parses, names a policy this agent can play, its files exist and fit the node's orders and action counts —
on the parameter services' own executor thread (aope_interfaces_py.params.ParameterServer), so decisions keep
flowing meanwhile. A spec that fails is refused with the reason (the caller, e.g. `aope_ctl.sh param set`, gets
it) and the old policy keeps answering. An accepted one is already built: once the parameter is stored, the
policy holder is swapped in one assignment between two decisions and the change is announced (change counter +
1, k_from = the next decision), so `policy` always names the policy that answers. The start-up policy gets the
same checks. Exit codes: 0 after SIGINT/SIGTERM, 2 bad configuration.

Scheduled swaps (`swap_at`, launch.sh --swap-at; aope_agents.policies.schedule): this agent's parts of the schedule
wrap its policy (the start-up one and every live one), so that each request is answered by the policy of its frame
and each answer carries that policy's id; the node announces the policy that starts every episode, once.

The node belongs to the deployment of its `run_id` (aope_interfaces_py.deployment): it answers only that run's
requests, says once per run id when another deployment shares its topics, and ends when a second agent of its
role appears in its run. A policy that fails on a decision (a replay trace that does not fit, an action the
mask forbids) ends the node with the reason: the same request would fail again. Exit codes: 0 after
SIGINT/SIGTERM, 2 bad configuration, 3 the policy failed on a decision, 7 a second agent of this role in the
deployment (EXIT_CONFLICT).

Once a second the node reports its health on diagnostics (aope_interfaces_py.health: its policy, decisions answered,
latency percentiles, refused and re-sent requests, `restarts`). With `policy_path` it keeps the spec of its current
policy in that file, rewritten before a change is answered, so that launch.sh --respawn restarts it with that policy
(aope_agents.deploy.respawn).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rcl_interfaces.msg import SetParametersResult

from aope_agents.policies.errors import PolicyError
from aope_agents.policies.policy import Policy, PolicyRequest
from aope_agents.policies.announcement import OrderFacts, policy_info
from aope_agents.policies.registry import resolve_agent
from aope_agents.policies.schedule import agent_with_swaps, answering, parse_swaps
from aope_interfaces_py.agents import AGENT_NAMES, AgentId, agent_from_name
from aope_interfaces_py.deployment import EXIT_CONFLICT, Membership
from aope_interfaces_py.files import write_text_atomic
from aope_interfaces_py.health import NodeHealth, start_health_reports
from aope_interfaces_py.memtrace import EpisodeSnapshots
from aope_interfaces_py.codec import (
    ActionMsg,
    CodecError,
    DecisionRequestMsg,
    decode_serialized,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.param_fields import ConfigError, config_field
from aope_interfaces_py.params import (EXIT_CONFIG, ParameterServer, declare_config, end_process, run_node,
                                       spin_until_done)
from aope_interfaces_py.qos import DECISION_QOS, LATCHED_QOS
from aope_interfaces_py.topics import AOPE_NAMESPACE, Topics, agent_node_name
from aope_agents.policies.defaults import default_policy
from aope_sim_node.ros.config import OrderParameters

__all__ = ["EXIT_CONFIG", "EXIT_POLICY_FAILED", "AgentConfig", "AgentNode", "PolicyHolder", "main"]

EXIT_POLICY_FAILED = 3
_ANSWER_CACHE_SIZE = 64
"""Answers kept for re-sent requests; the simulator only ever re-sends its one pending request."""


@dataclass(frozen=True)
class AgentConfig(OrderParameters):
    """The agent node's parameters (one ROS parameter per field)."""

    role: str = config_field("", "the agent this node plays: FR | PC | PR1 | PR2")
    policy: str = config_field("", "policy spec (aope_agents.policies.registry; '' = the best rule combination for the "
                                   "orders); may be changed at run time", dynamic=True)
    run_id: int = config_field(0, "run id of the deployment: only this run's requests are answered", minimum=0,
                               maximum=2**53)
    swap_at: str = config_field("", "scheduled swaps TIME:AGENT=SPEC;... (aope_agents.policies.schedule): this "
                                    "agent's switch it to SPEC at its first request with frame >= 10*TIME of every "
                                    "episode")
    restarts: int = config_field(0, "times the supervisor restarted this node (launch.sh --respawn; reported in its "
                                    "health)", minimum=0)
    policy_path: str = config_field("", "file the node keeps the spec of its current policy in, rewritten at every "
                                        "change ('' = none): launch.sh --respawn restarts it with that policy")

    def __post_init__(self) -> None:
        try:
            agent_from_name(self.role)
        except ValueError as error:
            raise ConfigError(f"parameter 'role': {error}") from None

    @property
    def agent(self) -> AgentId:
        return agent_from_name(self.role)


@dataclass(frozen=True)
class _Active:
    """The policy that answers now, with its announcement number (replaced as a whole, never mutated)."""

    policy: Policy
    change: int
    k_from: int


class PolicyHolder:
    """Holds the active policy; `active` is replaced in one assignment, so a decision sees the old or the new."""

    def __init__(self, policy: Policy) -> None:
        self.active = _Active(policy, change=0, k_from=0)
        self._lock = threading.Lock()
        """Serialises swaps (two parameter changes in a row), never taken on the decision path."""

    def swap(self, policy: Policy, k_from: int) -> _Active:
        with self._lock:
            self.active = _Active(policy, change=self.active.change + 1, k_from=k_from)
            return self.active


class AgentNode(Node):
    """Answers the requests of one agent; see the module docstring."""

    def __init__(self, name: str) -> None:
        super().__init__(name, namespace=f"/{AOPE_NAMESPACE}", enable_rosout=False,
                         start_parameter_services=False)  # served by self.parameter_server
        self.config = declare_config(self, AgentConfig)
        self.agent = self.config.agent
        namespace = self.get_namespace()
        if not namespace.endswith(f"/{AOPE_NAMESPACE}"):
            raise ConfigError(f"node namespace {namespace!r} must end in /{AOPE_NAMESPACE}")
        self.topics = Topics(namespace[: -len(AOPE_NAMESPACE) - 1])
        self.orders = self.config.load_orders()
        self._facts = OrderFacts(self.orders)
        self.n_actions = self._facts.n_actions[self.agent]
        try:
            self._swaps = parse_swaps(self.config.swap_at, "parameter 'swap_at'")
        except PolicyError as error:
            raise ConfigError(str(error)) from None
        spec = self.config.policy or default_policy(self.orders)
        self.holder = PolicyHolder(self._resolve(spec))
        self._keep_policy(spec)
        self.get_logger().info(f"config {self.config}; orders {self.orders.id()}; policy "
                               f"{self.holder.active.policy.policy_id!r}")

        float_array = message_types()[0]
        self._action_pub = self.create_publisher(float_array, self.topics.action(self.agent), DECISION_QOS)
        self._info_pub = self.create_publisher(float_array, self.topics.policy_info(self.agent), LATCHED_QOS)
        # raw: the callback gets the CDR bytes, decoded directly by the codec (no Python message objects)
        self.create_subscription(float_array, self.topics.request(self.agent), self._on_request, DECISION_QOS,
                                 raw=True)
        self._accepted: Policy | None = None
        """The policy of a `policy` value just accepted, swapped in once the value is stored."""
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._answers: OrderedDict[tuple[int, int, int, int], bytes] = OrderedDict()
        self._next_k = 0
        self.health = NodeHealth(self.get_fully_qualified_name(), run=self.config.run_id,
                                 restarts=self.config.restarts)
        """Its counts, and (latencies_ms) the time from receiving a request to publishing its answer, per answered
        (not re-sent) decision."""
        start_health_reports(self, self.topics.diagnostics,
                             lambda: self.health.status(time.monotonic(), self.holder.active.policy.policy_id))
        self.finished: Future = Future()
        """Completed with the exit code when the node has to end on its own."""
        self.members = Membership(self, self.topics, self.config.run_id, AGENT_NAMES[self.agent],
                                  lambda message: self._fail(EXIT_CONFLICT, message))
        self.parameter_server = ParameterServer(self)
        self._snapshots = EpisodeSnapshots.from_env(agent_node_name(self.agent))
        # last: the announcement says the node is whole (a first request, or a stop, may follow at once)
        self._announce(self.holder.active)

    def _resolve(self, spec: str) -> Policy:
        try:
            return self._checked_policy(spec)
        except PolicyError as error:
            raise ConfigError(f"parameter 'policy': {error}") from None

    def _checked_policy(self, spec: str) -> Policy:
        """This agent's policy of `spec`, checked against the node's orders and action count (PolicyError)."""
        policy = agent_with_swaps(resolve_agent(spec, self.agent, self.orders), self.agent, self._swaps, self.orders)
        policy.check_fits(self.agent, self.n_actions, self.orders.name)
        return policy

    def _announce(self, active: _Active) -> None:
        self._info_pub.publish(encode_serialized(policy_info(self.config.run_id, self.agent, active.policy,
                                                             self._facts, active.change, active.k_from)))

    def _on_request(self, message: bytes) -> None:
        received = time.perf_counter()
        topic = self.topics.request(self.agent)
        try:
            request = decode_serialized(message, DecisionRequestMsg)
        except CodecError as error:
            self._refuse(f"{topic}: request ignored: {error}")
            return
        if self.members.foreign(request.run, f"a request on {topic}"):
            return
        if request.agent != self.agent:
            self._refuse(f"{topic}: request for agent {AGENT_NAMES[request.agent]} ignored (this is "
                         f"{AGENT_NAMES[self.agent]})")
            return
        if self._snapshots is not None:
            self._snapshots.episodes_seen(request.episode)  # the episodes before this request's
        key = (request.run, request.episode, request.seed, request.k)
        cached = self._answers.get(key)
        if cached is not None:
            self._action_pub.publish(cached)
            self.health.resent += 1
            return
        policy = answering(self.holder.active.policy, request.frame)  # one read: this decision uses exactly this one
        if policy.needs_rule_features and request.rule_features is None:
            # the simulator has not seen this policy's announcement yet; its re-send will carry them
            self._refuse(f"{topic}: request k {request.k} carries no rule features, which {policy.policy_id!r} "
                         "needs: waiting for the request to be sent again")
            return
        policy_request = PolicyRequest(
            seed=request.seed, k=request.k, agent=self.agent, conveyor=request.conveyor, frame=request.frame,
            mask=request.mask, actor_input=request.actor_input() if policy.needs_actor_input else None,
            rule_features=request.rule_features)
        try:
            action, log_prob = policy.act(policy_request)
        except PolicyError as error:
            self._fail(EXIT_POLICY_FAILED, f"{topic}: policy {policy.policy_id!r} failed on k {request.k}: {error}")
            return
        if not (0 <= action < request.mask.size and request.mask[action]):
            self._fail(EXIT_POLICY_FAILED, f"{topic}: policy {policy.policy_id!r} chose action {action} for k "
                                           f"{request.k}, which the mask {np.flatnonzero(request.mask).tolist()} "
                                           "does not allow")
            return
        answer = encode_serialized(ActionMsg.trusted(run=request.run, episode=request.episode, seed=request.seed,
                                             k=request.k, agent=self.agent, action=action, log_prob=log_prob,
                                             policy=policy.policy_id))
        self._action_pub.publish(answer)
        self.health.latencies_ms.append((time.perf_counter() - received) * 1e3, time.monotonic())
        self.health.decisions += 1
        self._answers[key] = answer
        if len(self._answers) > _ANSWER_CACHE_SIZE:
            self._answers.popitem(last=False)
        self._next_k = request.k + 1

    @property
    def refused(self) -> int:
        """Requests refused (undecodable, for another agent, lacking the rule features the policy needs)."""
        return self.health.rejected

    def _keep_policy(self, spec: str) -> None:
        if self.config.policy_path:
            write_text_atomic(Path(self.config.policy_path), spec)

    def _refuse(self, message: str) -> None:
        self.health.rejected += 1
        self.get_logger().error(message)

    def _fail(self, code: int, message: str) -> None:
        """End the node: no answer is sent any more, and main() returns `code`."""
        self.get_logger().fatal(message)
        if not self.finished.done():
            self.finished.set_result(code)

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Runs on the parameter server's thread: may take as long as the checks need."""
        for parameter in parameters:
            if parameter.name == "policy":
                keeps = f"{self.holder.active.policy.policy_id!r} keeps answering"
                if not isinstance(parameter.value, str) or not parameter.value.strip():
                    return SetParametersResult(successful=False, reason=f"policy must be a non-empty spec string, "
                                                                        f"got {parameter.value!r}; {keeps}")
                try:
                    self._accepted = self._checked_policy(parameter.value)
                except (PolicyError, OSError, ValueError) as error:  # a loader's file errors too: never fatal here
                    self.get_logger().error(f"parameter 'policy' refused: {error}; {keeps}")
                    return SetParametersResult(successful=False, reason=f"{error}; {keeps}")
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, parameters: list[Parameter]) -> None:
        policy, self._accepted = self._accepted, None
        if policy is None or not any(parameter.name == "policy" for parameter in parameters):
            return
        self._keep_policy(next(p.value for p in parameters if p.name == "policy"))  # before the set is answered
        active = self.holder.swap(policy, k_from=self._next_k)
        self._announce(active)
        self.get_logger().info(f"policy {policy.policy_id!r} answers from k {active.k_from} (change {active.change})")

    def latency_report(self) -> str:
        latencies = self.health.latencies_ms
        if not latencies.count:
            return "no decisions answered"
        recent = latencies.recent()
        window = "" if recent.size == latencies.count else f" (of the last {recent.size})"
        return (f"{latencies.count} decisions answered, decision latency p50 {np.percentile(recent, 50):.3f} ms p99 "
                f"{np.percentile(recent, 99):.3f} ms{window} max {latencies.max:.3f} ms; {self.refused} requests "
                "refused")


def _node_name(args: list[str]) -> str:
    """'fr' | 'pc' | 'pr1' | 'pr2' from a `role:=X` parameter on the command line (the node is named before its
    parameters can be read); 'agent' when there is none, which the role check then reports."""
    for arg in args:
        name, sep, value = arg.partition(":=")
        if sep and name == "role":
            try:
                return agent_node_name(agent_from_name(value))
            except ValueError:
                break
    return "agent"


def main(argv: list[str] | None = None) -> int:
    """Run the agent node until SIGINT/SIGTERM (or its policy fails)."""
    return run_node("aope_agent_node", argv, lambda args: AgentNode(_node_name(args)), _spin, _close)


def _spin(node: AgentNode) -> int:
    spin_until_done(node, node.finished)
    return int(node.finished.result())


def _close(node: AgentNode) -> None:
    node.get_logger().info(node.latency_report())
    node.parameter_server.close()
    node.members.linger()


if __name__ == "__main__":
    end_process(main())
