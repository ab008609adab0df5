"""One episode's ledger: its start message, what the simulator published and received, what it refused, and its
end message — the one definition of the episode_start and episode_end messages, which the simulator node builds
while it runs an episode and the headless collector builds for the episodes it writes (aope_trainer.data.collector),
so that a headless bag holds the messages of a ROS one.

No ROS here: the node counts through it as it publishes and receives; `EpisodeLedger.lockstep` gives the counts of
an episode in which every request was answered once, which is what a headless run is.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.codec import REJECT_REASONS, EpisodeEndMsg, EpisodeStartMsg
from aope_interfaces_py.topics import Topics
from aope_sim_node.sim.contract import EpisodeEnd
from aope_sim_node.sim.orders import OrderSet

__all__ = ["EpisodeLedger", "simulator_version", "start_facts"]


@functools.lru_cache(maxsize=1)
def simulator_version() -> str:
    """The installed aope package version (pyproject.toml): episode_start.sim_version."""
    try:
        return version("aope")
    except PackageNotFoundError:
        return "0+unknown"


def start_facts(orders: OrderSet, backend: str) -> dict[str, Any]:
    """The fields of a run's episode_start messages that stay the same from episode to episode, computed once (the
    sha256 and the counts walk the order data)."""
    return {"t_ofs": orders.t_ofs, "n_ship": orders.n_ship, "n_type": orders.n_type, "n_items": orders.n_items,
            "n_orders": orders.n_orders, "orders": orders.name, "orders_sha256": orders.sha256,
            "sim_version": simulator_version(), "backend": backend}


def _published_counts(topics: Topics) -> dict[str, int]:
    """The zero counts of what the simulator publishes in an episode, in the key order of episode_end.published."""
    return dict.fromkeys((*(topics.request(a) for a in AgentId), topics.applied, topics.episode_start,
                          topics.episode_end, topics.clock), 0)


@dataclass
class EpisodeLedger:
    """The counts of one episode, identified by its uid (run, episode, seed)."""

    topics: Topics
    run: int
    episode: int
    seed: int
    published: dict[str, int] = field(init=False)
    """Messages published per topic (requests, applied, episode start and end, /clock)."""
    received: dict[str, int] = field(init=False)
    """Answers received per answer topic that carried this episode's uid (accepted or not)."""
    rejected: dict[str, int] = field(init=False)
    """Refused answers per reason (codec.REJECT_REASONS)."""
    duplicates: int = 0
    resent: int = 0

    def __post_init__(self) -> None:
        self.published = _published_counts(self.topics)
        self.received = dict.fromkeys((self.topics.action(a) for a in AgentId), 0)
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)

    @property
    def uid(self) -> tuple[int, int, int]:
        """(run, episode, seed)"""
        return self.run, self.episode, self.seed

    @property
    def fallback_counts(self) -> dict[str, int]:
        """Decisions of this episode the simulator answered itself, per agent name: zeros until the fallback of
        issue 20 item 1 counts them here (the simulator's health report reads them from this accessor)."""
        return dict.fromkeys(AGENT_NAMES, 0)

    @classmethod
    def lockstep(cls, topics: Topics, run: int, episode: int, end: EpisodeEnd, n_clocks: int) -> EpisodeLedger:
        """The ledger of an ended episode whose every request was answered once, with nothing refused or re-sent,
        and n_clocks /clock messages: what the simulator node counts for it."""
        ledger = cls(topics, run, episode, end.seed)
        for agent in AgentId:
            ledger.published[topics.request(agent)] = ledger.received[topics.action(agent)] = end.decisions[agent.name]
        ledger.published[topics.applied] = end.n_decisions
        ledger.published[topics.episode_start] = 1
        ledger.published[topics.clock] = n_clocks
        return ledger

    def start_message(self, facts: dict[str, Any], policies: dict[str, str]) -> EpisodeStartMsg:
        """The episode_start message: what the episode runs on (facts: start_facts; policies: the policy id per
        agent name)."""
        return EpisodeStartMsg(run=self.run, episode=self.episode, seed=self.seed, **facts,
                               policies={name: policies[name] for name in AGENT_NAMES})

    def end_message(self, end: EpisodeEnd) -> EpisodeEndMsg:
        """The episode_end message, which counts itself among the published ones."""
        published = dict(self.published)
        published[self.topics.episode_end] += 1
        return EpisodeEndMsg(
            run=self.run, episode=self.episode, seed=self.seed, t_end=end.t_end, makespan_s=end.makespan_s,
            decisions=dict(end.decisions), rejected=dict(self.rejected), duplicates=self.duplicates,
            resent=self.resent, published=published, received=dict(self.received))
