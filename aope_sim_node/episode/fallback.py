"""The simulator's fallback, without ROS: which decisions the simulator answers itself, and why.

With a fallback policy per agent (built-in policies that the compiled core plays itself: rules, first-valid,
last-valid, random:N), a decision is answered by the simulator with the deciding agent's fallback policy, and the
episode goes on, when
- no valid answer is in by the decision deadline (`deadline`, wall time from the request's first send);
- the agent is lost (`lost`): it has answered nothing since it first missed a deadline, for lost_after_s or more,
  or its node ended for good (launch.sh says so: `ended`). Its requests still go out, so that it can come back, but
  the fallback answers them at once;
- the agent's answer to the pending decision was rejected (`rejected`: its action is out of range or masked; an
  answer that cannot be decoded names no decision and changes nothing).

Any answer from the agent (one that comes too late too) or a new announcement (a restart, a live swap) makes it the
one that answers again from its next decision. A late answer to a decision the fallback answered is refused as
stale and counted (aope_sim_node.episode.answers), never applied twice. The reasons are codec.FALLBACK_REASONS, the
`fallback` field of decision_applied.

Without a fallback policy (`Fallback.from_parameters` gives None) nothing here runs: the simulator waits for every
answer, as it always did.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import FALLBACK_REASONS
from aope_interfaces_py.param_fields import ConfigError
from aope_sim_node.sim import compiled

__all__ = ["DEADLINE", "LOST", "REJECTED", "Fallback", "FallbackGuard", "fallback_parameter"]

DEADLINE, LOST, REJECTED = FALLBACK_REASONS


def fallback_parameter(policy_ids: tuple[str, ...]) -> str:
    """The simulator's `fallback` parameter for one built-in policy id per agent (FR, PC, PR1, PR2 order)."""
    return ",".join(policy_ids)


@dataclass(frozen=True)
class Fallback:
    """The fallback policy of each agent and when it answers."""

    policies: tuple[str, str, str, str]
    """a built-in policy id per agent (FR, PC, PR1, PR2), as the compiled core plays it"""
    deadline_s: float
    lost_after_s: float

    @classmethod
    def from_parameters(cls, spec: str, deadline_ms: float, lost_after_s: float) -> Fallback | None:
        """The simulator's `fallback` parameter ('' = none: None) checked against the compiled core, which plays
        these policies (ConfigError naming the part that is not one)."""
        if not spec:
            return None
        parts = [part.strip() for part in spec.split(",")]
        if len(parts) != len(AgentId):
            raise ConfigError(f"parameter 'fallback' must name one built-in policy per agent (FR,PC,PR1,PR2), got "
                              f"{spec!r}")
        if not compiled.AVAILABLE:
            raise ConfigError("parameter 'fallback': fallback policies are played by the compiled core, which is not "
                              "built (run scripts/setup.sh)")
        for agent, part in zip(AgentId, parts, strict=True):
            try:
                compiled.check_builtin_policy(part, int(agent))
            except ValueError as error:
                raise ConfigError(f"parameter 'fallback': {AGENT_NAMES[agent]}'s {part!r} is not a policy the "
                                  f"compiled core plays (rules, first-valid, last-valid, random:N): {error}") from None
        return cls(tuple(parts), deadline_ms / 1e3, lost_after_s)  # type: ignore[arg-type]


@dataclass
class FallbackGuard:
    """Per agent: missing (since when) or answering; and the fallback decisions counted over the node's life."""

    fallback: Fallback
    _missing_since_s: dict[AgentId, float] = field(default_factory=dict)
    counts: dict[str, dict[str, int]] = field(default_factory=lambda: {name: dict.fromkeys(FALLBACK_REASONS, 0)
                                                                       for name in AGENT_NAMES})
    """fallback decisions per agent name and reason, since the node started"""
    ended: set[AgentId] = field(default_factory=set)
    """the agents whose node ended for good (no restart): lost at once"""

    def policy(self, agent: AgentId) -> str:
        return self.fallback.policies[agent]

    def due_s(self, sent_s: float) -> float:
        """When the answer to a request first sent at sent_s is late (wall, monotonic)."""
        return sent_s + self.fallback.deadline_s

    def lost(self, agent: AgentId, now_s: float) -> bool:
        """Whether the agent's requests are answered by the fallback at once: missing for lost_after_s or more."""
        since = self._missing_since_s.get(agent)
        return agent in self.ended or (since is not None and now_s - since >= self.fallback.lost_after_s)

    def missed(self, agent: AgentId, now_s: float) -> str:
        """The agent's pending decision is past its deadline without a valid answer: why the fallback answers it
        (DEADLINE, or LOST once the agent has been missing for long enough)."""
        self._missing_since_s.setdefault(agent, now_s)
        return LOST if self.lost(agent, now_s) else DEADLINE

    def heard_from(self, agent: AgentId) -> None:
        """The agent answered (in time or not) or announced itself: it answers again from its next decision."""
        self._missing_since_s.pop(agent, None)

    def answered(self, agent: AgentId, reason: str) -> None:
        """Count a decision of `agent` that the fallback answered, and why."""
        self.counts[AGENT_NAMES[agent]][reason] += 1

    @property
    def fallback_counts(self) -> dict[str, int]:
        """Fallback decisions per agent name since the node started, whatever the reason (for diagnostics)."""
        return {name: sum(reasons.values()) for name, reasons in self.counts.items()}
