"""A bag's AOPE messages grouped into episodes by episode uid (no ROS import).

Messages are grouped by their uid (run, episode, seed), never by their position in the file, so the interleaved
episodes of lockstep collection and several worker files read correctly. Decision messages come out as column
arrays sorted by k; the few per-episode messages (start, end, policy info) as codec message objects.

An episode is complete when its bag holds its start and end, exactly one applied decision for every k of
0..N−1 with N = the end message's decision count (per agent too), a request for each of them, and at least as
many messages on each topic that carries the uid as the end says the simulator sent or received in the episode
(EpisodeEndMsg.message_counts: re-sent requests and the agents' answers too). Anything else lists its `problems`.

Each chunk is decoded on the worker thread that decompressed it, its vector fields (global states, observations
and masks) copied straight into one float64 table per channel; when a writer wrote a channel's rows in (uid, k)
order, the request columns and applied_global_states are views of that table, not copies.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TypeVar

import functools
import threading

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, FRAME_SCALE, OBS_DIMS, AgentId
from aope_interfaces_py.topic_kinds import Counted, TopicKind, topic_kind
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.bag_reader import ChunkBlocks, McapFile, bag_files, stream_mcap
from aope_interfaces_py.wire_layout import LayoutCache
from aope_sim_node.recording.wire_blocks import DecodedGroup, decode_block

__all__ = [
    "RECORDER_METADATA",
    "AppliedColumns",
    "BagEpisodes",
    "DecisionColumns",
    "EpisodeRecord",
    "RequestColumns",
    "read_episodes",
    "select_rows",
]

RECORDER_METADATA = "aope.recorder"
"""MCAP Metadata record in which the recorder reports its no-loss check (lost_messages, per-topic counts)."""

Uid = tuple[int, int, int]
"""(run, episode, seed)"""
Columns = TypeVar("Columns")


def select_rows(columns: Columns, rows: slice | np.ndarray) -> Columns:
    """The same columns dataclass with every array field indexed by `rows` (views for a slice, copies for a
    selection); its other fields as they are."""
    values = {name: getattr(columns, name) for name in _field_names(type(columns))}
    return type(columns)(**{name: value[rows] if isinstance(value, np.ndarray) else value
                            for name, value in values.items()})


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    """A dataclass's field names (dataclasses.fields is slow for the thousands of row selections of a bag)."""
    return tuple(spec.name for spec in fields(cls))


@dataclass(frozen=True)
class DecisionColumns:
    """Base of the column sets of decisions: every array field holds one row per decision, all in one order."""

    k: np.ndarray
    """int64 [n]: position in the episode's joint sequence"""
    conveyor: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return len(self.k)

    def rows(self: Columns, rows: slice | np.ndarray) -> Columns:
        """A slice (views) or a selection (copies) of the rows."""
        return select_rows(self, rows)


@dataclass(frozen=True)
class AppliedColumns(DecisionColumns):
    """The decisions that counted (decision_applied messages), sorted by (episode uid, k)."""

    applied_frame: np.ndarray
    """int64 [n]: the tick the simulator applied the action at (frame in lockstep and in bags before wire version 4)"""
    agent: np.ndarray
    action: np.ndarray
    log_prob: np.ndarray
    global_state: np.ndarray
    """float64 [n, G]"""
    policy: np.ndarray
    """object [n]: policy id per decision"""
    fallback: np.ndarray
    """object [n]: codec.FALLBACK_NONE for an agent's answer, else why the simulator's fallback policy answered"""


@dataclass(frozen=True)
class RequestColumns(DecisionColumns):
    """One agent's decision requests, the first send of each k, sorted by (episode uid, k)."""

    actor_input: np.ndarray
    """float64 [n, obs + n_actions + 1]: observation ++ mask ++ [frame / FRAME_SCALE] (§14), as the simulator
    builds it"""
    mask: np.ndarray
    """int8 [n, n_actions]"""
    obs_dim: int

    @property
    def observation(self) -> np.ndarray:
        return self.actor_input[:, : self.obs_dim]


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

    def policy_ranges(self) -> dict[str, list[dict[str, object]]]:
        """Per agent, the runs of consecutive decisions answered by one policy in one way (the agent's own answer or
        the simulator's fallback, with its reason), in decision order: policy, fallback, first and last tick (the
        decisions' frames), the decisions in the run and the ticks they waited for their answers in all
        (applied_frame − frame: 0 in lockstep)."""
        result: dict[str, list[dict[str, object]]] = {name: [] for name in AGENT_NAMES}
        if self.applied is None:
            return result
        applied = self.applied
        for agent, policy, fallback, frame, applied_frame in zip(
                applied.agent.tolist(), applied.policy.tolist(), applied.fallback.tolist(), applied.frame.tolist(),
                applied.applied_frame.tolist()):
            runs = result[AGENT_NAMES[agent]]
            if runs and (runs[-1]["policy"], runs[-1]["fallback"]) == (policy, fallback):
                runs[-1]["last_tick"] = frame
                runs[-1]["decisions"] += 1  # type: ignore[operator]
                runs[-1]["waited_ticks"] += applied_frame - frame  # type: ignore[operator]
            else:
                runs.append({"policy": policy, "fallback": fallback, "first_tick": frame, "last_tick": frame,
                             "decisions": 1, "waited_ticks": applied_frame - frame})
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
    """salvage only: what stopped the scan of each damaged file"""
    applied: AppliedColumns | None
    """every applied decision of the bag (once per uid and k), sorted by (uid, k)"""
    requests: dict[AgentId, RequestColumns]
    """per agent, every request of the bag (first send per uid and k), sorted by (uid, k)"""
    applied_source: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    """(table, rows): applied.global_state[i] is table[rows[i]]; the table is the decoded data as it lay in the
    bag, so that applied_global_states can select back-to-back rows as a view"""

    def applied_global_states(self, rows: np.ndarray, threads: int = 1) -> np.ndarray:
        """applied.global_state[rows]: a view when those rows lay back to back in the bag (a writer that writes each
        agent's decisions by uid and k does so for each agent's rows), else a copy on `threads` threads."""
        if self.applied is None:
            raise BagError(f"{self.path}: no applied decisions")
        table, table_rows = self.applied_source or (self.applied.global_state, np.arange(len(self.applied.k)))
        return _take_rows(table, table_rows[rows], threads)

    def recorder_reports(self) -> list[dict[str, str]]:
        return [f.metadata[RECORDER_METADATA] for f in self.files if RECORDER_METADATA in f.metadata]

    def lost_messages(self) -> int:
        """Messages the simulator sent or received but the bag lacks. Per episode and topic for the topics that
        carry the episode uid (from each episode end's EpisodeEndMsg.message_counts); over the whole bag for /clock,
        whose messages carry no uid (topic_kinds.Counted). (A recorder also writes its own live check:
        recorder_reports().)"""
        lost = 0
        kinds = _topic_kinds(self.files)
        per_bag: dict[str, int] = {}
        for episode in self.episodes:
            if episode.end is None:
                continue
            for topic, expected in episode.end.message_counts().items():
                counted = kinds.get(topic, topic_kind(topic)).counted
                if counted is Counted.PER_BAG:
                    per_bag[topic] = per_bag.get(topic, 0) + expected
                elif counted is Counted.PER_EPISODE:
                    lost += max(0, expected - episode.topic_counts.get(topic, 0))
        for topic, expected in per_bag.items():
            lost += max(0, expected - self.topic_counts.get(topic, 0))
        return lost


def _channel_kind(file: McapFile, channel_id: int) -> TopicKind:
    """The kind of a channel's topic (topic_kinds); BagError for a type of no kind."""
    try:
        return topic_kind(file.channels[channel_id].topic, file.topic_type(channel_id))
    except ValueError as error:
        raise BagError(f"{file.path}: {error}: not an AOPE bag") from None


def _topic_kinds(files: list[McapFile]) -> dict[str, TopicKind]:
    """The kind of every topic of the files' channels."""
    return {channel.topic: _channel_kind(file, channel_id) for file in files
            for channel_id, channel in file.channels.items()}


EpisodeOf = Callable[[Uid], EpisodeRecord]
"""The record of a uid, created on first use."""

_UID_FIELDS = ("run", "episode", "seed")
_SCALAR_FIELDS: dict[str, tuple[str, ...]] = {
    "decision_applied": (*_UID_FIELDS, "k", "agent", "conveyor", "frame", "applied_frame", "action", "log_prob"),
    "decision_request": (*_UID_FIELDS, "k", "agent", "conveyor", "frame"),
    "action": _UID_FIELDS,
}
"""The one-value fields the reader keeps of each decision kind, copied out of the chunks as int64 columns (log_prob:
float64)."""
_OLDER_COLUMNS = {"applied_frame": "frame"}
"""The scalar fields older wire versions lack, read from the field they equal there (aope_interfaces_py.codec: every
decision was applied at its request's tick before wire version 4)."""
_VECTOR_FIELDS: dict[str, tuple[str, ...]] = {"decision_applied": ("global_state",),
                                              "decision_request": ("observation", "mask")}
"""Each kind's vector fields, copied side by side into one float64 row per message."""
_SPARE_COLUMNS = {"decision_request": 1}
"""Room at the end of each request row for the actor input's frame / FRAME_SCALE: request rows are actor inputs."""
_DECODED_KINDS = {"episode_start", "episode_end", "policy_info"}
"""The few per-episode kinds, decoded message by message."""


@dataclass
class _Piece:
    """The messages of one layout in one block of a chunk, decoded on a reader thread: the fields of _SCALAR_FIELDS
    and _VECTOR_FIELDS copied out of the chunk (it is dropped afterwards), or the decoded messages of _DECODED_KINDS."""

    topic: str
    kind: str
    """"" for /clock"""
    n: int
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    vectors: np.ndarray | None = None
    """float64 [n, width]: the vector fields side by side (vector_columns), rows of the channel's arena if it has
    one"""
    vector_columns: dict[str, slice] = field(default_factory=dict)
    arena: np.ndarray | None = None
    arena_row: int = 0
    """the arena row of vectors[0]"""
    policy: str = ""
    fallback: str = codec.FALLBACK_NONE
    messages: list[codec.WireMessage] = field(default_factory=list)


class _ChunkDecoder:
    """stream_mcap's consumer for one file: decodes each chunk into pieces, on the reader's worker threads (the numpy
    copies release the GIL, so decoding one chunk overlaps the decompression of the next).

    Each channel gets an arena: a float64 table with one row per message of the channel in file order (the message
    indexes give the counts before any chunk is read), into which the pieces copy their vector fields. When a
    kind's messages lie in a channel in the order the reader wants them — a writer that writes each agent's
    decisions by uid and k — a slice of the arena is the result itself and needs no second copy."""

    def __init__(self) -> None:
        self._arenas: dict[tuple[int, int], np.ndarray] = {}
        self._layouts = LayoutCache()
        self._lock = threading.Lock()

    def __call__(self, file: McapFile, blocks: ChunkBlocks) -> list[_Piece]:
        pieces = []
        for channel_id, block in blocks:
            topic = file.channels[channel_id].topic
            if not _channel_kind(file, channel_id).decoded:  # /clock, diagnostics, markers: counted only
                pieces.append(_Piece(topic, "", len(block.log_times)))
                continue
            try:
                groups = self._groups(block.payloads)
            except codec.CodecError as error:
                raise codec.CodecError(f"{file.path}: topic {topic}: {error}") from None
            for group in groups:
                piece = _piece(topic, group)
                if piece.kind in _VECTOR_FIELDS:
                    self._copy_vectors(piece, group, file.indexed_counts.get(channel_id), channel_id, block.first_row)
                pieces.append(piece)
        return pieces

    def _groups(self, payloads: np.ndarray) -> list[DecodedGroup]:
        """decode_block, faster for the usual block whose messages all carry the first one's layout bytes: the
        layout is recognised by a LayoutCache (parsed once per file), the first message decoded and checked by the
        codec, the others compared with it byte for byte and their wire version checked. Any other block takes
        decode_block's general path, which splits it or names the error."""
        with self._lock:
            layout = self._layouts.layout(payloads[0].tobytes())
        heads = layout.block_prefixes(payloads)  # the prefix is whole words: 4× fewer comparisons
        values = layout.block_values(payloads)
        if np.all(heads == heads[0]) and np.all(values[:, 0] == values[0, 0]):  # one version (the codec checks it)
            first = codec.decode_layout(layout, values[0])
            return [DecodedGroup(layout, np.arange(len(payloads)), values, first)]
        return decode_block(payloads)

    def _copy_vectors(self, piece: _Piece, group: DecodedGroup, channel_rows: int | None, channel_id: int,
                      first_row: int | None) -> None:
        width = 0
        for name in _VECTOR_FIELDS[piece.kind]:
            part = group.layout.columns(name)
            piece.vector_columns[name] = slice(width, width + part.stop - part.start)
            width += part.stop - part.start
        width += _SPARE_COLUMNS.get(piece.kind, 0)
        rows = group.rows
        if channel_rows is not None and first_row is not None and rows[-1] - rows[0] + 1 == len(rows):
            piece.arena = self._arena(channel_id, channel_rows, width)
            piece.arena_row = first_row + int(rows[0])
            piece.vectors = piece.arena[piece.arena_row : piece.arena_row + piece.n]
        else:
            piece.vectors = np.empty((piece.n, width))
        for name, columns in piece.vector_columns.items():
            piece.vectors[:, columns] = group.values[:, group.layout.columns(name)]

    def _arena(self, channel_id: int, rows: int, width: int) -> np.ndarray:
        with self._lock:
            arena = self._arenas.get((channel_id, width))
            if arena is None:
                arena = self._arenas[(channel_id, width)] = np.empty((rows, width))
            return arena


def _piece(topic: str, group: DecodedGroup) -> _Piece:
    """A piece with the group's scalar fields or decoded messages (the vector fields are _ChunkDecoder's)."""
    kind = group.first.KIND
    piece = _Piece(topic, kind, len(group.rows))
    if kind in _DECODED_KINDS:
        piece.messages = [codec.decode_layout(group.layout, values) for values in group.values]
    labels = {label for label, _, _ in group.layout.dims}
    for name in _SCALAR_FIELDS.get(kind, ()):
        label = name if name in labels else _OLDER_COLUMNS.get(name, name)
        column = group.values[:, group.layout.columns(label).start]
        piece.columns[name] = column.astype(np.float64 if name == "log_prob" else np.int64)
    if kind == "decision_applied":
        piece.policy = group.layout.text("policy")
        piece.fallback = group.first.fallback  # decoded: FALLBACK_NONE where an older version has no such field
    return piece


class _RowCopier:
    """Copies rows of large tables on `threads` threads (numpy's take releases the GIL) in the background: a copy is
    handed out at once and is complete once wait() (or the end of the with block) returns, so the caller's Python
    work overlaps it."""

    def __init__(self, threads: int) -> None:
        self.threads = max(1, threads)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._copies: list[Future[None]] = []

    def __enter__(self) -> _RowCopier:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.wait()

    def wait(self) -> None:
        """Wait for every copy handed out so far."""
        try:
            for copy in self._copies:
                copy.result()
        finally:
            self._copies.clear()
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None

    def run(self, work: Callable[[int, int], None], n: int) -> None:
        """work(begin, end) for `threads` parts of range(n); now on this thread when there is no pool."""
        if self._pool is None:
            work(0, n)
            return
        bounds = np.linspace(0, n, self.threads + 1).astype(np.int64).tolist()
        self._copies.extend(self._pool.submit(work, begin, end) for begin, end in zip(bounds[:-1], bounds[1:]))

    def take(self, array: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """array[rows]: a view when the rows are consecutive, else a copy (small ones made at once)."""
        if len(rows) and rows[-1] - rows[0] + 1 == len(rows) and np.all(np.diff(rows) == 1):
            return array[int(rows[0]) : int(rows[-1]) + 1]
        if self._pool is None or len(rows) * array[:1].nbytes < 1 << 22:
            return array[rows]
        out = np.empty((len(rows), *array.shape[1:]), array.dtype)

        def take(begin: int, end: int) -> None:
            np.take(array, rows[begin:end], axis=0, out=out[begin:end], mode="clip")  # "clip": no buffered copy of out

        self.run(take, len(rows))
        return out


def _take_rows(array: np.ndarray, rows: np.ndarray, threads: int) -> np.ndarray:
    """array[rows], a view when the rows are consecutive (see _RowCopier.take), complete on return."""
    with _RowCopier(threads) as copier:
        return copier.take(array, rows)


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

    def vector_columns(self, name: str) -> slice:
        """The columns of the vector field `name` in the rows of vectors()."""
        layouts = {(piece.vector_columns[name].start, piece.vector_columns[name].stop) for piece in self.pieces}
        if len(layouts) > 1:
            widths = sorted({stop - start for start, stop in layouts})
            raise BagError(f"field {name!r} has several widths {widths} in one bag (several order sets?): "
                           "read such bags one order set at a time")
        return slice(*layouts.pop())

    def arena(self) -> tuple[np.ndarray, int] | None:
        """(the arena, the arena row of pool row 0) when the pieces lie back to back in one arena, in pool order."""
        arena, row = self.pieces[0].arena, self.pieces[0].arena_row
        for piece in self.pieces:
            if arena is None or piece.arena is not arena or piece.arena_row != row:
                return None
            row += piece.n
        return arena, self.pieces[0].arena_row

    def vectors(self, picks: np.ndarray, copier: _RowCopier) -> np.ndarray:
        """The vector rows of the pool rows `picks`: a view of the arena when the pieces lie back to back in it and
        the picks are consecutive, else one copy by `copier` (complete once it has waited)."""
        source = self.arena()
        if source is not None:
            return copier.take(source[0], picks + source[1])
        out = np.empty((len(picks), self.pieces[0].vectors.shape[1]))
        positions = _positions(picks, self.n)
        begins = np.cumsum([0] + [piece.n for piece in self.pieces]).tolist()

        def put(first: int, last: int) -> None:  # pieces first..last-1; they write disjoint rows
            for piece, begin in zip(self.pieces[first:last], begins[first:last]):
                where = positions[begin : begin + piece.n]
                keep = where >= 0
                if keep.all():
                    out[where] = piece.vectors
                elif keep.any():
                    out[where[keep]] = piece.vectors[keep]

        copier.run(put, len(self.pieces))
        return out


@dataclass(frozen=True)
class _FoldedKeys:
    """Integer key columns folded into one int64 key that sorts like them (most significant column first)."""

    key: np.ndarray
    columns: list[tuple[int, int, int]]
    """per column (lowest value, number of values, its step in key)"""
    span: int
    """key lies in 0 .. span − 1"""

    @staticmethod
    def of(keys: list[np.ndarray]) -> _FoldedKeys | None:
        """None when there are no rows or the ranges are too wide for one int64."""
        if len(keys[0]) == 0:
            return None
        key = np.zeros(len(keys[0]), np.int64)
        columns = []
        span = 1
        for column in reversed(keys):
            low, high = int(column.min()), int(column.max())
            if span * (high - low + 1) >= 1 << 62:
                return None
            key += (column - low) * span
            columns.append((low, high - low + 1, span))
            span *= high - low + 1
        return _FoldedKeys(key, columns[::-1], span)


def _sorted_runs(keys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(order sorting the rows by the integer key columns, most significant first; the start of each run of equal
    keys in that order). The sort is stable, so equal keys stay in file order. The columns are folded into one
    int64 key for a single argsort when their ranges allow, else sorted with lexsort."""
    if len(keys[0]) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    folded = _FoldedKeys.of(keys)
    if folded is None:
        order = np.lexsort(keys[::-1])
        return order, _run_starts([column[order] for column in keys])
    order = np.argsort(folded.key, kind="stable")
    return order, _run_starts([folded.key[order]])


def _run_starts(sorted_keys: list[np.ndarray]) -> np.ndarray:
    """The start of each run of equal keys in sorted key columns."""
    changed = np.zeros(max(0, len(sorted_keys[0]) - 1), bool)
    for column in sorted_keys:
        changed |= column[1:] != column[:-1]
    return np.concatenate([[0], np.flatnonzero(changed) + 1]) if len(sorted_keys[0]) else np.zeros(0, np.int64)


def _key_counts(keys: list[np.ndarray]) -> Iterable[tuple[tuple[int, ...], int]]:
    """(key, rows with that key) for each distinct key, in key order: counted in one pass when the folded keys span
    few values (uids of one run: episodes × seeds), else by sorting."""
    folded = _FoldedKeys.of(keys)
    if folded is not None and folded.span <= 4 * len(keys[0]) + 4096:
        counts = np.bincount(folded.key, minlength=folded.span)
        present = np.flatnonzero(counts)
        values = np.stack([present // step % size + low for low, size, step in folded.columns], axis=1)
        return zip(map(tuple, values.tolist()), counts[present].tolist())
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


def read_episodes(path: str | Path, *, salvage: bool = False, threads: int = 2,
                  skip_answers: bool = False) -> BagEpisodes:
    """Read a bag directory (or one .mcap file) into episodes. Each chunk is decoded as soon as it is decompressed
    (stream_mcap), so the McapFiles of BagEpisodes.files hold no message blocks (read_bag gives those).

    skip_answers=True leaves out the topics whose kind training does not read (aope_interfaces_py.topic_kinds: the
    agents' answers and /clock, ~10 % of the bytes; the writers put them into chunks of their own, which are then not
    decompressed): the episodes' `actions` and `topic_counts` lack them, BagEpisodes.topic_counts takes their numbers
    from the message indexes (0 when salvaging), and lost_messages() is not meaningful. Topics of kinds that are not
    AOPE messages (/clock, diagnostics, markers) are only ever counted."""
    files = []
    pieces: list[_Piece] = []
    for file_path in bag_files(path):
        file, chunks = stream_mcap(file_path, _ChunkDecoder(), salvage=salvage, threads=threads,
                                   skip=_skipped_by_training if skip_answers else None)
        files.append(file)
        pieces.extend(piece for chunk in chunks for piece in chunk)
    topic_counts = {channel.topic: 0 for file in files for channel in file.channels.values()}
    if skip_answers:
        for file in files:
            for channel_id, count in file.indexed_counts.items():
                if _skipped_by_training(file, channel_id):
                    topic_counts[file.channels[channel_id].topic] += count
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

    # the applied global states are copied into (uid, k) order in the background, while the rest is pooled
    with _RowCopier(threads) as copier:
        applied, applied_source = _attach_applied(_Pool(by_kind.get("decision_applied", [])), episode, copier)
        for kind in ("action", "decision_request", "decision_applied"):
            _count_topics(by_kind.get(kind, []), episode)
        if by_kind.get("action"):
            for uid, count in _key_counts(_Pool(by_kind["action"]).uids()):
                episode(uid).actions = count  # type: ignore[arg-type]
        requests = _attach_requests(by_kind.pop("decision_request", []), episode, threads)
        kinds = _topic_kinds(files)

        def counted(topic: str) -> bool:
            kind = kinds.get(topic, topic_kind(topic))
            return kind.counted is Counted.PER_EPISODE and not (skip_answers and not kind.training)

        for record in episodes.values():
            _check(record, counted)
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
        applied_source=applied_source,
    )


def _skipped_by_training(file: McapFile, channel_id: int) -> bool:
    """The skip rule of read_episodes(skip_answers=True): the channels whose kind training does not read."""
    return not _channel_kind(file, channel_id).training


def _count_topics(pieces: list[_Piece], episode: EpisodeOf) -> None:
    if not pieces:
        return
    names = sorted({piece.topic for piece in pieces})
    codes = np.concatenate([np.full(piece.n, names.index(piece.topic)) for piece in pieces])
    for (run, number, seed, code), count in _key_counts([*_Pool(pieces).uids(), codes]):
        record = episode((run, number, seed))
        record.topic_counts[names[code]] = record.topic_counts.get(names[code], 0) + count


def _attach_applied(pool: _Pool, episode: EpisodeOf, copier: _RowCopier
                    ) -> tuple[AppliedColumns | None, tuple[np.ndarray, np.ndarray] | None]:
    """Pool the applied decisions (the first of each uid and k) sorted by (uid, k); give each episode its slice.
    Also returns BagEpisodes.applied_source. The global states are complete once `copier` has waited."""
    if not pool.n:
        return None, None
    uids = pool.uids()
    k = pool.column("k")
    picks, repeats = _first_of_each_key([*uids, k])
    global_state = pool.vectors(picks, copier)[:, pool.vector_columns("global_state")]
    source = pool.arena()
    # one small code per row, not an object array per piece: the object array is made once, for the picks
    names, codes = np.unique([piece.policy for piece in pool.pieces], return_inverse=True)
    policy_codes = np.repeat(codes, [piece.n for piece in pool.pieces])
    fallbacks, codes = np.unique([piece.fallback for piece in pool.pieces], return_inverse=True)
    fallback_codes = np.repeat(codes, [piece.n for piece in pool.pieces])
    pooled = AppliedColumns(
        k=k[picks],
        agent=pool.column("agent")[picks],
        conveyor=pool.column("conveyor")[picks],
        frame=pool.column("frame")[picks],
        applied_frame=pool.column("applied_frame")[picks],
        action=pool.column("action")[picks],
        log_prob=pool.column("log_prob")[picks],
        global_state=global_state,
        policy=np.asarray(names.tolist(), dtype=object)[policy_codes[picks]],
        fallback=np.asarray(fallbacks.tolist(), dtype=object)[fallback_codes[picks]],
    )
    duplicates = np.concatenate([[0], np.cumsum(repeats)])
    for uid, rows in _uid_slices([column[picks] for column in uids]):
        record = episode(uid)
        repeated = int(duplicates[rows.stop] - duplicates[rows.start])
        if repeated:
            record.problems.append(f"{repeated} decisions applied twice")
        record.applied = pooled.rows(rows)
        record.applied_rows = rows
    return pooled, None if source is None else (source[0], picks + source[1])


def _attach_requests(pieces: list[_Piece], episode: EpisodeOf, threads: int) -> dict[AgentId, RequestColumns]:
    """Pool each agent's requests (the first send per uid and k) sorted by (uid, k); give each episode its slice.
    The request rows are the actor inputs (observation, mask, room for the frame column)."""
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
        observation, mask = pool.vector_columns("observation"), pool.vector_columns("mask")
        obs_dim = observation.stop - observation.start
        if obs_dim != OBS_DIMS[agent]:
            raise BagError(f"{agent.name} requests carry {obs_dim} observation values, expected {OBS_DIMS[agent]}")
        uids = pool.uids()
        k = pool.column("k")
        picks, _ = _first_of_each_key([*uids, k])
        frame = pool.column("frame")[picks]
        with _RowCopier(threads) as copier:
            actor_input = pool.vectors(picks, copier)
        actor_input[:, -1] = frame / FRAME_SCALE
        pooled[agent] = RequestColumns(k=k[picks], conveyor=pool.column("conveyor")[picks], frame=frame,
                                       actor_input=actor_input, mask=actor_input[:, mask].astype(np.int8),
                                       obs_dim=obs_dim)
        for uid, rows in _uid_slices([column[picks] for column in uids]):
            record = episode(uid)
            record.requests[agent] = pooled[agent].rows(rows)
            record.request_rows[agent] = rows
    return pooled


def _check(record: EpisodeRecord, counted: Callable[[str], bool]) -> None:
    """List what the episode lacks; `counted(topic)`: whether the topic's messages were counted per episode."""
    problems = record.problems
    if record.start is None:
        problems.append("no episode_start")
    if record.end is None:
        problems.append("no episode_end (the episode did not finish in this bag)")
        return
    for topic, expected in record.end.message_counts().items():
        recorded = record.topic_counts.get(topic, 0)
        if counted(topic) and recorded < expected:
            problems.append(f"{topic}: {recorded} of the {expected} messages the simulator sent or received")
    applied = record.applied
    n_expected = sum(record.end.decisions.values())
    if applied is None or len(applied.k) != n_expected or not np.array_equal(applied.k, np.arange(n_expected)):
        n = 0 if applied is None else len(applied.k)
        problems.append(f"{n} applied decisions recorded, the episode end counts {n_expected} "
                        f"(k = 0..{n_expected - 1})")
        return
    if record.decisions != record.end.decisions:
        problems.append(f"applied decisions per agent {record.decisions} differ from the end's {record.end.decisions}")
    for agent in AgentId:
        rows = applied.agent == agent
        requests = record.requests.get(agent)
        if rows.any() and (requests is None or not np.array_equal(requests.k, applied.k[rows])):
            problems.append(f"{agent.name}: requests missing for some applied decisions")
