"""Training data from bags: episodes (grouped by episode uid) → per-agent and joint transitions with rewards.

    data = read_dataset("runs/it0001")              # a bag directory (ROS recording or headless collection)
    pc = data.agent(AgentId.PC)                     # every PC transition of every episode, pooled
    pc.actor_input, pc.mask, pc.action, pc.log_prob, pc.rewards["ILLR"]
    for episode in data.episodes:
        episode.joint.global_state, episode.joint.reward      # CDSC: the §16.4 joint sequence, by k

Per transition: agent, conveyor, frame, actor input (observation ++ mask ++ [frame/5e4], §14), mask, the applied
action, its log-probability and policy id, the critic's global state (§14.5) and the rewards of §15 — ILLR, ILGR
and CDIC per agent, CDSC on the joint sequence — raw, computed with the episode's t_ofs (scale them with
aope_trainer.rewards.reward_scale). Critic values are not stored: the trainer recomputes them.

Episodes that are not complete in the bag (no end, missing decisions, …) are skipped with an
IncompleteEpisodeWarning. A damaged file raises BagCorruptError naming it; salvage=True reads the complete episodes
before the damage instead. A bag of another wire-format version raises codec.CodecError naming its version.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_sim_node.bag_episodes import REPLAY_METADATA, BagEpisodes, EpisodeRecord, read_episodes
from aope_trainer.rewards import global_rewards, illr_rewards, terminal_reward

__all__ = [
    "AgentTransitions",
    "Dataset",
    "Episode",
    "IncompleteEpisodeWarning",
    "JointTransitions",
    "read_dataset",
]


class IncompleteEpisodeWarning(UserWarning):
    """An episode of the bag was skipped because the bag does not hold all of it."""


@dataclass(frozen=True)
class AgentTransitions:
    """One agent's transitions (of one episode, or pooled over episodes), in decision order."""

    agent: AgentId
    episode: np.ndarray
    """int64 [n]: index of the transition's episode in Dataset.episodes"""
    k: np.ndarray
    """int64 [n]: position in the episode's joint sequence"""
    conveyor: np.ndarray
    frame: np.ndarray
    actor_input: np.ndarray
    """float64 [n, obs + n_actions + 1]"""
    mask: np.ndarray
    """int8 [n, n_actions]"""
    action: np.ndarray
    log_prob: np.ndarray
    policy: np.ndarray
    """object [n]: policy id of each applied answer"""
    global_state: np.ndarray
    """float64 [n, G]"""
    t_end: np.ndarray
    """int64 [n]: the episode's end tick"""
    reward_illr: np.ndarray
    reward_ilgr: np.ndarray
    reward_cdic: np.ndarray

    def __len__(self) -> int:
        return len(self.k)

    @property
    def rewards(self) -> dict[str, np.ndarray]:
        return {"ILLR": self.reward_illr, "ILGR": self.reward_ilgr, "CDIC": self.reward_cdic}


@dataclass(frozen=True)
class JointTransitions:
    """All decisions of one episode in the §16.4 order (by k): the CDSC sequence."""

    k: np.ndarray
    agent: np.ndarray
    conveyor: np.ndarray
    frame: np.ndarray
    action: np.ndarray
    log_prob: np.ndarray
    policy: np.ndarray
    global_state: np.ndarray
    agent_index: np.ndarray
    """int64 [N]: the row of each decision in its agent's AgentTransitions of this episode"""
    reward: np.ndarray
    """float64 [N]: CDSC, 0 everywhere and R_g at the last decision"""

    def __len__(self) -> int:
        return len(self.k)


@dataclass(frozen=True)
class Episode:
    """One complete recorded episode."""

    uid: tuple[int, int, int]
    """(run, episode, seed)"""
    t_end: int
    t_ofs: float
    orders: str
    orders_sha256: str
    terminal_reward: float
    """R_g of §15.2 with this episode's t_ofs"""
    duplicate_answers: int
    agents: dict[AgentId, AgentTransitions]
    joint: JointTransitions

    @property
    def seed(self) -> int:
        return self.uid[2]

    @property
    def makespan_s(self) -> float:
        return self.t_end / 10


@dataclass(frozen=True)
class Dataset:
    """The complete episodes of a bag, and what was skipped."""

    path: Path
    episodes: list[Episode]
    skipped: list[tuple[tuple[int, int, int], list[str]]]
    """(uid, problems) of each incomplete episode"""
    damage: list[str]
    """salvage only: what stopped the reading of each damaged file"""

    @property
    def n_transitions(self) -> int:
        return sum(len(episode.joint) for episode in self.episodes)

    def agent(self, agent: AgentId) -> AgentTransitions:
        """The agent's transitions of every episode, pooled in episode order."""
        parts = [episode.agents[agent] for episode in self.episodes if agent in episode.agents]
        if not parts:
            raise ValueError(f"{self.path}: no transitions of {AgentId(agent).name}")
        columns = {f.name: np.concatenate([getattr(part, f.name) for part in parts])
                   for f in fields(AgentTransitions) if f.name != "agent"}
        return AgentTransitions(agent=AgentId(agent), **columns)


def read_dataset(path: str | Path, *, salvage: bool = False, threads: int = 2) -> Dataset:
    """Read a bag (directory or .mcap file) into training transitions (see the module docstring)."""
    bag = read_episodes(path, salvage=salvage, threads=threads)
    _check_wire_version(bag)
    episodes: list[Episode] = []
    skipped = []
    for record in bag.episodes:
        if not record.complete:
            skipped.append((record.uid, list(record.problems)))
            warnings.warn(f"{bag.path}: episode run {record.uid[0]} #{record.uid[1]} seed {record.uid[2]} skipped: "
                          f"{'; '.join(record.problems)}", IncompleteEpisodeWarning, stacklevel=2)
            continue
        episodes.append(_episode(record, len(episodes)))
    return Dataset(Path(path), episodes, skipped, bag.damage)


def _check_wire_version(bag: BagEpisodes) -> None:
    for file in bag.files:
        version = file.metadata.get(REPLAY_METADATA, {}).get("wire_version")
        if version is not None and version != str(codec.WIRE_VERSION):
            raise codec.CodecError(f"{file.path}: wire-format version {version} is not supported: this build reads "
                                   f"version {codec.WIRE_VERSION}")


def _episode(record: EpisodeRecord, index: int) -> Episode:
    start, end, applied = record.start, record.end, record.applied
    if start is None or end is None or applied is None:  # complete episodes have all three
        raise ValueError(f"episode {record.uid} is not complete: {record.problems}")
    r_g = terminal_reward(end.t_end, start.t_ofs)
    n = len(applied.k)
    agent_index = np.zeros(n, np.int64)
    agents: dict[AgentId, AgentTransitions] = {}
    for agent in AgentId:
        rows = np.flatnonzero(applied.agent == agent)
        if rows.size == 0:
            continue
        agent_index[rows] = np.arange(rows.size)
        requests = record.requests[agent]
        frames = applied.frame[rows]
        ilgr = global_rewards(rows.size, r_g)
        agents[agent] = AgentTransitions(
            agent=agent,
            episode=np.full(rows.size, index, np.int64),
            k=applied.k[rows],
            conveyor=applied.conveyor[rows],
            frame=frames,
            actor_input=requests.actor_input(),
            mask=requests.mask,
            action=applied.action[rows],
            log_prob=applied.log_prob[rows],
            policy=applied.policy[rows],
            global_state=applied.global_state[rows],
            t_end=np.full(rows.size, end.t_end, np.int64),
            reward_illr=illr_rewards(agent, frames, end.t_end),
            reward_ilgr=ilgr,
            reward_cdic=ilgr.copy(),
        )
    joint = JointTransitions(
        k=applied.k, agent=applied.agent, conveyor=applied.conveyor, frame=applied.frame, action=applied.action,
        log_prob=applied.log_prob, policy=applied.policy, global_state=applied.global_state,
        agent_index=agent_index, reward=global_rewards(n, r_g),
    )
    return Episode(uid=record.uid, t_end=end.t_end, t_ofs=start.t_ofs, orders=start.orders,
                   orders_sha256=start.orders_sha256, terminal_reward=r_g, duplicate_answers=end.duplicates,
                   agents=agents, joint=joint)
