"""Fast reading of MCAP bag directories into numpy blocks (no ROS import).

`read_bag(path)` returns one McapFile per .mcap file (metadata.yaml's relative_file_paths, else every *.mcap
of the directory, or the one file given). Messages come as `MessageBlock`s: an [n, size] uint8 view of
equal-size CDR payloads of one topic that lie back to back in a chunk, plus their log times. Our writer puts a
chunk's messages channel by channel, so a whole episode batch is a handful of blocks; any other MCAP file reads
correctly too, just in smaller blocks.

`stream_mcap(path, consume)` reads a file chunk by chunk instead: each chunk is decompressed and handed to
`consume` on a worker thread and dropped when it returns, so decoding overlaps decompression and the decompressed
file is never held whole (read_episodes uses it); channels a caller skips are not handed over, and chunks that
hold nothing else are not decompressed.

Damage: a file whose footer, summary or a chunk is damaged (truncated by a crash, bytes flipped) raises
BagCorruptError naming the file and the damage. With salvage=True the file is instead scanned record by record
from the start and everything before the first damaged record is returned (McapFile.damage says what stopped
the scan); a caller keeps only the episodes that are complete in it.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, ChunkIndex, Footer, Header, Metadata, Schema, Statistics

from aope_sim_node.recording.bag_writer import (
    CHUNK_CRC_FRAME,
    CHUNK_CRC_MAGIC,
    CRC_FRAME_LIBRARIES,
    MCAP_MAGIC,
    MESSAGE_HEADER_BYTES,
)
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.rosbag2_metadata import BAG_METADATA_FILE

__all__ = ["BagCorruptError", "ChannelFilter", "ChunkBlocks", "McapFile", "MessageBlock", "bag_files", "read_bag",
           "read_mcap", "stream_mcap"]

_RECORD_PREFIX = struct.Struct("<BQ")
_YAML_LOADER = getattr(yaml, "CBaseLoader", yaml.BaseLoader)
"""Only metadata.yaml's file names are read: plain strings, no type resolution needed."""
_FOOTER_BYTES = 9 + 20 + len(MCAP_MAGIC)


class BagCorruptError(BagError):
    """A truncated or damaged .mcap file; the message names the file, the offset and the problem."""


@dataclass(frozen=True)
class MessageBlock:
    """n messages of one topic with equal-size payloads (views into a decompressed chunk)."""

    log_times: np.ndarray
    """uint64 [n] ns"""
    payloads: np.ndarray
    """uint8 [n, size] CDR payloads"""
    first_row: int | None = None
    """position of the block's first message among all messages of its channel in the file, in file order (known
    from the message indexes; None in a salvage read)"""


@dataclass
class McapFile:
    """Everything read from one .mcap file."""

    path: Path
    profile: str
    library: str = ""
    """the Header's library (the writer that made the file)"""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    blocks: dict[int, list[MessageBlock]] = field(default_factory=dict)
    """per channel id, in file order"""
    indexed_counts: dict[int, int] = field(default_factory=dict)
    """messages per channel id according to the message indexes (empty in a salvage read), known before any chunk
    is decompressed"""
    statistics: Statistics | None = None
    damage: str | None = None
    """salvage only: what stopped the scan (None when the file was read whole)."""

    def topic_type(self, channel_id: int) -> str:
        schema = self.schemas.get(self.channels[channel_id].schema_id)
        return schema.name if schema is not None else ""

    def channel_ids(self, topic: str) -> list[int]:
        return [c.id for c in self.channels.values() if c.topic == topic]

    def topic_blocks(self, topic: str) -> list[MessageBlock]:
        return [block for channel_id in self.channel_ids(topic) for block in self.blocks.get(channel_id, [])]

    def message_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for channel_id, channel in self.channels.items():
            n = sum(len(block.log_times) for block in self.blocks.get(channel_id, []))
            counts[channel.topic] = counts.get(channel.topic, 0) + n
        return counts

    def messages(self, topic: str) -> Iterator[tuple[int, bytes]]:
        """(log_time ns, CDR bytes) one by one, in file order (for generic decoding)."""
        for block in self.topic_blocks(topic):
            for log_time, payload in zip(block.log_times.tolist(), block.payloads):
                yield log_time, payload.tobytes()


ChunkBlocks = list[tuple[int, MessageBlock]]
"""One chunk's messages: (channel id, block) in file order."""
ChunkResult = TypeVar("ChunkResult")
ChannelFilter = Callable[["McapFile", int], bool]
"""(file, channel id) → whether to skip the channel's messages."""


def bag_files(path: str | Path) -> list[Path]:
    """The .mcap files of a bag: metadata.yaml's relative_file_paths, else *.mcap sorted, or the file itself."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such bag directory or .mcap file")
    metadata_path = path / BAG_METADATA_FILE
    if metadata_path.is_file():
        try:
            info = yaml.load(metadata_path.read_text(), Loader=_YAML_LOADER)["rosbag2_bagfile_information"]
            files = [path / name for name in info["relative_file_paths"]]
        except (yaml.YAMLError, KeyError, TypeError) as error:
            raise BagCorruptError(f"{metadata_path}: not a rosbag2 metadata file ({error})") from None
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise BagCorruptError(f"{metadata_path}: lists files that do not exist: {', '.join(missing)}")
        return files
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no metadata.yaml and no .mcap file")
    return files


def read_bag(path: str | Path, *, salvage: bool = False, threads: int = 2) -> list[McapFile]:
    """Read every file of a bag (see bag_files)."""
    return [read_mcap(file, salvage=salvage, threads=threads) for file in bag_files(path)]


def read_mcap(path: str | Path, *, salvage: bool = False, threads: int = 2) -> McapFile:
    """Read one .mcap file through its summary and indexes (or, with salvage=True, record by record), keeping
    every decompressed chunk: McapFile.blocks are views into them."""
    result, chunks = stream_mcap(path, lambda _file, blocks: blocks, salvage=salvage, threads=threads)
    for blocks in chunks:
        for channel_id, block in blocks:
            result.blocks.setdefault(channel_id, []).append(block)
    return result


def stream_mcap(path: str | Path, consume: Callable[[McapFile, ChunkBlocks], ChunkResult], *, salvage: bool = False,
                threads: int = 2, skip: ChannelFilter | None = None) -> tuple[McapFile, list[ChunkResult]]:
    """Read one .mcap file chunk by chunk: consume(file, blocks) runs once per chunk, on `threads` worker threads
    (with salvage=True on the calling thread, up to the damage); the blocks are views into the decompressed chunk,
    which is dropped when consume returns, so consume copies what it keeps. Returns the file (schemas, channels,
    metadata and attachments, no blocks) and consume's results in file order. Errors raised by consume pass through
    unchanged, also when salvaging.

    Channels for which skip(file, channel id) is true are left out of the blocks; a chunk that holds nothing else
    is not even decompressed (not so when salvaging, where the chunk's content is only known once decompressed).
    Their message counts stay in McapFile.indexed_counts."""
    path = Path(path)
    try:
        data = memoryview(path.read_bytes())
    except OSError as error:
        raise BagError(f"{path}: cannot read: {error}") from None
    if bytes(data[: len(MCAP_MAGIC)]) != MCAP_MAGIC:
        raise BagCorruptError(f"{path}: not an MCAP file (bad magic {bytes(data[:8])!r})")
    if salvage:
        return _scan(path, data, consume, skip)
    try:
        return _read_indexed(path, data, threads, consume, skip)
    except BagCorruptError as error:
        raise BagCorruptError(f"{error}; scripts/inspect_bag.sh --salvage (salvage=True in Python) keeps the "
                              "complete episodes before the damage") from None


# --- indexed reading --------------------------------------------------------------------------------------------


def _record(path: Path, data: memoryview, offset: int, expected: Opcode | None = None) -> tuple[int, memoryview]:
    """(opcode, body) of the record at offset, checking that it lies inside the file."""
    if offset + 9 > len(data):
        raise BagCorruptError(f"{path}: truncated at byte {offset}: no room for a record header")
    opcode, length = _RECORD_PREFIX.unpack_from(data, offset)
    if offset + 9 + length > len(data):
        raise BagCorruptError(
            f"{path}: truncated at byte {offset}: "
            f"{Opcode(opcode).name if opcode in Opcode._value2member_map_ else opcode}"
            f" record of {length} bytes runs past the end of the file ({len(data)} bytes)"
        )
    if expected is not None and opcode != expected:
        raise BagCorruptError(f"{path}: byte {offset}: expected a {expected.name} record, found opcode {opcode:#x}")
    return opcode, data[offset + 9 : offset + 9 + length]


def _parse(record_type: Any, body: memoryview) -> Any:
    """An mcap.records record from its body bytes."""
    return record_type.read(ReadDataStream(BytesIO(body)))


_KEPT_RECORDS = {
    Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata, Opcode.ATTACHMENT: Attachment,
}
"""The records both readers file into the result as they find them."""


def _keep(result: McapFile, record: Schema | Channel | Metadata | Attachment) -> None:
    """File a schema, channel, metadata or attachment record into the file's result (indexed and salvage reads)."""
    if isinstance(record, Schema):
        result.schemas[record.id] = record
    elif isinstance(record, Channel):
        result.channels[record.id] = record
    elif isinstance(record, Metadata):
        result.metadata[record.name] = record.metadata
    else:
        result.attachments[record.name] = record.data


def _read_indexed(path: Path, data: memoryview, threads: int, consume: Callable[[McapFile, ChunkBlocks], ChunkResult],
                  skip: ChannelFilter | None) -> tuple[McapFile, list[ChunkResult]]:
    size = len(data)
    if size < len(MCAP_MAGIC) * 2 + _FOOTER_BYTES or bytes(data[-len(MCAP_MAGIC) :]) != MCAP_MAGIC:
        raise BagCorruptError(f"{path}: truncated: no MCAP footer at the end of the file ({size} bytes)")
    footer: Footer = _parse(Footer, _record(path, data, size - _FOOTER_BYTES, Opcode.FOOTER)[1])
    if footer.summary_start == 0 or footer.summary_start >= size:
        raise BagCorruptError(f"{path}: footer has no usable summary (summary_start {footer.summary_start})")
    if footer.summary_crc:
        crc = zlib.crc32(data[footer.summary_start : size - _FOOTER_BYTES + 9 + 8 + 8])
        if crc != footer.summary_crc:
            raise BagCorruptError(f"{path}: summary CRC mismatch ({crc:#x} != {footer.summary_crc:#x})")
    _, header_body = _record(path, data, len(MCAP_MAGIC), Opcode.HEADER)
    header: Header = _parse(Header, header_body)
    result = McapFile(path=path, profile=header.profile, library=header.library)
    chunk_indexes: list[ChunkIndex] = []
    metadata_offsets: list[int] = []
    attachment_offsets: list[int] = []
    offset = footer.summary_start
    end = footer.summary_offset_start or (size - _FOOTER_BYTES)
    while offset < end:
        opcode, body = _record(path, data, offset)
        offset += 9 + len(body)
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            _keep(result, _parse(_KEPT_RECORDS[opcode], body))
        elif opcode == Opcode.STATISTICS:
            result.statistics = _parse(Statistics, body)
        elif opcode == Opcode.CHUNK_INDEX:
            chunk_indexes.append(_parse(ChunkIndex, body))
        elif opcode == Opcode.METADATA_INDEX:
            metadata_offsets.append(struct.unpack_from("<Q", body)[0])
        elif opcode == Opcode.ATTACHMENT_INDEX:
            attachment_offsets.append(struct.unpack_from("<Q", body)[0])
    for opcode, record_offsets in ((Opcode.METADATA, metadata_offsets), (Opcode.ATTACHMENT, attachment_offsets)):
        for record_offset in record_offsets:
            _keep(result, _parse(_KEPT_RECORDS[opcode], _record(path, data, record_offset, opcode)[1]))

    # every chunk's message index entries, and where its messages of each channel start in the channel's file order
    chunk_indexes.sort(key=lambda index: index.chunk_start_offset)
    chunk_entries: list[list[tuple[int, np.ndarray, int]]] = []
    for index in chunk_indexes:
        entries_of_chunk = []
        for channel_id, index_offset in index.message_index_offsets.items():
            _, body = _record(path, data, index_offset, Opcode.MESSAGE_INDEX)
            entries = np.frombuffer(body, dtype="<u8", offset=6, count=(len(body) - 6) // 16 * 2).reshape(-1, 2)
            first_row = result.indexed_counts.get(channel_id, 0)
            result.indexed_counts[channel_id] = first_row + len(entries)
            if skip is None or not skip(result, channel_id):
                entries_of_chunk.append((channel_id, entries, first_row))
        chunk_entries.append(entries_of_chunk)
    read = [i for i, entries_of_chunk in enumerate(chunk_entries) if entries_of_chunk or skip is None]

    def load(index: ChunkIndex, entries_of_chunk: list[tuple[int, np.ndarray, int]]) -> ChunkResult:
        records = _decompress_chunk(path, data, index.chunk_start_offset, result.library)
        blocks: ChunkBlocks = []
        for channel_id, entries, first_row in entries_of_chunk:
            blocks.extend((channel_id, block)
                          for block in _blocks(path, records, entries[:, 0], entries[:, 1], first_row))
        return consume(result, blocks)

    with ThreadPoolExecutor(max(1, threads)) as pool:
        return result, list(pool.map(load, [chunk_indexes[i] for i in read], [chunk_entries[i] for i in read]))


def _decompress_chunk(path: Path, data: memoryview, offset: int, library: str) -> np.ndarray:
    """The records of the chunk at offset, checked against the CRC frame of its compressed data (required in the
    files of CRC_FRAME_LIBRARIES) or the chunk's CRC-32 of its records (when not 0)."""
    _, body = _record(path, data, offset, Opcode.CHUNK)
    start, end, uncompressed_size, crc, compression_length = struct.unpack_from("<QQQII", body)
    compression = bytes(body[32 : 32 + compression_length]).decode()
    (records_length,) = struct.unpack_from("<Q", body, 32 + compression_length)
    payload_start = 32 + compression_length + 8
    compressed = body[payload_start : payload_start + records_length]
    if compression == "zstd" and len(compressed) >= CHUNK_CRC_FRAME.size:
        magic, content_size, compressed_crc = CHUNK_CRC_FRAME.unpack_from(compressed,
                                                                          len(compressed) - CHUNK_CRC_FRAME.size)
        if magic == CHUNK_CRC_MAGIC and content_size == 4:
            compressed = compressed[: -CHUNK_CRC_FRAME.size]
            if zlib.crc32(compressed) != compressed_crc:
                raise BagCorruptError(f"{path}: chunk at byte {offset}: CRC mismatch of its compressed data")
        elif library in CRC_FRAME_LIBRARIES:
            raise BagCorruptError(f"{path}: chunk at byte {offset}: the CRC frame at the end of its compressed data "
                                  f"is damaged or missing (every {library} chunk has one)")
    try:
        if compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(compressed, max_output_size=uncompressed_size)
        elif compression == "":
            records = bytes(compressed)
        else:
            raise BagCorruptError(f"{path}: chunk at byte {offset}: unsupported compression {compression!r}")
    except zstandard.ZstdError as error:
        raise BagCorruptError(f"{path}: chunk at byte {offset}: cannot decompress ({error})") from None
    if len(records) != uncompressed_size:
        raise BagCorruptError(f"{path}: chunk at byte {offset}: {len(records)} bytes, expected {uncompressed_size}")
    if crc and zlib.crc32(records) != crc:
        raise BagCorruptError(f"{path}: chunk at byte {offset}: CRC mismatch")
    return np.frombuffer(records, dtype=np.uint8)


def _blocks(path: Path, records: np.ndarray, log_times: np.ndarray, offsets: np.ndarray,
            first_row: int | None = None) -> list[MessageBlock]:
    """Split one channel's messages of a chunk into runs of back-to-back records of equal size (first_row: the
    channel position of the chunk's first message of the channel, when known)."""
    if len(offsets) == 0:
        return []
    offsets = offsets.astype(np.int64)
    if np.any(offsets[1:] < offsets[:-1]):
        order = np.argsort(offsets, kind="stable")
        offsets, log_times = offsets[order], log_times[order]
    rows = _one_run(records, offsets)
    if rows is not None:
        return [MessageBlock(log_times=log_times, payloads=rows[:, MESSAGE_HEADER_BYTES:], first_row=first_row)]
    if offsets[-1] + MESSAGE_HEADER_BYTES > len(records):
        raise BagCorruptError(f"{path}: message index points past the end of its chunk")
    length_bytes = records[offsets[:, None] + np.arange(1, 9)]
    lengths = length_bytes.view("<u8").reshape(-1).astype(np.int64)
    record_sizes = lengths + 9
    if np.any(records[offsets] != Opcode.MESSAGE) or np.any(offsets + record_sizes > len(records)):
        raise BagCorruptError(f"{path}: message index does not point at message records inside its chunk")
    breaks = np.flatnonzero((np.diff(offsets) != record_sizes[:-1]) | (np.diff(record_sizes) != 0)) + 1
    blocks = []
    for begin, end in zip(np.concatenate([[0], breaks]).tolist(), np.concatenate([breaks, [len(offsets)]]).tolist()):
        record_size = int(record_sizes[begin])
        first = int(offsets[begin])
        rows = records[first : first + (end - begin) * record_size].reshape(end - begin, record_size)
        blocks.append(MessageBlock(log_times=log_times[begin:end], payloads=rows[:, MESSAGE_HEADER_BYTES:],
                                   first_row=None if first_row is None else first_row + begin))
    return blocks


def _one_run(records: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """The messages at the sorted offsets as [n, record size] rows when they are one run of back-to-back message
    records of equal size (how our writer lays out a chunk), else None. Checks each row's opcode and length through
    a strided view instead of gathering the header bytes."""
    first, n = int(offsets[0]), len(offsets)
    if first + 9 > len(records):
        return None
    size = 9 + int.from_bytes(records[first + 1 : first + 9].tobytes(), "little")
    if size < MESSAGE_HEADER_BYTES or first + n * size > len(records) or np.any(np.diff(offsets) != size):
        return None
    rows = records[first : first + n * size].reshape(n, size)
    if np.any(rows[:, 0] != Opcode.MESSAGE) or np.any(rows[:, 1:9] != rows[0, 1:9]):
        return None
    return rows


# --- salvage: record-by-record scan ------------------------------------------------------------------------------


def _scan(path: Path, data: memoryview, consume: Callable[[McapFile, ChunkBlocks], ChunkResult],
          skip: ChannelFilter | None) -> tuple[McapFile, list[ChunkResult]]:
    result = McapFile(path=path, profile="")
    results: list[ChunkResult] = []
    offset = len(MCAP_MAGIC)
    while True:
        blocks = None
        try:
            opcode, body = _record(path, data, offset)
            if opcode == Opcode.HEADER:
                header = _parse(Header, body)
                result.profile, result.library = header.profile, header.library
            elif opcode in _KEPT_RECORDS:
                _keep(result, _parse(_KEPT_RECORDS[opcode], body))
            elif opcode == Opcode.CHUNK:
                blocks = [(channel_id, block) for channel_id, block
                          in _scan_chunk(path, result, _decompress_chunk(path, data, offset, result.library))
                          if skip is None or not skip(result, channel_id)]
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return result, results
        except BagCorruptError as error:
            result.damage = str(error)
            return result, results
        except Exception as error:  # any undecodable record is damage: stop there, keep what came before
            result.damage = f"{path}: byte {offset}: undecodable record ({error})"
            return result, results
        if blocks is not None:
            results.append(consume(result, blocks))
        offset += 9 + len(body)


def _scan_chunk(path: Path, result: McapFile, records: np.ndarray) -> ChunkBlocks:
    """Locate the messages of a decompressed chunk without its message indexes (filing the schemas and channels
    found in it)."""
    raw = records.tobytes()
    per_channel: dict[int, tuple[list[int], list[int]]] = {}
    offset = 0
    while offset < len(raw):
        opcode, length = _RECORD_PREFIX.unpack_from(raw, offset)
        if offset + 9 + length > len(raw):
            raise BagCorruptError(f"{path}: record inside a chunk runs past the chunk's end")
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time = struct.unpack_from("<HIQ", raw, offset + 9)
            times, offsets = per_channel.setdefault(channel_id, ([], []))
            times.append(log_time)
            offsets.append(offset)
        elif opcode == Opcode.SCHEMA:
            schema = _parse(Schema, memoryview(raw)[offset + 9 : offset + 9 + length])
            result.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = _parse(Channel, memoryview(raw)[offset + 9 : offset + 9 + length])
            result.channels[channel.id] = channel
        offset += 9 + length
    return [(channel_id, block) for channel_id, (times, offsets) in per_channel.items()
            for block in _blocks(path, records, np.asarray(times, np.uint64), np.asarray(offsets, np.uint64))]
