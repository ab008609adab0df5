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
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import re
import tempfile

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, FRAME_SCALE, OBS_DIMS, AgentId
from aope_interfaces_py.topics import CLOCK_TYPE, FLOAT64_MULTI_ARRAY_TYPE
from aope_sim_node.bag import BagError, BagFileWriter
from aope_sim_node.bag_reader import ChunkBlocks, McapFile, bag_files, stream_mcap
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
    "take_rows",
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

    def rows(self, rows: slice | np.ndarray, threads: int = 1) -> AppliedColumns:
        """A slice (views) or a selection (copies; the global states' on `threads` threads) of the rows."""
        return AppliedColumns(*(take_rows(getattr(self, name), rows, threads) for name in self.__dataclass_fields__))


def take_rows(array: np.ndarray, rows: slice | np.ndarray, threads: int = 1) -> np.ndarray:
    """array[rows]: a view for a slice; a big selection is copied on `threads` threads (numpy's take releases the
    GIL)."""
    if isinstance(rows, slice) or threads < 2 or array.dtype == object or len(rows) * array[:1].nbytes < 1 << 22:
        return array[rows]
    out = np.empty((len(rows), *array.shape[1:]), array.dtype)
    bounds = np.linspace(0, len(rows), threads + 1).astype(np.int64).tolist()

    def take(begin: int, end: int) -> None:
        np.take(array, rows[begin:end], axis=0, out=out[begin:end], mode="clip")  # "clip": no buffered copy of out

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(take, bounds[:-1], bounds[1:]))
    return out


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

_UID_FIELDS = ("run", "episode", "seed")
_COPIED_FIELDS: dict[str, tuple[str, ...]] = {
    "decision_applied": (*_UID_FIELDS, "k", "agent", "conveyor", "frame", "action", "log_prob", "global_state"),
    "decision_request": (*_UID_FIELDS, "k", "agent", "conveyor", "frame", "observation", "mask"),
    "action": _UID_FIELDS,
}
"""The fields the reader keeps of each decision kind, copied out of the chunks as columns."""
_VECTOR_FIELDS = {"global_state", "observation", "mask"}
"""Copied as float64 [n, width]; the other fields as int64 [n], except log_prob: float64 [n]."""
_DECODED_KINDS = {"episode_start", "episode_end", "policy_info"}
"""The few per-episode kinds, decoded message by message."""


@dataclass
class _Piece:
    """The messages of one layout in one block of a chunk, decoded on a reader thread: the columns of
    _COPIED_FIELDS (copies: the chunk is dropped afterwards), or the decoded messages of _DECODED_KINDS."""

    topic: str
    kind: str
    """"" for /clock"""
    n: int
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    policy: str = ""
    messages: list[codec.WireMessage] = field(default_factory=list)


def _decode_chunk(file: McapFile, blocks: ChunkBlocks) -> list[_Piece]:
    """Decode one chunk's messages into pieces. This runs on the reader's worker threads: the numpy copies release
    the GIL, so decoding one chunk overlaps the decompression of the next."""
    pieces = []
    for channel_id, block in blocks:
        topic = file.channels[channel_id].topic
        message_type = file.topic_type(channel_id)
        if message_type == CLOCK_TYPE:
            pieces.append(_Piece(topic, "", len(block.log_times)))
            continue
        if message_type != FLOAT64_MULTI_ARRAY_TYPE:
            raise BagError(f"{file.path}: topic {topic} has type {message_type!r}: not an AOPE bag")
        try:
            groups = _decode_groups(block.payloads)
        except codec.CodecError as error:
            raise codec.CodecError(f"{file.path}: topic {topic}: {error}") from None
        pieces.extend(_piece(topic, group) for group in groups)
    return pieces


def _decode_groups(payloads: np.ndarray) -> list[DecodedGroup]:
    """decode_block, faster for the usual block whose messages all carry the first one's layout bytes: then only the
    first message goes through decode_block's checks, and the others are compared with it byte for byte (and their
    wire version checked). Any other block takes decode_block's general path, which splits it or names the error."""
    [first] = decode_block(payloads[:1])
    heads = payloads[:, : len(first.layout.prefix)]
    values = payloads[:, len(first.layout.prefix) :].view("<f8")
    if np.all(heads == heads[0]) and np.all(values[:, 0] == codec.WIRE_VERSION):
        return [DecodedGroup(first.layout, np.arange(len(payloads)), values, first.first)]
    return decode_block(payloads)


def _piece(topic: str, group: DecodedGroup) -> _Piece:
    kind = group.first.KIND
    piece = _Piece(topic, kind, len(group.rows))
    if kind in _DECODED_KINDS:
        piece.messages = [codec.decode_any(group.layout.ros_message(values)) for values in group.values]
    for name in _COPIED_FIELDS.get(kind, ()):
        source = group.values[:, group.layout.columns(name)]
        if name in _VECTOR_FIELDS:
            piece.columns[name] = np.array(source, dtype=np.float64, order="C")
        else:
            piece.columns[name] = source[:, 0].astype(np.float64 if name == "log_prob" else np.int64)
    if kind == "decision_applied":
        piece.policy = group.layout.text("policy")
    return piece


class _Pool:
    """The pieces of one kind (of one agent, for requests), in file order, as one table."""

    def __init__(self, pieces: list[_Piece]) -> None:
        self.pieces = pieces
        self.n = sum(piece.n for piece in pieces)

    def column(self, name: str) -> np.ndarray:
        if not self.pieces:
            return np.zeros(0, np.int64)
        return np.concatenate([piece.columns[name] for piece in self.pieces])

    def uids(self) -> list[np.ndarray]:
        return [self.column(name) for name in _UID_FIELDS]

    def width(self, name: str) -> int:
        widths = {piece.columns[name].shape[1] for piece in self.pieces}
        if len(widths) > 1:
            raise BagError(f"field {name!r} has several widths {sorted(widths)} in one bag (several order sets?): "
                           "read such bags one order set at a time")
        return widths.pop()

    def scatter(self, name: str, positions: np.ndarray, out: np.ndarray, executor: Executor) -> np.ndarray:
        """out[positions[i]] = row i of the field `name`, skipping the rows whose position is -1: one copy, the
        pieces spread over the executor's threads (they write disjoint rows; numpy releases the GIL)."""
        begins = np.cumsum([0] + [piece.n for piece in self.pieces]).tolist()

        def put(piece: _Piece, begin: int) -> None:
            where = positions[begin : begin + piece.n]
            keep = where >= 0
            if keep.all():
                out[where] = piece.columns[name]
            elif keep.any():
                out[where[keep]] = piece.columns[name][keep]

        list(executor.map(put, self.pieces, begins))
        return out


def _sorted_runs(keys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(order sorting the rows by the integer key columns, most significant first; the start of each run of equal
    keys in that order). The sort is stable, so equal keys stay in file order. The columns are folded into one
    int64 key for a single argsort when their ranges allow, else sorted with lexsort."""
    n = len(keys[0])
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    combined = np.zeros(n, np.int64)
    span = 1
    for column in reversed(keys):
        low, high = int(column.min()), int(column.max())
        if span * (high - low + 1) >= 1 << 62:
            order = np.lexsort(keys[::-1])
            return order, _run_starts([column[order] for column in keys])
        combined += (column - low) * span
        span *= high - low + 1
    order = np.argsort(combined, kind="stable")
    return order, _run_starts([combined[order]])


def _run_starts(sorted_keys: list[np.ndarray]) -> np.ndarray:
    """The start of each run of equal keys in sorted key columns."""
    changed = np.zeros(max(0, len(sorted_keys[0]) - 1), bool)
    for column in sorted_keys:
        changed |= column[1:] != column[:-1]
    return np.concatenate([[0], np.flatnonzero(changed) + 1]) if len(sorted_keys[0]) else np.zeros(0, np.int64)


def _key_counts(keys: list[np.ndarray]) -> Iterable[tuple[tuple[int, ...], int]]:
    """(key, rows with that key) for each distinct key, in key order."""
    order, starts = _sorted_runs(keys)
    firsts = np.stack([column[order[starts]] for column in keys], axis=1).tolist()
    return zip(map(tuple, firsts), np.diff(np.append(starts, len(order))).tolist())


def _first_of_each_key(keys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(the row that comes first in file order for each distinct key, in key order; how many rows repeat it)."""
    order, starts = _sorted_runs(keys)
    return order[starts], np.diff(np.append(starts, len(order))) - 1


def _positions(picks: np.ndarray, n: int) -> np.ndarray:
    """positions[picks[i]] = i, -1 for the rows not picked."""
    positions = np.full(n, -1, np.int64)
    positions[picks] = np.arange(len(picks))
    return positions


def _uid_slices(uids: list[np.ndarray]) -> list[tuple[Uid, slice]]:
    """(uid, its rows) of rows sorted by uid."""
    starts = _run_starts(uids)
    ends = np.append(starts[1:], len(uids[0]))
    firsts = np.stack([column[starts] for column in uids], axis=1).tolist()
    return [((run, number, seed), slice(begin, end))
            for (run, number, seed), begin, end in zip(firsts, starts.tolist(), ends.tolist())]


def read_episodes(path: str | Path, *, salvage: bool = False, threads: int = 2) -> BagEpisodes:
    """Read a bag directory (or one .mcap file) into episodes. Each chunk is decoded as soon as it is decompressed
    (stream_mcap), so the McapFiles of BagEpisodes.files hold no message blocks (read_bag gives those)."""
    files = []
    pieces: list[_Piece] = []
    for file_path in bag_files(path):
        file, chunks = stream_mcap(file_path, _decode_chunk, salvage=salvage, threads=threads)
        files.append(file)
        pieces.extend(piece for chunk in chunks for piece in chunk)
    topic_counts = {channel.topic: 0 for file in files for channel in file.channels.values()}
    by_kind: dict[str, list[_Piece]] = {}
    for piece in pieces:
        topic_counts[piece.topic] = topic_counts.get(piece.topic, 0) + piece.n
        by_kind.setdefault(piece.kind, []).append(piece)
    del pieces  # the pools below hold the pieces only until their columns are pooled
    episodes: dict[Uid, EpisodeRecord] = {}

    def episode(uid: Uid) -> EpisodeRecord:
        return episodes.setdefault(uid, EpisodeRecord(uid))

    for kind in ("episode_start", "episode_end"):
        for piece in by_kind.get(kind, []):
            for message in piece.messages:
                record = episode((message.run, message.episode, message.seed))
                if getattr(record, kind[len("episode_"):]) is not None:
                    record.problems.append(f"{kind} recorded twice")
                setattr(record, kind[len("episode_"):], message)
                record.topic_counts[piece.topic] = record.topic_counts.get(piece.topic, 0) + 1

    for kind in ("action", "decision_request", "decision_applied"):
        _count_topics(by_kind.get(kind, []), episode)
    if by_kind.get("action"):
        for uid, count in _key_counts(_Pool(by_kind["action"]).uids()):
            episode(uid).actions = count  # type: ignore[arg-type]
    with ThreadPoolExecutor(max(1, threads)) as executor:
        applied = _attach_applied(_Pool(by_kind.pop("decision_applied", [])), episode, executor)
        requests = _attach_requests(by_kind.pop("decision_request", []), episode, executor)
    for record in episodes.values():
        _check(record)
    policy_infos = [message for piece in by_kind.get("policy_info", []) for message in piece.messages
                    if isinstance(message, codec.PolicyInfoMsg)]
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


def _count_topics(pieces: list[_Piece], episode: EpisodeOf) -> None:
    if not pieces:
        return
    names = sorted({piece.topic for piece in pieces})
    codes = np.concatenate([np.full(piece.n, names.index(piece.topic)) for piece in pieces])
    for (run, number, seed, code), count in _key_counts([*_Pool(pieces).uids(), codes]):
        record = episode((run, number, seed))
        record.topic_counts[names[code]] = record.topic_counts.get(names[code], 0) + count


def _attach_applied(pool: _Pool, episode: EpisodeOf, executor: Executor) -> AppliedColumns | None:
    """Pool the applied decisions (the first of each uid and k) sorted by (uid, k); give each episode its slice."""
    if not pool.n:
        return None
    uids = pool.uids()
    k = pool.column("k")
    picks, repeats = _first_of_each_key([*uids, k])
    positions = _positions(picks, pool.n)
    policies = np.concatenate([np.full(piece.n, piece.policy, dtype=object) for piece in pool.pieces])
    pooled = AppliedColumns(
        k=k[picks],
        agent=pool.column("agent")[picks],
        conveyor=pool.column("conveyor")[picks],
        frame=pool.column("frame")[picks],
        action=pool.column("action")[picks],
        log_prob=pool.column("log_prob")[picks],
        global_state=pool.scatter("global_state", positions, np.empty((len(picks), pool.width("global_state"))),
                                  executor),
        policy=policies[picks],
    )
    duplicates = np.concatenate([[0], np.cumsum(repeats)])
    for uid, rows in _uid_slices([column[picks] for column in uids]):
        record = episode(uid)
        repeated = int(duplicates[rows.stop] - duplicates[rows.start])
        if repeated:
            record.problems.append(f"{repeated} decisions applied twice")
        record.applied = pooled.rows(rows)
        record.applied_rows = rows
    return pooled


def _attach_requests(pieces: list[_Piece], episode: EpisodeOf, executor: Executor) -> dict[AgentId, RequestColumns]:
    """Pool each agent's requests (the first send per uid and k) sorted by (uid, k); give each episode its slice.
    The actor input is assembled in place: observation and mask are copied once, straight into it."""
    pieces_by_agent: dict[int, list[_Piece]] = {}
    for piece in pieces:
        agents = piece.columns["agent"]
        if np.any(agents != agents[0]):
            raise BagError(f"topic {piece.topic}: requests of several agents share one layout")
        pieces_by_agent.setdefault(int(agents[0]), []).append(piece)
    pooled: dict[AgentId, RequestColumns] = {}
    for agent_index, agent_pieces in sorted(pieces_by_agent.items()):
        agent = AgentId(agent_index)
        pool = _Pool(agent_pieces)
        obs_dim, n_actions = pool.width("observation"), pool.width("mask")
        if obs_dim != OBS_DIMS[agent]:
            raise BagError(f"{agent.name} requests carry {obs_dim} observation values, expected {OBS_DIMS[agent]}")
        uids = pool.uids()
        k = pool.column("k")
        picks, _ = _first_of_each_key([*uids, k])
        positions = _positions(picks, pool.n)
        frame = pool.column("frame")[picks]
        actor_input = np.empty((len(picks), obs_dim + n_actions + 1))
        pool.scatter("observation", positions, actor_input[:, :obs_dim], executor)
        pool.scatter("mask", positions, actor_input[:, obs_dim : obs_dim + n_actions], executor)
        actor_input[:, -1] = frame / FRAME_SCALE
        pooled[agent] = RequestColumns(k=k[picks], conveyor=pool.column("conveyor")[picks], frame=frame,
                                       actor_input=actor_input,
                                       mask=actor_input[:, obs_dim : obs_dim + n_actions].astype(np.int8),
                                       obs_dim=obs_dim)
        for uid, rows in _uid_slices([column[picks] for column in uids]):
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
