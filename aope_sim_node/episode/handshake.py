"""The simulator node's start-up handshake, without ROS: the first episode starts once all four agents have
announced a policy that fits the simulator's orders, every recorder known to be running has announced that it is
ready (one at least with wait_for_recorder) and the simulator's own publishers have matched the ready recorders'
subscriptions — a known recorder is waited for only recorder_timeout_s once the agents are there."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import PolicyInfoMsg, ReadyMsg
from aope_interfaces_py.topics import Topics
from aope_sim_node.sim.orders import OrderSet

__all__ = ["Log", "StartupHandshake"]


class Log(Protocol):
    """Where the handshake says what it waits for (an rclpy logger)."""

    def info(self, message: str) -> object: ...

    def warn(self, message: str) -> object: ...


@dataclass(eq=False)
class StartupHandshake:
    """The announcements the simulator has, and whether it may start."""

    topics: Topics
    orders: OrderSet
    n_actions: tuple[int, ...]
    wait_for_recorder: bool
    recorder_timeout_s: float
    log: Log
    policies: dict[AgentId, PolicyInfoMsg] = field(default_factory=dict, init=False)
    """The accepted announcement of each agent."""
    refused: dict[AgentId, str] = field(default_factory=dict, init=False)
    """Why an agent's latest announcement was not accepted (shown if the start-up wait fails)."""
    ready_recorders: dict[int, str] = field(default_factory=dict, init=False)
    """pid → node of the recorders whose ready announcement arrived."""
    _matched_recorders: set[int] = field(default_factory=set, init=False)
    """pids of the ready recorders every publisher of the simulator was seen matched with (asked no more)."""
    recorder_wait_s: float | None = field(default=None, init=False)
    """Since when the simulator waits for a recorder known to be running (None while it waits for none)."""
    _recorder_wait_over: bool = field(default=False, init=False)

    def announcement_problem(self, agent: AgentId, info: PolicyInfoMsg) -> str:
        """Why `info`, received on `agent`'s topic, does not fit this simulator ('' when it does)."""
        if info.agent != agent:
            return f"it names agent {AGENT_NAMES[info.agent]} on the topic of {AGENT_NAMES[agent]}"
        if info.orders_sha256 != self.orders.sha256:
            return (f"the agent runs orders {info.orders!r} (sha256 {info.orders_sha256[:12]}…) but the simulator "
                    f"runs {self.orders.name!r} (sha256 {self.orders.sha256[:12]}…)")
        if info.n_actions != self.n_actions[agent]:
            return f"n_actions {info.n_actions}, expected {self.n_actions[agent]}"
        return ""

    def announced(self, agent: AgentId, info: PolicyInfoMsg) -> tuple[str, PolicyInfoMsg | None]:
        """Take `agent`'s announcement: (why it was refused, '' if accepted; the agent's previous announcement)."""
        problem = self.announcement_problem(agent, info)
        if problem:
            self.refuse(agent, problem)
            return problem, None
        self.refused.pop(agent, None)
        previous = self.policies.get(agent)
        self.policies[agent] = info
        return "", previous

    def refuse(self, agent: AgentId, problem: str) -> None:
        """`agent`'s latest announcement was refused (e.g. undecodable): why."""
        self.refused[agent] = problem

    def recorder_ready(self, ready: ReadyMsg) -> None:
        self.ready_recorders[ready.pid] = ready.node

    def ready(self, now_s: float, known_recorders: Callable[[], tuple[set[int], int]],
              unmatched_topics: Callable[[dict[int, str]], list[str]]) -> bool:
        """Whether the first episode may start. known_recorders (asked only once the agents are there): the pids of
        the recorders announced on this machine (aope_interfaces_py.domain) and the number of publishers found on
        recorder/ready; unmatched_topics (asked once those are ready): the simulator's topics whose publisher has not
        matched the given ready recorders (pid → node) yet."""
        return len(self.policies) == len(AgentId) and self._recorders_ready(now_s, *known_recorders(),
                                                                            unmatched_topics)

    def _recorders_ready(self, now_s: float, announced_recorders: set[int], recorder_publishers: int,
                         unmatched_topics: Callable[[dict[int, str]], list[str]]) -> bool:
        if self._recorder_wait_over:
            return True
        if len(self.ready_recorders) < int(self.wait_for_recorder):
            return False  # the announce timeout ends the wait
        unready = announced_recorders - set(self.ready_recorders)
        missing = max(len(unready), recorder_publishers - len(self.ready_recorders))
        if missing > 0:
            which = f"{missing} recorder(s)" + (f" (pid {', '.join(map(str, sorted(unready)))})" if unready else "")
            awaited, failed = f"{which} running already to announce that they are ready", f"{which} did not announce"
        else:
            # a recorder is ready once its subscriptions matched our publishers; what we publish before our side
            # matched them reaches only the subscriptions matched already, and its bag would lack it
            to_match = {pid: node for pid, node in self.ready_recorders.items() if pid not in self._matched_recorders}
            unmatched = unmatched_topics(to_match) if to_match else []
            if not unmatched:
                self._matched_recorders.update(to_match)
                self.recorder_wait_s = None  # a recorder that comes later (a serving simulator) gets a wait of its own
                return True
            which = f"the publishers of {', '.join(unmatched)}"
            awaited = f"{which} to match the subscriptions of recorder(s) {', '.join(sorted(to_match.values()))}"
            failed = f"{which} did not match the ready recorder(s)"
        topic = self.topics.recorder_ready
        if self.recorder_wait_s is None:
            self.recorder_wait_s = now_s
            self.log.info(f"{topic}: waiting up to {self.recorder_timeout_s} s for {awaited}")
        if now_s - self.recorder_wait_s <= self.recorder_timeout_s:
            return False
        self.log.warn(f"{topic}: {failed} within {self.recorder_timeout_s} s: starting without them "
                      "(their bags will lack the first messages)")
        self._recorder_wait_over = True
        return True

    def missing_message(self, announce_timeout_s: float) -> str:
        """What the simulator still lacks when the announce timeout ends the wait."""
        missing = [AGENT_NAMES[a] for a in AgentId if a not in self.policies]
        parts = []
        if missing:
            reasons = [f"{AGENT_NAMES[a]}: {why}" for a, why in self.refused.items()]
            parts.append(f"no policy announcement from {', '.join(missing)} within {announce_timeout_s} s (topics "
                         f"{', '.join(self.topics.policy_info(AgentId[n]) for n in missing)})"
                         + (f"; refused: {'; '.join(reasons)}" if reasons else "")
                         + ": are the agent nodes running, with the same ROS_DOMAIN_ID, run_id and orders?")
        if self.wait_for_recorder and not self.ready_recorders:
            parts.append(f"no recorder announcement on {self.topics.recorder_ready}")
        return "; ".join(parts)
