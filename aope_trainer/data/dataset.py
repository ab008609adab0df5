"""Training data from bags: episodes (grouped by episode uid) → per-agent and joint transitions with rewards.

    data = read_dataset("runs/it0001")              # a bag directory (ROS recording or headless collection)
    pc = data.agent(AgentId.PC)                     # every PC transition of every episode, pooled
    pc.actor_input, pc.mask, pc.action, pc.log_prob, pc.rewards["ILLR"]
    for episode in data.episodes:
        episode.joint.global_state, episode.joint.reward      # CDSC: the §16.4 joint sequence, by k

Per transition: agent, conveyor, frame, actor input (observation ++ mask ++ [frame/5e4], §14), mask, the applied
action, its log-probability and policy id, the critic's global state (§14.5) and the rewards of §15 — ILLR, ILGR
and CDIC per agent, CDSC on the joint sequence — raw, computed with the episode's t_ofs (scale them with
aope_trainer.data.rewards.reward_scale). Critic values are not stored: the trainer recomputes them. The agents' answers
and /clock are not read (read_episodes(skip_answers=True)): the applied decisions carry what training needs.

Episodes that are not complete in the bag (no end, missing decisions, …) are skipped with an
IncompleteEpisodeWarning. A damaged file raises BagCorruptError naming it; salvage=True reads the complete episodes
before the damage instead. A bag of another wire-format version raises codec.CodecError naming its version. A bag
with decisions that the simulator's fallback policy answered (decision_applied.fallback, launch.sh --fallback) is
refused with FallbackDecisionError naming them: no learner chose those actions, so they carry no log_prob to learn
from.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId
from aope_sim_node.recording.bag_episodes import (
    AppliedColumns,
    BagEpisodes,
    DecisionColumns,
    EpisodeRecord,
    read_episodes,
    select_rows,
)
from aope_sim_node.recording.replay_data import REPLAY_METADATA
from aope_trainer.data.rewards import episodes_illr_rewards, terminal_reward

__all__ = [
    "AgentTransitions",
    "Dataset",
    "Episode",
    "FallbackDecisionError",
    "IncompleteEpisodeWarning",
    "JointTransitions",
    "read_dataset",
]


class IncompleteEpisodeWarning(UserWarning):
    """An episode of the bag was skipped because the bag does not hold all of it."""


class FallbackDecisionError(ValueError):
    """The bag holds decisions the simulator's fallback policy answered: not training data."""


_NAMED_FALLBACKS = 5
"""Fallback decisions named in a FallbackDecisionError (then how many more)."""


@dataclass(frozen=True)
class AgentTransitions(DecisionColumns):
    """One agent's transitions (of one episode, or pooled over episodes), in decision order."""

    agent: AgentId
    episode: np.ndarray
    """int64 [n]: index of the transition's episode in Dataset.episodes"""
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

    @property
    def rewards(self) -> dict[str, np.ndarray]:
        return {"ILLR": self.reward_illr, "ILGR": self.reward_ilgr, "CDIC": self.reward_cdic}


@dataclass(frozen=True)
class JointTransitions(AppliedColumns):
    """All decisions in the §16.4 order (by k within each episode): the CDSC sequence — the applied decisions of
    the complete episodes with their episode, their row in their agent's transitions and the CDSC reward."""

    episode: np.ndarray
    """int64 [N]: index of the decision's episode in Dataset.episodes"""
    agent_index: np.ndarray
    """int64 [N]: the row of each decision in its agent's transitions of the same episode"""
    reward: np.ndarray
    """float64 [N]: CDSC, 0 everywhere and R_g at each episode's last decision"""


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
    """The complete episodes of a bag, pooled per agent and as one joint sequence; per-episode views in
    `episodes`; what was skipped."""

    path: Path
    episodes: list[Episode]
    joint: JointTransitions | None
    agents: dict[AgentId, AgentTransitions]
    skipped: list[tuple[tuple[int, int, int], list[str]]]
    """(uid, problems) of each incomplete episode"""
    damage: list[str]
    """salvage only: what stopped the reading of each damaged file"""

    @property
    def n_transitions(self) -> int:
        return 0 if self.joint is None else len(self.joint)

    def agent(self, agent: AgentId) -> AgentTransitions:
        """The agent's transitions of every episode, pooled in episode order."""
        if agent not in self.agents:
            raise ValueError(f"{self.path}: no transitions of {AgentId(agent).name}")
        return self.agents[AgentId(agent)]


def read_dataset(path: str | Path, *, salvage: bool = False, threads: int = 2) -> Dataset:
    """Read a bag (directory or .mcap file) into training transitions (see the module docstring)."""
    bag = read_episodes(path, salvage=salvage, threads=threads, skip_answers=True)
    _check_wire_version(bag)
    complete: list[EpisodeRecord] = []
    skipped = []
    for record in bag.episodes:
        if record.complete:
            complete.append(record)
            continue
        skipped.append((record.uid, list(record.problems)))
        warnings.warn(f"{bag.path}: episode run {record.uid[0]} #{record.uid[1]} seed {record.uid[2]} skipped: "
                      f"{'; '.join(record.problems)}", IncompleteEpisodeWarning, stacklevel=2)
    _refuse_fallbacks(bag.path, complete)
    if not complete or bag.applied is None:
        return Dataset(Path(path), [], None, {}, skipped, bag.damage)
    joint, agents, counts = _pooled(bag, complete, threads)
    return Dataset(Path(path), _episodes(complete, joint, agents, counts), joint, agents, skipped, bag.damage)


def _refuse_fallbacks(path: Path, records: list[EpisodeRecord]) -> None:
    """FallbackDecisionError naming (episode, agent, tick) of the first fallback decisions, if there are any."""
    found = []
    for record in records:
        applied = record.applied
        if applied is None:
            continue
        for row in np.flatnonzero(applied.fallback != codec.FALLBACK_NONE).tolist():
            found.append(f"run {record.uid[0]} episode {record.uid[1]} seed {record.seed} "
                         f"{AgentId(int(applied.agent[row])).name} k {int(applied.k[row])} tick "
                         f"{int(applied.frame[row])} "
                         f"({applied.fallback[row]})")
    if found:
        more = f" and {len(found) - _NAMED_FALLBACKS} more" if len(found) > _NAMED_FALLBACKS else ""
        raise FallbackDecisionError(
            f"{path}: {len(found)} decisions were answered by the simulator's fallback policy, not by the agents' "
            f"policies, and carry no log_prob to learn from: {'; '.join(found[:_NAMED_FALLBACKS])}{more}; record "
            "training data without --fallback")


def _check_wire_version(bag: BagEpisodes) -> None:
    for file in bag.files:
        version = file.metadata.get(REPLAY_METADATA, {}).get("wire_version")
        if version is not None and version not in map(str, codec.READABLE_WIRE_VERSIONS):
            raise codec.CodecError(f"{file.path}: wire-format version {version} is not supported: this build reads "
                                   f"versions {', '.join(map(str, codec.READABLE_WIRE_VERSIONS))}")


def _ended(record: EpisodeRecord) -> tuple[codec.EpisodeEndMsg, codec.EpisodeStartMsg]:
    """The end and start messages of a complete episode."""
    if record.end is None or record.start is None:
        raise ValueError(f"episode {record.uid} is not complete: {record.problems}")
    return record.end, record.start


def _rows_of(slices: list[slice], total: int) -> slice | np.ndarray:
    """All rows of the slices: a plain slice when they cover everything (no copy), else an index array."""
    if sum(s.stop - s.start for s in slices) == total and all(a.stop == b.start for a, b in zip(slices, slices[1:])):
        return slice(0, total)
    return np.concatenate([np.arange(s.start, s.stop) for s in slices])


def _pooled(bag: BagEpisodes, complete: list[EpisodeRecord], threads: int
            ) -> tuple[JointTransitions, dict[AgentId, AgentTransitions], np.ndarray]:
    """Pooled joint and per-agent arrays of the complete episodes (sorted by uid, then k) and the decisions per
    episode and agent ([n_episodes, 4])."""
    pooled = bag.applied
    if pooled is None:
        raise ValueError(f"{bag.path}: no applied decisions")
    complete_rows = _rows_of([r.applied_rows for r in complete], len(pooled.k))
    applied = pooled.rows(complete_rows)
    ends = [_ended(r) for r in complete]
    counts = np.array([[end.decisions[agent.name] for agent in AgentId] for end, _ in ends]).reshape(-1, len(AgentId))
    sizes = counts.sum(axis=1)
    episode = np.repeat(np.arange(len(complete)), sizes)
    t_end = np.array([end.t_end for end, _ in ends])
    r_g = np.array([terminal_reward(end.t_end, start.t_ofs) for end, start in ends])
    joint_reward = np.zeros(len(episode))
    joint_reward[np.cumsum(sizes) - 1] = r_g
    agent_index = np.zeros(len(episode), np.int64)
    agents: dict[AgentId, AgentTransitions] = {}
    for agent in AgentId:
        rows = np.flatnonzero(applied.agent == agent)
        if rows.size == 0:
            continue
        # rank of each decision among its agent's decisions in the same episode
        starts = np.repeat(np.cumsum(counts[:, agent]) - counts[:, agent], counts[:, agent])
        agent_index[rows] = np.arange(rows.size) - starts
        requests = bag.requests[agent]
        request_rows = _rows_of([r.request_rows[agent] for r in complete if agent in r.request_rows], len(requests.k))
        requests = requests.rows(request_rows)
        ilgr = np.zeros(rows.size)
        ilgr[np.cumsum(counts[:, agent])[counts[:, agent] > 0] - 1] = r_g[counts[:, agent] > 0]
        frame = applied.frame[rows]
        agents[agent] = AgentTransitions(
            agent=agent, episode=episode[rows], k=applied.k[rows], conveyor=applied.conveyor[rows], frame=frame,
            actor_input=requests.actor_input, mask=requests.mask, action=applied.action[rows],
            log_prob=applied.log_prob[rows], policy=applied.policy[rows],
            global_state=bag.applied_global_states(rows if isinstance(complete_rows, slice) else complete_rows[rows],
                                                   threads),
            t_end=t_end[episode[rows]], reward_illr=episodes_illr_rewards(agent, frame, counts[:, agent], t_end),
            reward_ilgr=ilgr, reward_cdic=ilgr.copy(),
        )
    joint = JointTransitions(**vars(applied), episode=episode, agent_index=agent_index, reward=joint_reward)
    return joint, agents, counts


def _episodes(complete: list[EpisodeRecord], joint: JointTransitions, agents: dict[AgentId, AgentTransitions],
              counts: np.ndarray) -> list[Episode]:
    """Per-episode views into the pooled arrays."""
    joint_bounds = np.concatenate([[0], np.cumsum(counts.sum(axis=1))])
    agent_bounds = {agent: np.concatenate([[0], np.cumsum(counts[:, agent])]) for agent in agents}
    episodes = []
    for index, record in enumerate(complete):
        end, start = _ended(record)
        episodes.append(Episode(
            uid=record.uid, t_end=end.t_end, t_ofs=start.t_ofs, orders=start.orders,
            orders_sha256=start.orders_sha256, terminal_reward=terminal_reward(end.t_end, start.t_ofs),
            duplicate_answers=end.duplicates,
            agents={agent: select_rows(transitions, slice(int(agent_bounds[agent][index]),
                                                          int(agent_bounds[agent][index + 1])))
                    for agent, transitions in agents.items() if counts[index, agent]},
            joint=select_rows(joint, slice(int(joint_bounds[index]), int(joint_bounds[index + 1]))),
        ))
    return episodes
