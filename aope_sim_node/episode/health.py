"""The simulator node's health report (aope_interfaces_py.health), without ROS: the run's totals — its ended episodes'
ledgers plus the running one's — and the decision it waits for.

ERROR while a request has waited longer than answer_timeout_s for its answer (a dead, stopped or respawning
agent), naming the agent and the decision.
"""

from __future__ import annotations

from collections.abc import Mapping

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.diagnostics import UnitStatus
from aope_interfaces_py.health import NodeHealth, fallback_key
from aope_sim_node.episode.ledger import EpisodeLedger

__all__ = ["SimHealth", "Waiting"]

Waiting = tuple[AgentId, int, float]
"""The pending decision: (agent, k, wall seconds it has waited for its answer)."""


class SimHealth:
    """The simulator's counts over the run, for its health report."""

    def __init__(self, name: str, run: int, answer_timeout_s: float) -> None:
        self.counts = NodeHealth(name, run=run, fallback=0)
        self.answer_timeout_s = answer_timeout_s
        self._ended = {"decisions": 0, "rejected": 0, "resent": 0}
        self._ended_fallback = dict.fromkeys(AGENT_NAMES, 0)

    def round_trip(self, ms: float, received_s: float) -> None:
        self.counts.latencies_ms.append(ms, received_s)

    def episode_ended(self, ledger: EpisodeLedger, applied: int) -> None:
        for key, value in _ledger_counts(ledger, applied).items():
            self._ended[key] += value
        for name, count in ledger.fallback_counts.items():
            self._ended_fallback[name] += count

    def status(self, now_s: float, running: tuple[EpisodeLedger, int] | None, policies: Mapping[str, str],
               waiting: Waiting | None) -> UnitStatus:
        """The status now: `running` is the running episode's (ledger, decisions applied), `policies` the agents'
        announced policy ids by name, `waiting` the pending decision."""
        current = _ledger_counts(*running) if running is not None else dict.fromkeys(self._ended, 0)
        counts = self.counts
        counts.decisions, counts.rejected, counts.resent = (self._ended[key] + current[key] for key in self._ended)
        fallback = {name: self._ended_fallback[name] + (running[0].fallback_counts[name] if running else 0)
                    for name in AGENT_NAMES}
        counts.fallback = sum(fallback.values())
        stuck = ""
        if waiting is not None and waiting[2] > self.answer_timeout_s:
            agent, k, waited_s = waiting
            stuck = f"waiting {waited_s:.1f} s for {AGENT_NAMES[agent]}'s answer to decision {k}"
        return counts.status(now_s, ",".join(f"{name}={policy}" for name, policy in policies.items()), stuck=stuck,
                             extra={fallback_key(name): count for name, count in fallback.items()})


def _ledger_counts(ledger: EpisodeLedger, applied: int) -> dict[str, int]:
    return {"decisions": applied, "rejected": sum(ledger.rejected.values()), "resent": ledger.resent}
