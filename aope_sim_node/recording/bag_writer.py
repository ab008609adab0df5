"""The .mcap files of our bags: rosbag2-conformant, written fast for our fixed message layouts (no ROS import).

What rosbag2's MCAP storage writes, and therefore what this writer writes (../shared/STACK.md):
  * header profile `ros2`; one `ros2msg` schema per type (recording.ros_interfaces.message_definition); `cdr`
    messages;
  * channel metadata `offered_qos_profiles` and `topic_type_hash` (recording.rosbag2_metadata, ros_interfaces);
  * a Metadata record `rosbag2` holding `serialized_metadata` (the file's rosbag2 metadata as YAML);
  * zstd-compressed chunks, each followed by its message indexes. A chunk's compressed data is one zstd frame
    followed by a zstd skippable frame (which zstd decoders pass over) holding the CRC-32 of that frame: damage
    is found by a pass over the compressed bytes (~7 % of the records) instead of an XXH64 content checksum over
    all records; the chunk's own CRC-32 field (of the records) is 0, "not computed";
  * a summary (with its CRC) of schemas, channels, statistics, chunk, attachment and metadata indexes and
    summary offsets. The directory's `metadata.yaml` is rosbag2_metadata.write_bag_metadata's.

Speed: training writes a bag of ~40k decisions per iteration, so messages are taken as blocks of equal-size CDR
payloads per channel. Inside a chunk, messages are grouped by channel (MCAP does not require log-time order within
a chunk; readers order through the message indexes). Each chunk is built and compressed on a small thread pool:
write_records only notes how to build its records, and the pool thread that compresses the chunk builds them
first, in a buffer of its own (cache-warm, and in parallel with the caller, which goes on to the next chunk without
waiting: such chunks hold no memory until they are built, so they queue up freely).

Salvage: recording.chunking.EpisodeChunks lays the recorder's bursts and the collector's batches out so that every
chunk ends with an episode's end (or holds only the one in flight): a file cut short keeps every episode that ended
before the cut.
The file is buffered (1 MiB) and chunks wait in the compression pool, so what a process killed with SIGKILL leaves
is what flush() made it hand to the OS (with fsync=True, to the disk as well): the recorder flushes after each
burst that holds an episode's end, before that end is reported.

Time: this module never reads a clock. Callers pass log_time/publish_time in ns, computed from sim ticks by the
one rule of aope_sim_node.recording.stamps.stamps_ns (aope_interfaces_py.agents.tick_to_ns of the sim tick).
"""

from __future__ import annotations

import functools
import os
import struct
import tempfile
import threading
import zlib
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from io import BufferedWriter
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding

from aope_sim_node.recording.chunking import CHUNK_BYTES
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.ros_interfaces import message_definition, type_hash
from aope_sim_node.recording.rosbag2_metadata import (
    ROS_DISTRO,
    ROSBAG2_METADATA_RECORD,
    BagFileInfo,
    TopicSpec,
    bag_metadata_yaml,
)
from aope_sim_node.sim import compiled

__all__ = [
    "CHUNK_CRC_FRAME",
    "CHUNK_CRC_MAGIC",
    "CRC_FRAME_LIBRARIES",
    "LIBRARY",
    "MCAP_MAGIC",
    "MESSAGE_HEADER_BYTES",
    "BagFileWriter",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "aope-bag/2"
"""The Header's library of our files; from version 2 on, every zstd chunk ends with its CHUNK_CRC_FRAME."""
CRC_FRAME_LIBRARIES = ("aope-bag/2",)
"""Libraries whose files must end every zstd chunk with a CHUNK_CRC_FRAME (a reader finds one missing as damage)."""
MESSAGE_HEADER_BYTES = 31
"""opcode u8, record length u64, channel id u16, sequence u32, log_time u64, publish_time u64."""
CHUNK_CRC_FRAME = struct.Struct("<III")
"""The zstd skippable frame that ends a chunk's compressed data: magic CHUNK_CRC_MAGIC, content size 4, and the
CRC-32 of the compressed bytes before it."""
CHUNK_CRC_MAGIC = 0x184D2A5A


# --- the .mcap file writer ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _DeferredRecords:
    """Message records of one block that the chunk's compression job builds, straight into its chunk buffer."""

    shape: tuple[int, int]
    """[messages, record bytes]"""
    build: Callable[[np.ndarray], None]
    """build(out) writes the records into out, a uint8 array of `shape`"""
    held_bytes: int = 0
    """memory the build keeps alive until it runs (payloads handed over to the writer)"""

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self.shape[1]


@dataclass
class _ChannelPart:
    """One channel's messages inside the chunk being built."""

    pieces: list[Any] = field(default_factory=list)
    """record runs, in order: bytes-like (built already) or _DeferredRecords"""
    log_times: list[np.ndarray] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)
    """record offsets relative to this part's first byte"""
    n_bytes: int = 0

    @property
    def n_messages(self) -> int:
        return sum(len(times) for times in self.log_times)


@dataclass
class _PendingChunk:
    """A chunk handed to the compression pool, which builds its deferred records and compresses it."""

    future: Future[bytes]
    start_ns: int
    end_ns: int
    size: int
    parts: dict[int, _ChannelPart]
    owned_bytes: int
    """the bytes of its records built already and of the payloads its deferred records hold (both held until the
    chunk is written); other deferred records cost nothing"""


def _count_chunk(chunk: _PendingChunk, counts: dict[int, int], start_ns: int | None,
                 end_ns: int) -> tuple[int | None, int]:
    """Add the chunk's messages to the per-channel counts; returns the time range widened to the chunk's."""
    for channel_id, part in chunk.parts.items():
        counts[channel_id] += part.n_messages
    return (chunk.start_ns if start_ns is None else min(start_ns, chunk.start_ns)), max(end_ns, chunk.end_ns)


def _fill_records(channel_id: int, first_sequence: int, log_times: np.ndarray, publish_times: np.ndarray,
                  fill: Callable[[int, int, np.ndarray], None], begin: int, records: np.ndarray) -> None:
    """Write the Message records of rows begin … begin+len(records)−1 into `records` ([m, record bytes] uint8):
    their headers here, their payloads by `fill`."""
    compiled.fill_message_headers(records, channel_id, first_sequence, log_times, publish_times)
    fill(begin, begin + len(records), records[:, MESSAGE_HEADER_BYTES:])


class _ChunkBuffer(threading.local):
    """Each compression thread's chunk memory, reused for every chunk it builds: fresh memory would cost a page
    fault per 4 KiB, about a quarter of the building time."""

    memory: np.ndarray | None = None

    def take(self, n_bytes: int) -> np.ndarray:
        if self.memory is None or len(self.memory) < n_bytes:
            self.memory = np.empty(n_bytes, np.uint8)
        return self.memory[:n_bytes]


def _build_and_compress(level: int, pieces: list[Any], size: int, buffer: _ChunkBuffer) -> bytes:
    """Lay the chunk's records out in this thread's buffer (building the deferred ones in place) and compress them
    in one call: a handful of GIL hand-overs per chunk, which matter while the caller's thread runs Python."""
    records = buffer.take(size)
    position = 0
    for piece in pieces:
        if isinstance(piece, _DeferredRecords):
            piece.build(records[position : position + piece.nbytes].reshape(piece.shape))
            position += piece.nbytes
        else:
            data = np.frombuffer(piece, np.uint8)
            records[position : position + len(data)] = data
            position += len(data)
    return _compress(level, records, size)


_FAST_HASH_LOG = 12
"""zstd's hash table at levels <= 1 (the fast strategy): 2^12 entries (16 KiB) stay in the L1 cache, which
compresses our chunks ~10 % faster than level 1's own 2^14 for 0.5 % more bytes (64-episode LM bag)."""


def _compress(level: int, records: np.ndarray, size: int) -> bytes:
    """The chunk's compressed data: one zstd frame of its records, without a content checksum (XXH64 over the
    records costs ~13 % of the compression time, and as much again when reading), then the CHUNK_CRC_FRAME of it."""
    frame = {"source_size": size, "write_checksum": 0, "write_content_size": 1}
    parameters = zstandard.ZstdCompressionParameters.from_level(level, **frame)
    if level <= 1 and parameters.hash_log > _FAST_HASH_LOG:
        parameters = zstandard.ZstdCompressionParameters.from_level(level, **frame, hash_log=_FAST_HASH_LOG)
    compressed = zstandard.ZstdCompressor(compression_params=parameters).compress(records)
    return compressed + CHUNK_CRC_FRAME.pack(CHUNK_CRC_MAGIC, 4, zlib.crc32(compressed))


class _SpilledRecords:
    """Summary records of a file being written (its chunk indexes), serialised into an unlinked temporary file
    beside it until the summary copies them: a recording of days writes ~14 chunks per LM episode, and their
    indexes held as records grew the recorder by ~11 kB per episode. Nothing is left behind by a crash."""

    def __init__(self, directory: Path) -> None:
        self._file = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115 - closed by close()
        self._count = 0

    def add(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._file.write(builder.end())
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def read(self) -> bytes:
        """Every record added, serialised, in order."""
        self._file.seek(0)
        data = self._file.read()
        self._file.seek(0, os.SEEK_END)
        return data

    def close(self) -> None:
        self._file.close()


class BagFileWriter:
    """Writes one rosbag2-conformant .mcap file.

    Lifecycle (explicit, as in mcap's Writer): start() → add_topic() → write()/write_block() → finish(). Used as a
    context manager it starts on entry and always finishes on exit, so even a failed run leaves a readable file.
    finish() is idempotent and returns the file's BagFileInfo for metadata.yaml.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        zstd_level: int = 1,
        chunk_bytes: int = CHUNK_BYTES,
        compression_threads: int = 2,
        library: str = LIBRARY,
        fsync: bool = False,
    ) -> None:
        """`fsync`: flush() and finish() also make the OS write the file to the disk (a recorder of a deployment:
        what it reported survives a crash of the machine too)."""
        self.path = Path(path)
        self.fsync = fsync
        self.zstd_level = zstd_level
        self.chunk_bytes = chunk_bytes
        self.compression_threads = max(1, compression_threads)
        self.library = library
        self._file: BufferedWriter | None = None
        self._offset = 0
        self._finished = False
        self._schemas: dict[str, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._topics: dict[int, TopicSpec] = {}
        self._sequence: dict[int, int] = {}
        self._counts: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self._chunk: dict[int, _ChannelPart] = {}
        self._chunk_bytes_now = 0
        self._chunk_start_ns = 0
        self._chunk_end_ns = 0
        self._pending: deque[_PendingChunk] = deque()
        self._failed_build: BaseException | None = None
        """the first error a deferred fill raised (its chunk is left out); raised by the next call"""
        self._owned_bytes_in_flight = 0
        """the built records the pool still holds: bounded, so that a fast caller cannot queue up unbounded memory
        (deferred records are built from the caller's data only when compressed, so they are free to queue)"""
        self._buffer = _ChunkBuffer()
        self._pool: ThreadPoolExecutor | None = None
        self._chunk_indexes: _SpilledRecords | None = None
        """made by start(): beside the file"""
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_count = 0

    # lifecycle

    def start(self) -> BagFileWriter:
        if self._file is not None:
            raise BagError(f"{self.path}: start() called twice")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb", buffering=1 << 20)  # noqa: SIM115 - closed in finish()
        self._chunk_indexes = _SpilledRecords(self.path.parent)
        self._pool = ThreadPoolExecutor(self.compression_threads, thread_name_prefix="mcap-zstd")
        self._emit(MCAP_MAGIC)
        self._emit_record(Header(profile=Profile.ROS2, library=self.library))
        return self

    def __enter__(self) -> BagFileWriter:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    def add_topic(self, topic: TopicSpec) -> int:
        """Register the topic's schema (once per type) and channel; returns the channel id."""
        self._require_open()
        for channel_id, known in self._topics.items():
            if known.name == topic.name:
                if known != topic:
                    raise BagError(f"{self.path}: topic {topic.name} registered as {known}, now as {topic}")
                return channel_id
        self._flush_chunk()
        schema = self._schemas.get(topic.type)
        if schema is None:
            schema = Schema(
                id=len(self._schemas) + 1,
                name=topic.type,
                encoding=SchemaEncoding.ROS2,
                data=message_definition(topic.type).encode(),
            )
            self._schemas[topic.type] = schema
            self._emit_record(schema)
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id,
            topic=topic.name,
            message_encoding=MessageEncoding.CDR,
            schema_id=schema.id,
            metadata={
                "offered_qos_profiles": topic.qos.yaml(),
                "topic_type_hash": type_hash(topic.type),
            },
        )
        self._channels[channel_id] = channel
        self._topics[channel_id] = topic
        self._sequence[channel_id] = 0
        self._counts[channel_id] = 0
        self._emit_record(channel)
        self._raise_failed_build()
        return channel_id

    def write_block(
        self, channel_id: int, log_times_ns: np.ndarray, publish_times_ns: np.ndarray, payloads: np.ndarray,
        handed_over: bool = False,
    ) -> None:
        """Add n messages of one channel at once: payloads is an [n, size] uint8 array of CDR messages. The
        records are built at once, since the caller may reuse `payloads` after this call; `handed_over`: the
        caller never changes `payloads` again, so they are copied later, by the compression thread of their
        chunk, straight into its buffer (one copy less, and off the caller's thread)."""
        payloads = np.asarray(payloads)
        if payloads.ndim != 2 or payloads.dtype != np.uint8:
            raise BagError(f"{self.path}: write_block payloads must be [n, size] uint8, got {payloads.dtype} "
                           f"{payloads.shape}")

        def copy(begin: int, end: int, out: np.ndarray) -> None:
            out[:] = payloads[begin:end]

        self._add_records(channel_id, log_times_ns, publish_times_ns, payloads.shape[1], copy, len(payloads),
                          deferred=handed_over, held_bytes=payloads.nbytes if handed_over else 0)
        self._raise_failed_build()

    def write_records(
        self,
        channel_id: int,
        log_times_ns: np.ndarray,
        publish_times_ns: np.ndarray,
        payload_bytes: int,
        fill: Callable[[int, int, np.ndarray], None],
        n: int | None = None,
    ) -> None:
        """Add n messages of one channel whose CDR payloads of `payload_bytes` each are built in place:
        fill(begin, end, out) writes rows begin:end into `out`, an [end − begin, payload_bytes] uint8 view of
        the message records (one copy, straight into the chunk). Large blocks are split at chunk size.

        fill runs later, on the compression thread of its chunk (so that building and compressing use every
        core), and must therefore only read data that stays unchanged until finish(). When it raises, its chunk
        is left out of the file and the error is raised by the next call of this writer (finish() still writes a
        complete, readable file)."""
        self._add_records(channel_id, log_times_ns, publish_times_ns, payload_bytes, fill, n, deferred=True)
        self._raise_failed_build()

    def end_chunk(self) -> None:
        """End the chunk being built: later messages go into new chunks. Messages a reader may skip (see
        bag_reader.stream_mcap) are best kept in chunks of their own, which it then need not decompress."""
        self._require_open()
        self._flush_chunk()

    def flush(self) -> None:
        """Write every message added so far (ending the chunk being built and waiting for the compression pool) and
        hand the file's bytes to the OS, and with fsync to the disk: a process killed afterwards leaves them in the
        file, where the salvage reader finds them."""
        self._require_open()
        self._flush_chunk()
        self._drain_chunks()
        self._sync()
        self._raise_failed_build()

    def attach(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """An MCAP attachment (e.g. the order data a renderer needs to re-simulate)."""
        self._require_open()
        self._flush_chunk()
        self._drain_chunks()
        offset = self._offset
        length = self._emit_record(
            Attachment(create_time=log_time_ns, log_time=log_time_ns, name=name, media_type=media_type, data=data)
        )
        self._attachment_indexes.append(
            AttachmentIndex(offset=offset, length=length, log_time=log_time_ns, create_time=log_time_ns,
                            data_size=len(data), name=name, media_type=media_type)
        )
        self._raise_failed_build()

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """An MCAP Metadata record (string → string)."""
        self._require_open()
        bad = {k: v for k, v in values.items() if not isinstance(k, str) or not isinstance(v, str)}
        if bad:
            raise BagError(f"{self.path}: metadata {name!r} needs str → str, got {bad!r}")
        self._flush_chunk()
        self._drain_chunks()
        offset = self._offset
        length = self._emit_record(Metadata(name=name, metadata=dict(values)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._metadata_count += 1
        self._raise_failed_build()

    def info(self) -> BagFileInfo:
        """The messages written so far (a chunk counts once it is written)."""
        return self._info(self._counts, self._start_ns, self._end_ns)

    def finish(self) -> BagFileInfo:
        """Flush the last chunk, write the rosbag2 metadata record, the summary and the footer; close the file."""
        if self._finished or self._file is None:
            return self.info()
        failure = None
        try:
            self._flush_chunk()
            # dumped while the last chunks compress, and again if one of them is left out
            expected = self._info_once_written()
            serialized = bag_metadata_yaml([expected])
            self._drain_chunks()
            failure, self._failed_build = self._failed_build, None
            if self.info() != expected:
                serialized = bag_metadata_yaml([self.info()])
            self.add_metadata(ROSBAG2_METADATA_RECORD, {"serialized_metadata": serialized, "ros_distro": ROS_DISTRO})
            self._emit_record(DataEnd(data_section_crc=0))
            self._write_summary()
            self._sync()
        finally:
            self._finished = True
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            if self._chunk_indexes is not None:
                self._chunk_indexes.close()
            self._file.close()
        if failure is not None:
            raise failure
        return self.info()

    # internals

    def _info(self, counts: Mapping[int, int], start_ns: int | None, end_ns: int) -> BagFileInfo:
        return BagFileInfo(
            path=self.path.name,
            topics=list(self._topics.values()),
            message_counts={self._topics[c].name: n for c, n in counts.items()},
            start_ns=start_ns or 0,
            end_ns=end_ns,
        )

    def _info_once_written(self) -> BagFileInfo:
        """info() as it will be once the chunks in the pool are written."""
        counts = dict(self._counts)
        start_ns, end_ns = self._start_ns, self._end_ns
        for chunk in self._pending:
            start_ns, end_ns = _count_chunk(chunk, counts, start_ns, end_ns)
        return self._info(counts, start_ns, end_ns)

    def _require_open(self) -> None:
        if self._file is None or self._finished:
            raise BagError(f"{self.path}: writer is {'finished' if self._finished else 'not started'}")

    def _require_channel(self, channel_id: int) -> None:
        self._require_open()
        if channel_id not in self._channels:
            raise BagError(f"{self.path}: unknown channel id {channel_id} (known: {sorted(self._channels)})")

    def _add_records(self, channel_id: int, log_times_ns: np.ndarray, publish_times_ns: np.ndarray,
                     payload_bytes: int, fill: Callable[[int, int, np.ndarray], None], n: int | None,
                     deferred: bool, held_bytes: int = 0) -> None:
        """Reserve the records of n messages in the chunks (split at chunk size) and fill them: now, or in the
        chunk's compression job (which keeps `held_bytes` of the caller's memory alive until then)."""
        self._require_channel(channel_id)
        n = len(log_times_ns) if n is None else n
        if len(log_times_ns) != n or len(publish_times_ns) != n:
            raise BagError(f"{self.path}: {n} messages need {n} log and publish times, got {len(log_times_ns)} and "
                           f"{len(publish_times_ns)}")
        record_bytes = MESSAGE_HEADER_BYTES + payload_bytes
        per_chunk = max(1, self.chunk_bytes // record_bytes)
        log_times = np.asarray(log_times_ns, dtype=np.uint64)
        publish_times = np.asarray(publish_times_ns, dtype=np.uint64)
        for begin in range(0, n, per_chunk):
            end = min(n, begin + per_chunk)
            if self._chunk_bytes_now and self._chunk_bytes_now + (end - begin) * record_bytes > self.chunk_bytes:
                self._flush_chunk()
            build = functools.partial(_fill_records, channel_id, self._sequence[channel_id],
                                      log_times[begin:end], publish_times[begin:end], fill, begin)
            records: Any = _DeferredRecords((end - begin, record_bytes), build, held_bytes * (end - begin) // n)
            if not deferred:
                records = np.empty(records.shape, np.uint8)
                build(records)
            part = self._chunk.setdefault(channel_id, _ChannelPart())
            part.log_times.append(log_times[begin:end])
            part.offsets.append(np.arange(end - begin, dtype=np.uint64) * np.uint64(record_bytes)
                                + np.uint64(part.n_bytes))
            part.pieces.append(records)
            part.n_bytes += records.nbytes
            self._sequence[channel_id] += end - begin
            self._grow_chunk(int(log_times[begin:end].min()), int(log_times[begin:end].max()), records.nbytes)

    def _grow_chunk(self, first_ns: int, last_ns: int, n_bytes: int) -> None:
        """Account for records just added to the chunk; hand it to the pool when it is full."""
        if not self._chunk_bytes_now:
            self._chunk_start_ns, self._chunk_end_ns = first_ns, last_ns
        self._chunk_start_ns = min(self._chunk_start_ns, first_ns)
        self._chunk_end_ns = max(self._chunk_end_ns, last_ns)
        self._chunk_bytes_now += n_bytes
        if self._chunk_bytes_now >= self.chunk_bytes:
            self._flush_chunk()

    def _raise_failed_build(self) -> None:
        if self._failed_build is not None:
            failure, self._failed_build = self._failed_build, None
            raise failure

    def _open_file(self) -> BufferedWriter:
        if self._file is None:
            raise BagError(f"{self.path}: writer is not started")
        return self._file

    def _open_pool(self) -> ThreadPoolExecutor:
        if self._pool is None:
            raise BagError(f"{self.path}: writer is not started")
        return self._pool

    def _sync(self) -> None:
        file = self._open_file()
        file.flush()
        if self.fsync:
            os.fsync(file.fileno())

    def _emit(self, data: bytes | memoryview) -> None:
        self._open_file().write(data)
        self._offset += len(data)

    def _emit_record(self, record: Any) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._emit(data)
        return len(data)

    def _flush_chunk(self) -> None:
        """Hand the chunk being built to the compression pool and write the chunks it has finished, in order. The
        caller waits only while the pool holds more than `compression_threads` chunks of records built already."""
        if not self._chunk:
            return
        parts, self._chunk = self._chunk, {}
        self._chunk_bytes_now = 0
        pieces = [piece for part in parts.values() for piece in part.pieces]
        size = sum(part.n_bytes for part in parts.values())
        owned = size - sum(piece.nbytes - piece.held_bytes for piece in pieces if isinstance(piece, _DeferredRecords))
        future = self._open_pool().submit(_build_and_compress, self.zstd_level, pieces, size, self._buffer)
        self._pending.append(_PendingChunk(future, self._chunk_start_ns, self._chunk_end_ns, size, parts, owned))
        self._owned_bytes_in_flight += owned
        while self._pending and (self._pending[0].future.done()
                                 or self._owned_bytes_in_flight > self.compression_threads * self.chunk_bytes):
            self._write_chunk(self._pending.popleft())

    def _drain_chunks(self) -> None:
        while self._pending:
            self._write_chunk(self._pending.popleft())

    def _write_chunk(self, chunk: _PendingChunk) -> None:
        """Write a chunk the pool has finished, its message indexes, and count its messages; a chunk whose build
        failed is left out (its error kept for the next call)."""
        try:
            compressed = chunk.future.result()
        except Exception as error:  # noqa: BLE001 - any error of a caller's fill; re-raised by the next call
            error.add_note(f"{self.path}: the chunk of {sum(p.n_messages for p in chunk.parts.values())} messages "
                           f"it was in is left out of the file")
            self._failed_build = self._failed_build or error
            return
        finally:
            self._owned_bytes_in_flight -= chunk.owned_bytes
        self._start_ns, self._end_ns = _count_chunk(chunk, self._counts, self._start_ns, self._end_ns)
        start, end, size, parts = chunk.start_ns, chunk.end_ns, chunk.size, chunk.parts
        crc = 0
        chunk_offset = self._offset
        compression = b"zstd"
        body_length = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(compressed)
        self._emit(struct.pack("<BQQQQI", Opcode.CHUNK, body_length, start, end, size, crc)
                   + struct.pack("<I", len(compression)) + compression + struct.pack("<Q", len(compressed)))
        self._emit(compressed)
        chunk_length = self._offset - chunk_offset
        index_offsets: dict[int, int] = {}
        index_start = self._offset
        base = 0
        for channel_id, part in parts.items():
            entries = np.empty((sum(len(t) for t in part.log_times), 2), dtype="<u8")
            entries[:, 0] = np.concatenate(part.log_times)
            entries[:, 1] = np.concatenate(part.offsets) + np.uint64(base)
            base += part.n_bytes
            index_offsets[channel_id] = self._offset
            self._emit(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + entries.nbytes, channel_id, entries.nbytes))
            self._emit(entries.tobytes())
        assert self._chunk_indexes is not None
        self._chunk_indexes.add(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=self._offset - index_start,
                compression=compression.decode(),
                compressed_size=len(compressed),
                uncompressed_size=size,
            )
        )

    def _write_summary(self) -> None:
        summary_start = self._offset
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Sequence[Any] | _SpilledRecords) -> None:
            if not records:
                return
            begin = builder.count
            if isinstance(records, _SpilledRecords):
                builder.write(records.read())
            else:
                for record in records:
                    record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                         group_length=builder.count - begin))

        assert self._chunk_indexes is not None

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=self._metadata_count,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_ns or 0,
            message_end_time=self._end_ns,
            channel_message_counts=dict(self._counts),
        )])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._emit(summary)
        self._emit_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                 summary_crc=crc))
        self._emit(MCAP_MAGIC)
