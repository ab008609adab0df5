"""A bag's AOPE messages grouped into episodes by episode uid (no ROS import).

Messages are grouped by their uid (run, episode, seed), never by their position in the file, so the interleaved
episodes of lockstep collection and several worker files read correctly. Decision messages come out as column
arrays sorted by k; the few per-episode messages (start, end, policy info) as codec message objects.

An episode is complete when its bag holds its start and end, exactly one applied decision for every k of
0..N−1 with N = the end message's decision count (per agent too), and a request for each of them. Anything
else lists its `problems`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import re
import tempfile

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, FRAME_SCALE, OBS_DIMS, AgentId
from aope_interfaces_py.topics import CLOCK_TYPE, FLOAT64_MULTI_ARRAY_TYPE
from aope_sim_node.bag import BagError, BagFileWriter
from aope_sim_node.bag_reader import McapFile, read_bag
from aope_sim_node.orders import OrderSet, load_orders
from aope_sim_node.wire_blocks import DecodedGroup, decode_block

__all__ = [
    "LOCATIONS_ATTACHMENT",
    "ORDERS_ATTACHMENT",
    "RECORDER_METADATA",
    "REPLAY_METADATA",
    "AppliedColumns",
    "BagEpisodes",
    "EpisodeRecord",
    "RequestColumns",
    "orders_from_bag",
    "read_episodes",
    "write_replay_data",
]

RECORDER_METADATA = "aope.recorder"
"""MCAP Metadata record in which the recorder reports its no-loss check (lost_messages, per-topic counts)."""
REPLAY_METADATA = "aope"
"""MCAP Metadata record with what re-simulating the bag's episodes needs besides its messages."""
ORDERS_ATTACHMENT = "orders.csv"
LOCATIONS_ATTACHMENT = "locations.csv"

Uid = tuple[int, int, int]
"""(run, episode, seed)"""


@dataclass(frozen=True)
class AppliedColumns:
    """The decisions that counted (decision_applied messages), sorted by (episode uid, k)."""

    k: np.ndarray
    agent: np.ndarray
    conveyor: np.ndarray
    frame: np.ndarray
    action: np.ndarray
    log_prob: np.ndarray
    global_state: np.ndarray
    """float64 [n, G]"""
    policy: np.ndarray
    """object [n]: policy id per decision"""

    def rows(self, rows: slice | np.ndarray) -> AppliedColumns:
        """A slice (views) or a selection (copies) of the rows."""
        return AppliedColumns(*(getattr(self, name)[rows] for name in self.__dataclass_fields__))


@dataclass(frozen=True)
class RequestColumns:
    """One agent's decision requests, the first send of each k, sorted by (episode uid, k)."""

    k: np.ndarray
    conveyor: np.ndarray
    frame: np.ndarray
    actor_input: np.ndarray
    """float64 [n, obs + n_actions + 1]: observation ++ mask ++ [frame / FRAME_SCALE] (§14), as the simulator
    builds it"""
    mask: np.ndarray
    """int8 [n, n_actions]"""
    obs_dim: int

    @property
    def observation(self) -> np.ndarray:
        return self.actor_input[:, : self.obs_dim]

    def rows(self, rows: slice | np.ndarray) -> RequestColumns:
        return RequestColumns(self.k[rows], self.conveyor[rows], self.frame[rows], self.actor_input[rows],
                              self.mask[rows], self.obs_dim)


@dataclass
class EpisodeRecord:
    """Everything a bag holds about one episode."""

    uid: Uid
    start: codec.EpisodeStartMsg | None = None
    end: codec.EpisodeEndMsg | None = None
    applied: AppliedColumns | None = None
    """this episode's rows of BagEpisodes.applied (views)"""
    applied_rows: slice = field(default_factory=lambda: slice(0, 0))
    requests: dict[AgentId, RequestColumns] = field(default_factory=dict)
    """this episode's rows of BagEpisodes.requests (views)"""
    request_rows: dict[AgentId, slice] = field(default_factory=dict)
    actions: int = 0
    """answers recorded (accepted or not)"""
    topic_counts: dict[str, int] = field(default_factory=dict)
    """messages of this episode per topic (the topics that carry the uid)"""
    problems: list[str] = field(default_factory=list)

    @property
    def seed(self) -> int:
        return self.uid[2]

    @property
    def complete(self) -> bool:
        return not self.problems

    @property
    def decisions(self) -> dict[str, int]:
        counts = np.bincount(self.applied.agent, minlength=4) if self.applied is not None else np.zeros(4, int)
        return {name: int(n) for name, n in zip(AGENT_NAMES, counts)}

    def policies(self) -> dict[str, list[str]]:
        """The policy ids whose answers were applied, per agent, in order of first use."""
        result: dict[str, list[str]] = {name: [] for name in AGENT_NAMES}
        if self.applied is not None:
            for agent, policy in zip(self.applied.agent.tolist(), self.applied.policy.tolist()):
                if policy not in result[AGENT_NAMES[agent]]:
                    result[AGENT_NAMES[agent]].append(policy)
        return result


@dataclass
class BagEpisodes:
    """A bag read into episodes."""

    path: Path
    files: list[McapFile]
    episodes: list[EpisodeRecord]
    """in (run, episode, seed) order"""
    policy_infos: list[codec.PolicyInfoMsg]
    topic_counts: dict[str, int]
    damage: list[str]
    applied: AppliedColumns | None
    """every applied decision of the bag (once per uid and k), sorted by (uid, k)"""
    requests: dict[AgentId, RequestColumns]
    """per agent, every request of the bag (first send per uid and k), sorted by (uid, k)"""
    """salvage only: what stopped the scan of each damaged file"""

    def recorder_reports(self) -> list[dict[str, str]]:
        return [f.metadata[RECORDER_METADATA] for f in self.files if RECORDER_METADATA in f.metadata]

    def clock_topics(self) -> set[str]:
        return {c.topic for f in self.files for i, c in f.channels.items() if f.topic_type(i) == CLOCK_TYPE}

    def lost_messages(self) -> int:
        """Messages the simulator published but the bag lacks. Per episode and topic for the topics that carry
        the episode uid (from each episode end's published counts); over the whole bag for /clock, whose
        messages carry no uid. (A recorder also writes its own live check: recorder_reports().)"""
        lost = 0
        clock_topics = self.clock_topics()
        clocks_published: dict[str, int] = {}
        for episode in self.episodes:
            if episode.end is None:
                continue
            for topic, published in episode.end.published.items():
                if topic in clock_topics or topic.endswith("/clock"):
                    clocks_published[topic] = clocks_published.get(topic, 0) + published
                else:
                    lost += max(0, published - episode.topic_counts.get(topic, 0))
        for topic, published in clocks_published.items():
            lost += max(0, published - self.topic_counts.get(topic, 0))
        return lost


EpisodeOf = Callable[[Uid], EpisodeRecord]
"""The record of a uid, created on first use."""


@dataclass
class _Parts:
    """Decoded groups of one kind, with the topic they came from."""

    groups: list[tuple[str, DecodedGroup]] = field(default_factory=list)

    def column(self, name: str, dtype: type = np.int64) -> np.ndarray:
        if not self.groups:
            return np.zeros(0, dtype)
        return np.concatenate([g.values[:, g.layout.columns(name)].reshape(-1) for _, g in self.groups]).astype(dtype)

    def width(self, name: str) -> int:
        widths = {g.layout.columns(name).stop - g.layout.columns(name).start for _, g in self.groups}
        if len(widths) > 1:
            raise BagError(f"field {name!r} has several widths {sorted(widths)} in one bag (several order sets?): "
                           "read such bags one order set at a time")
        return widths.pop()

    def gather(self, name: str, picks: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out[i] = row picks[i] (an index into the groups' concatenation) of the field `name`: one copy, straight
        from the groups' views."""
        inverse = np.full(sum(len(g.rows) for _, g in self.groups), -1, np.int64)
        inverse[picks] = np.arange(len(picks))
        offset = 0
        for _, group in self.groups:
            positions = inverse[offset : offset + len(group.rows)]
            offset += len(group.rows)
            source = group.values[:, group.layout.columns(name)]
            keep = positions >= 0
            if keep.all():
                out[positions] = source
            elif keep.any():
                out[positions[keep]] = source[keep]
        return out

    def texts(self, key: str) -> np.ndarray:
        return np.concatenate([np.full(len(g.rows), g.layout.text(key), dtype=object) for _, g in self.groups])

    def topics(self) -> np.ndarray:
        return np.concatenate([np.full(len(g.rows), topic, dtype=object) for topic, g in self.groups])

    def messages(self) -> Iterable[codec.WireMessage]:
        for _, group in self.groups:
            for row in range(len(group.rows)):
                yield codec.decode_any(group.layout.ros_message(group.values[row]))


def _decode_files(files: list[McapFile]) -> tuple[dict[str, _Parts], dict[str, int]]:
    parts: dict[str, _Parts] = {kind: _Parts() for kind in codec.MESSAGE_KINDS}
    counts: dict[str, int] = {}
    for file in files:
        for channel_id, channel in file.channels.items():
            blocks = file.blocks.get(channel_id, [])
            counts[channel.topic] = counts.get(channel.topic, 0) + sum(len(b.log_times) for b in blocks)
            message_type = file.topic_type(channel_id)
            if message_type == CLOCK_TYPE:
                continue
            if message_type != FLOAT64_MULTI_ARRAY_TYPE:
                raise BagError(f"{file.path}: topic {channel.topic} has type {message_type!r}: not an AOPE bag")
            for block in blocks:
                try:
                    groups = decode_block(block.payloads)
                except codec.CodecError as error:
                    raise codec.CodecError(f"{file.path}: topic {channel.topic}: {error}") from None
                for group in groups:
                    parts[group.first.KIND].groups.append((channel.topic, group))
    return parts, counts


def _uids(parts: _Parts) -> np.ndarray:
    return np.stack([parts.column("run"), parts.column("episode"), parts.column("seed")], axis=1)


def _group(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows grouped by their integer key rows: (order sorting the rows by key, start of each group in that order,
    the group's key). lexsort on the columns is much faster than np.unique(axis=0)."""
    order = np.lexsort(keys.T[::-1])
    sorted_keys = keys[order]
    if len(order) == 0:
        return order, np.zeros(0, np.int64), sorted_keys
    starts = np.concatenate([[0], np.flatnonzero(np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)) + 1])
    return order, starts, sorted_keys[starts]


def _first_per_key(keys: np.ndarray) -> np.ndarray:
    """Row indices sorted by key rows (lexicographic), keeping the first row of each distinct key."""
    order, starts, _ = _group(keys)
    return order[starts]


def _slices(uids: np.ndarray) -> dict[Uid, slice]:
    """Row ranges per uid of rows sorted by uid."""
    _, starts, unique = _group(uids)
    ends = np.append(starts[1:], len(uids))
    return {(int(a), int(b), int(c)): slice(int(s), int(e)) for (a, b, c), s, e in zip(unique.tolist(), starts, ends)}


def read_episodes(path: str | Path, *, salvage: bool = False, threads: int = 2) -> BagEpisodes:
    """Read a bag directory (or one .mcap file) into episodes."""
    files = read_bag(path, salvage=salvage, threads=threads)
    parts, topic_counts = _decode_files(files)
    episodes: dict[Uid, EpisodeRecord] = {}

    def episode(uid: Uid) -> EpisodeRecord:
        return episodes.setdefault(uid, EpisodeRecord(uid))

    for kind in ("episode_start", "episode_end"):
        for topic, message in zip(parts[kind].topics() if parts[kind].groups else [], parts[kind].messages()):
            record = episode((message.run, message.episode, message.seed))
            if getattr(record, kind[len("episode_"):]) is not None:
                record.problems.append(f"{kind} recorded twice")
            setattr(record, kind[len("episode_"):], message)
            record.topic_counts[topic] = record.topic_counts.get(topic, 0) + 1

    _count_topics(parts["action"], episode)
    _count_topics(parts["decision_request"], episode)
    _count_topics(parts["decision_applied"], episode)
    for uid, count in _rows_per_uid(parts["action"]).items():
        episode(uid).actions = count
    applied = _attach_applied(parts["decision_applied"], episode)
    requests = _attach_requests(parts["decision_request"], episode)
    for record in episodes.values():
        _check(record)
    policy_infos = [message for message in parts["policy_info"].messages() if isinstance(message, codec.PolicyInfoMsg)]
    return BagEpisodes(
        path=Path(path),
        files=files,
        episodes=[episodes[uid] for uid in sorted(episodes)],
        policy_infos=policy_infos,
        topic_counts=topic_counts,
        damage=[f.damage for f in files if f.damage],
        applied=applied,
        requests=requests,
    )


def _rows_per_uid(parts: _Parts) -> dict[Uid, int]:
    if not parts.groups:
        return {}
    uids = _uids(parts)
    _, starts, unique = _group(uids)
    counts = np.diff(np.append(starts, len(uids)))
    return {(int(a), int(b), int(c)): int(n) for (a, b, c), n in zip(unique.tolist(), counts.tolist())}


def _count_topics(parts: _Parts, episode: EpisodeOf) -> None:
    if not parts.groups:
        return
    names = sorted({topic for topic, _ in parts.groups})
    codes = np.concatenate([np.full(len(g.rows), names.index(topic)) for topic, g in parts.groups])
    keys = np.concatenate([_uids(parts), codes[:, None]], axis=1)
    _, starts, unique = _group(keys)
    counts = np.diff(np.append(starts, len(keys)))
    for (run, number, seed, code), count in zip(unique.tolist(), counts.tolist()):
        record = episode((run, number, seed))
        record.topic_counts[names[code]] = record.topic_counts.get(names[code], 0) + count


def _attach_applied(parts: _Parts, episode: EpisodeOf) -> AppliedColumns | None:
    """Pool the applied decisions (once per uid and k) sorted by (uid, k); give each episode its slice."""
    if not parts.groups:
        return None
    uids = _uids(parts)
    k = parts.column("k")
    order, starts, _ = _group(np.concatenate([uids, k[:, None]], axis=1))
    picks = order[starts]
    repeats = np.diff(np.append(starts, len(order))) - 1
    pooled = AppliedColumns(
        k=k[picks],
        agent=parts.column("agent")[picks],
        conveyor=parts.column("conveyor")[picks],
        frame=parts.column("frame")[picks],
        action=parts.column("action")[picks],
        log_prob=parts.column("log_prob", np.float64)[picks],
        global_state=parts.gather("global_state", picks, np.empty((len(picks), parts.width("global_state")))),
        policy=parts.texts("policy")[picks],
    )
    for uid, rows in _slices(uids[picks]).items():
        record = episode(uid)
        duplicates = int(repeats[rows].sum())
        if duplicates:
            record.problems.append(f"{duplicates} decisions applied twice")
        record.applied = pooled.rows(rows)
        record.applied_rows = rows
    return pooled


def _attach_requests(parts: _Parts, episode: EpisodeOf) -> dict[AgentId, RequestColumns]:
    """Pool each agent's requests (the first send per uid and k) sorted by (uid, k); give each episode its slice.
    The actor input is assembled in place: observation and mask are copied once, straight into it."""
    groups_by_agent: dict[int, _Parts] = {}
    for topic, group in parts.groups:
        groups_by_agent.setdefault(int(group.first.agent), _Parts()).groups.append((topic, group))
    pooled: dict[AgentId, RequestColumns] = {}
    for agent_index, agent_parts in groups_by_agent.items():
        agent = AgentId(agent_index)
        obs_dim, n_actions = agent_parts.width("observation"), agent_parts.width("mask")
        if obs_dim != OBS_DIMS[agent]:
            raise BagError(f"{agent.name} requests carry {obs_dim} observation values, expected {OBS_DIMS[agent]}")
        uids = _uids(agent_parts)
        k = agent_parts.column("k")
        picks = _first_per_key(np.concatenate([uids, k[:, None]], axis=1))
        frame = agent_parts.column("frame")[picks]
        actor_input = np.empty((len(picks), obs_dim + n_actions + 1))
        agent_parts.gather("observation", picks, actor_input[:, :obs_dim])
        agent_parts.gather("mask", picks, actor_input[:, obs_dim : obs_dim + n_actions])
        actor_input[:, -1] = frame / FRAME_SCALE
        pooled[agent] = RequestColumns(k=k[picks], conveyor=agent_parts.column("conveyor")[picks], frame=frame,
                                       actor_input=actor_input,
                                       mask=actor_input[:, obs_dim : obs_dim + n_actions].astype(np.int8),
                                       obs_dim=obs_dim)
        for uid, rows in _slices(uids[picks]).items():
            record = episode(uid)
            record.requests[agent] = pooled[agent].rows(rows)
            record.request_rows[agent] = rows
    return pooled


def _check(record: EpisodeRecord) -> None:
    problems = record.problems
    if record.start is None:
        problems.append("no episode_start")
    if record.end is None:
        problems.append("no episode_end (the episode did not finish in this bag)")
        return
    applied = record.applied
    n_expected = sum(record.end.decisions.values())
    if applied is None or len(applied.k) != n_expected or not np.array_equal(applied.k, np.arange(n_expected)):
        n = 0 if applied is None else len(applied.k)
        problems.append(f"{n} applied decisions recorded, the episode end counts {n_expected} (k = 0..{n_expected - 1})")
        return
    if record.decisions != record.end.decisions:
        problems.append(f"applied decisions per agent {record.decisions} differ from the end's {record.end.decisions}")
    for agent in AgentId:
        rows = applied.agent == agent
        requests = record.requests.get(agent)
        if rows.any() and (requests is None or not np.array_equal(requests.k, applied.k[rows])):
            problems.append(f"{agent.name}: requests missing for some applied decisions")


# --- replay data: what a renderer needs to re-simulate the recorded episodes -------------------------------------


def write_replay_data(writer: BagFileWriter, orders: OrderSet | None, values: dict[str, str]) -> None:
    """Attach the order data (CSV in the authors' format, storage locations) and write the REPLAY_METADATA record
    (wire_version, orders id, t_ofs and the caller's values: run, seeds, policies, sim_version, ...). The applied
    actions and the seeds are in the messages themselves."""
    metadata = {"wire_version": str(codec.WIRE_VERSION)}
    if orders is not None:
        writer.attach(ORDERS_ATTACHMENT, "text/csv", orders.csv_text().encode())
        writer.attach(LOCATIONS_ATTACHMENT, "text/csv", orders.locations_text().encode())
        metadata.update({"orders": orders.name, "orders_sha256": orders.sha256, "t_ofs": repr(orders.t_ofs),
                         "n_ship": str(orders.n_ship), "n_type": str(orders.n_type), "n_items": str(orders.n_items)})
    metadata.update(values)
    writer.add_metadata(REPLAY_METADATA, metadata)


def orders_from_bag(file: McapFile) -> OrderSet:
    """The order set a bag file was recorded with, rebuilt from its attachments and checked against its sha256."""
    metadata = file.metadata.get(REPLAY_METADATA)
    if metadata is None or ORDERS_ATTACHMENT not in file.attachments or LOCATIONS_ATTACHMENT not in file.attachments:
        raise BagError(f"{file.path}: no order data attached (record {REPLAY_METADATA!r} and "
                       f"{ORDERS_ATTACHMENT}/{LOCATIONS_ATTACHMENT})")
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", metadata.get("orders", "orders"))
    with tempfile.TemporaryDirectory() as directory:
        orders_path = Path(directory) / f"{name}.csv"
        locations_path = Path(directory) / "locations.csv"
        orders_path.write_bytes(file.attachments[ORDERS_ATTACHMENT])
        locations_path.write_bytes(file.attachments[LOCATIONS_ATTACHMENT])
        orders = load_orders(str(orders_path), locations=locations_path, t_ofs=float(metadata["t_ofs"]))
    if orders.sha256 != metadata.get("orders_sha256"):
        raise BagError(f"{file.path}: attached order data has sha256 {orders.sha256}, the bag says "
                       f"{metadata.get('orders_sha256')}")
    return OrderSet(metadata.get("orders", orders.name), orders.ship_ids, orders.type_ids, orders.need,
                    orders.locations, orders.t_ofs)
