"""Blocks of AOPE wire messages as numpy arrays: CDR encoding and decoding of fixed layouts (no ROS import).

Every AOPE message is a std_msgs/msg/Float64MultiArray (aope_interfaces_py.codec). Messages of one kind, agent and
policy share a layout — the same dims — and differ only in their float64 data. Their CDR bytes are therefore a
constant prefix (encapsulation header, layout, data length, padding) followed by the data, so n messages are
encoded as one [n, size] uint8 array (numpy for small blocks, BlockEncoder and the C++ core for the collector's
large ones) and decoded by slicing the data columns out of it. The layout always comes from the codec
(`codec.layout_of` of a real message), and decoding checks one message per layout with the codec's own
validation, so these blocks never drift from the wire format.

CDR (little endian, XCDR1 as rmw_fastrtps writes it): 4-byte encapsulation header, then uint32 dim count; per dim
a uint32 string length (with the NUL), the label, NUL, padding to 4, uint32 size, uint32 stride; uint32
data_offset; uint32 data length; padding to 8; the float64 values. Alignment counts from after the encapsulation
header. Fast CDR leaves padding bytes uninitialised, so decoding ignores them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cached_property
from types import SimpleNamespace
from typing import Any

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.agents import CLOCK_PERIOD_TICKS, N_RESET_DECISIONS, AgentId, tick_to_ns
from aope_interfaces_py.codec import CDR_LE_HEADER
from aope_sim_node.sim import compiled

__all__ = [
    "CLOCK_MESSAGE_BYTES",
    "ArrayLayout",
    "BlockEncoder",
    "DecisionStamper",
    "DecodedGroup",
    "LayoutCache",
    "StampedMessages",
    "WireBlockError",
    "clock_ticks",
    "decision_tick",
    "decision_ticks",
    "decode_block",
    "encode_clocks",
    "encode_block",
    "encode_into",
    "episode_clock_ticks",
    "layout_for",
    "parse_layout",
    "stamps_ns",
]

CLOCK_MESSAGE_BYTES = 12
"""rosgraph_msgs/msg/Clock in CDR: encapsulation header, int32 sec, uint32 nanosec."""
_U32 = struct.Struct("<I")


class WireBlockError(codec.CodecError):
    """CDR bytes that are not a Float64MultiArray; the message names the byte offset and the problem."""


@dataclass(frozen=True)
class ArrayLayout:
    """One Float64MultiArray layout and the CDR bytes in front of its data."""

    dims: tuple[tuple[str, int, int], ...]
    """(label, size, stride) per dim"""
    data_offset: int
    n_values: int
    prefix: bytes
    """CDR bytes before the first float64 (padding written as 0)"""
    significant: np.ndarray
    """indices of the prefix bytes that are not padding"""

    @cached_property
    def prefix_words(self) -> tuple[np.ndarray, np.ndarray]:
        """(prefix, mask) as little-endian uint32 words, the mask 0 on padding bytes: the prefix is a multiple of 4
        bytes long, so n prefixes compare as n × len/4 masked words."""
        mask = np.zeros(len(self.prefix), np.uint8)
        mask[self.significant] = 0xFF
        return np.frombuffer(self.prefix, "<u4") & mask.view("<u4"), mask.view("<u4")

    @property
    def message_bytes(self) -> int:
        return len(self.prefix) + 8 * self.n_values

    def columns(self, label: str) -> slice:
        """The data columns of the numeric field `label`."""
        for name, size, stride in self.dims:
            if name == label and size > 0:
                return slice(stride, stride + size)
        raise codec.CodecError(f"layout has no numeric field {label!r}: fields are {[d[0] for d in self.dims]}")

    def value_offset(self, label: str) -> int:
        """Byte offset in the CDR message of the first float64 of the numeric field `label`."""
        return len(self.prefix) + 8 * self.columns(label).start

    def text(self, key: str) -> str:
        """The value of the zero-size text field 'key=value'."""
        for name, size, _ in self.dims:
            field_key, equals, value = name.partition("=")
            if equals and field_key == key and size == 0:
                return value
        raise codec.CodecError(f"layout has no text field {key!r}=: fields are {[d[0] for d in self.dims]}")

    def ros_message(self, values: np.ndarray) -> Any:
        """A duck-typed Float64MultiArray (attributes only) for the codec's decoder, without rclpy."""
        dims = [SimpleNamespace(label=label, size=size, stride=stride) for label, size, stride in self.dims]
        return SimpleNamespace(layout=SimpleNamespace(dim=dims, data_offset=self.data_offset),
                               data=np.ascontiguousarray(values, dtype=np.float64))


def _build_layout(dims: tuple[tuple[str, int, int], ...], data_offset: int, n_values: int) -> ArrayLayout:
    out = bytearray(CDR_LE_HEADER)
    significant = list(range(4))

    def put(data: bytes) -> None:
        significant.extend(range(len(out), len(out) + len(data)))
        out.extend(data)

    def align(n: int) -> None:
        out.extend(b"\x00" * (-(len(out) - 4) % n))

    put(_U32.pack(len(dims)))
    for label, size, stride in dims:
        encoded = label.encode()
        put(_U32.pack(len(encoded) + 1) + encoded + b"\x00")
        align(4)
        put(struct.pack("<II", size, stride))
    put(_U32.pack(data_offset))
    put(_U32.pack(n_values))
    if n_values:
        align(8)
    return ArrayLayout(dims, data_offset, n_values, bytes(out), np.asarray(significant, dtype=np.int64))


_layouts: dict[tuple[tuple[str, int, int], ...], ArrayLayout] = {}


def layout_for(message: Any) -> ArrayLayout:
    """The layout of a codec wire message (e.g. a prototype of each (kind, agent, policy) combination)."""
    dims = codec.layout_of(message)
    layout = _layouts.get(dims)
    if layout is None:
        layout = _build_layout(dims, 0, sum(size for _, size, _ in dims))
        _layouts[dims] = layout
    return layout


def _numeric_fields(layout: ArrayLayout, columns: dict[str, Any]) -> list[str]:
    numeric = [name for name, size, _ in layout.dims if size > 0 and name != "wire_version"]
    unknown = set(columns) - set(numeric)
    missing = [name for name in numeric if name not in columns]
    if unknown or missing:
        raise codec.CodecError(f"layout fields are {numeric}; missing {missing}, unknown {sorted(unknown)}")
    return numeric


def encode_into(layout: ArrayLayout, out: np.ndarray, columns: dict[str, Any], begin: int = 0) -> None:
    """Write the CDR bytes of messages begin … begin+len(out)−1 into `out` ([m, message_bytes] uint8, e.g. a
    view of the bag writer's records): every numeric field of the layout comes from `columns`, a scalar or an
    array with one row per message (rows taken from `begin`). Raises CodecError for a missing or unknown field or a
    non-finite value."""
    m = len(out)
    if out.shape[1:] != (layout.message_bytes,):
        raise codec.CodecError(f"encode_into: layout needs rows of {layout.message_bytes} bytes, got {out.shape}")
    prefix = len(layout.prefix)
    out[:, :prefix] = np.frombuffer(layout.prefix, dtype=np.uint8)
    values = out[:, prefix:].view("<f8")
    values[:, layout.columns("wire_version")] = codec.WIRE_VERSION
    for name in _numeric_fields(layout, columns):
        source = columns[name]
        part = layout.columns(name)
        if np.ndim(source) == 0:
            values[:, part] = source
        else:
            values[:, part] = np.asarray(source)[begin : begin + m].reshape(m, -1)
    if not np.isfinite(values).all():
        row, column = np.argwhere(~np.isfinite(values))[0]
        raise _non_finite(layout, begin + row, column, values[row, column])


def _non_finite(layout: ArrayLayout, message: int, column: int, value: float) -> codec.NonFiniteError:
    label = next(name for name, size, stride in layout.dims if stride <= column < stride + size)
    return codec.NonFiniteError(f"message {message}, field {label!r}: {float(value)!r} is not finite")


class BlockEncoder:
    """Encodes messages of one layout whose numeric fields come from columns (as for encode_into), in any row order
    and on any thread: the C++ core copies each message's values from the column arrays into the output rows with
    the GIL released, checking that they are finite as it copies. Bytes equal encode_into's.

    The column arrays are converted to float64 once, here; the encoder keeps them, so they must not change while
    it is in use."""

    def __init__(self, layout: ArrayLayout, columns: dict[str, Any]) -> None:
        self.layout = layout
        arrays = {name: source for name, source in columns.items() if np.ndim(source) > 0}
        template = np.empty((1, layout.message_bytes), np.uint8)
        # prefix, wire version and the constant fields; checks the field names and the constants' finiteness
        encode_into(layout, template, {name: 0.0 if name in arrays else source for name, source in columns.items()})
        self._template = template.tobytes()
        self._fields: list[tuple[int, np.ndarray]] = []
        for name, source in arrays.items():
            values = np.ascontiguousarray(source, dtype=np.float64)
            values = values.reshape(len(values), -1)
            part = layout.columns(name)
            if values.shape[1] != part.stop - part.start:
                raise codec.CodecError(f"field {name!r}: the layout has {part.stop - part.start} values per message, "
                                       f"the column {values.shape[1]}")
            self._fields.append((layout.value_offset(name), values))

    def fill(self, rows: np.ndarray, out: np.ndarray) -> None:
        """Write the CDR bytes of the messages of column rows `rows` into out ([len(rows), message_bytes] uint8,
        e.g. a view of the bag writer's records). NonFiniteError names the column row and the field."""
        rows = np.asarray(rows, dtype=np.int64)
        found = compiled.fill_float64_payloads(out, self._template, self._fields, rows)
        if found is not None:
            message, offset = found
            value = out[message, offset : offset + 8].view("<f8")[0]
            raise _non_finite(self.layout, int(rows[message]), (offset - len(self.layout.prefix)) // 8, value)


def encode_block(layout: ArrayLayout, columns: dict[str, Any], n: int) -> np.ndarray:
    """CDR bytes of n messages of one layout as an [n, message_bytes] uint8 array (see encode_into)."""
    out = np.empty((n, layout.message_bytes), dtype=np.uint8)
    encode_into(layout, out, columns)
    return out


def parse_layout(payload: np.ndarray | bytes) -> ArrayLayout:
    """The layout of one Float64MultiArray's CDR bytes (WireBlockError when they are not one)."""
    raw = payload.tobytes() if isinstance(payload, np.ndarray) else bytes(payload)
    position = 4

    def u32() -> int:
        nonlocal position
        position += -(position - 4) % 4
        if position + 4 > len(raw):
            raise WireBlockError(f"Float64MultiArray CDR of {len(raw)} bytes ends inside the layout (byte {position})")
        (value,) = _U32.unpack_from(raw, position)
        position += 4
        return value

    if raw[:2] != CDR_LE_HEADER[:2]:
        raise WireBlockError(f"not little-endian CDR: encapsulation header {raw[:4].hex()}")
    dims = []
    for _ in range(u32()):
        length = u32()
        if length == 0 or position + length > len(raw):
            raise WireBlockError(f"Float64MultiArray CDR: bad label length {length} at byte {position - 4}")
        try:
            label = raw[position : position + length - 1].decode()
        except UnicodeDecodeError:
            raise WireBlockError(f"Float64MultiArray CDR: label at byte {position} is not UTF-8") from None
        position += length
        size, stride = u32(), u32()
        dims.append((label, size, stride))
    data_offset = u32()
    n_values = u32()
    layout = _build_layout(tuple(dims), data_offset, n_values)
    if layout.message_bytes != len(raw):
        raise WireBlockError(f"Float64MultiArray CDR of {len(raw)} bytes; its layout and {n_values} values need "
                             f"{layout.message_bytes}")
    return layout


class LayoutCache:
    """Recognises the layout of single messages fast (the recorder's path): per message length, the layouts seen so
    far, each checked by comparing its prefix bytes under a padding mask as one integer — a few µs instead of the
    tens of µs of a parse."""

    MAX_LAYOUTS = 4096
    """layouts kept before starting over (ever-changing labels, e.g. many policy ids)"""

    def __init__(self) -> None:
        self._known: dict[int, list[tuple[int, int, int, ArrayLayout]]] = {}
        self._count = 0
        self.validated: set[bytes] = set()
        """prefixes of the layouts one message of which the codec validated (decode_block checks one per layout)"""

    def validate(self, layout: ArrayLayout, values: np.ndarray) -> Any | None:
        """Decode and validate one message of `layout` (values: its float64 data) with the codec, the first time
        the layout is met: the decoded message then, None afterwards. Raises codec.CodecError."""
        if layout.prefix in self.validated:
            return None
        first = codec.decode_any(layout.ros_message(values))
        self.validated.add(layout.prefix)
        return first

    def layout(self, data: bytes) -> ArrayLayout:
        for size, mask, expected, layout in self._known.get(len(data), ()):
            if int.from_bytes(data[:size], "little") & mask == expected:
                return layout
        layout = parse_layout(data)
        size = len(layout.prefix)
        mask_bytes = np.zeros(size, np.uint8)
        mask_bytes[layout.significant] = 0xFF
        mask = int.from_bytes(mask_bytes.tobytes(), "little")
        if self._count >= self.MAX_LAYOUTS:  # ever-changing labels (e.g. many policy ids): start over
            self._known.clear()
            self.validated.clear()
            self._count = 0
        self._known.setdefault(len(data), []).append(
            (size, mask, int.from_bytes(layout.prefix, "little") & mask, layout))
        self._count += 1
        return layout


@dataclass(frozen=True)
class DecodedGroup:
    """Messages of one block that share a layout."""

    layout: ArrayLayout
    rows: np.ndarray
    """indices into the block"""
    values: np.ndarray
    """float64 [len(rows), n_values] (often a view of the block: copy what you keep)"""
    first: Any | None
    """the first message decoded and validated by aope_interfaces_py.codec; None when decode_block's `layouts`
    had seen a message of this layout validated before"""


def decode_block(payloads: np.ndarray, layouts: LayoutCache | None = None) -> list[DecodedGroup]:
    """Split equal-size CDR payloads [n, size] by layout; each group's values are a (strided, possibly unaligned)
    float64 view of the payloads when the whole block shares one layout, which is the usual case — no copy.

    The first message of each group is decoded and validated by the codec; the wire version is checked for every
    message. Finiteness is the writers' duty (the codec refuses NaN when encoding), so it is not re-checked here.
    Raises codec.CodecError for another wire version or a malformed layout. `layouts` recognises layouts seen
    before without parsing them again, and validates one message per layout only (the recorder's many small
    blocks).
    """
    groups = []
    remaining = np.arange(len(payloads))
    candidates = payloads
    while len(candidates):
        layout = parse_layout(candidates[0]) if layouts is None else layouts.layout(candidates[0].tobytes())
        prefix, mask = layout.prefix_words
        same = np.all((candidates[:, : len(layout.prefix)].view("<u4") & mask) == prefix, axis=1)
        if same.all():
            rows, members = remaining, candidates
        else:
            rows, members = remaining[same], candidates[same]
        values = members[:, len(layout.prefix) :].view("<f8")
        if layouts is None:
            first = codec.decode_any(layout.ros_message(values[0]))
        else:
            first = layouts.validate(layout, values[0])
        readable = np.isin(values[:, 0], codec.READABLE_WIRE_VERSIONS)
        if not readable.all():  # request, action and applied kept their layout through every readable version
            bad = values[~readable, 0][0]
            raise codec.CodecError(f"wire-format version {bad:g} is not supported: this build reads versions "
                                   f"{', '.join(map(str, codec.READABLE_WIRE_VERSIONS))}")
        groups.append(DecodedGroup(layout, rows, values, first))
        remaining = remaining[~same]
        candidates = candidates[~same]
    return groups


# --- sim time: the stamp rule and the /clock schedule --------------------------------------------------------------


def decision_tick(agent: int, k: int, frame: int) -> int:
    """decision_ticks for one decision."""
    return 0 if agent == AgentId.FR and k < N_RESET_DECISIONS else frame


def decision_ticks(agents: np.ndarray, ks: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """The physical sim tick at which each decision is asked and answered: its frame, except the four reset
    decisions of FR (k 0..3, frames 0..3) which happen while the physical time is still 0 (§1)."""
    ticks = np.asarray(frames, dtype=np.int64).copy()
    ticks[(np.asarray(agents) == AgentId.FR) & (np.asarray(ks) < N_RESET_DECISIONS)] = 0
    return ticks


@dataclass(frozen=True)
class StampedMessages:
    """What DecisionStamper.stamp gives for a list of messages (n of them)."""

    ticks: np.ndarray
    """int64 [n] the decision's sim tick, −1 for a message not stamped"""
    unstamped: list[int]
    """the messages that are not a request, answer or applied decision of this wire version, left to the caller"""
    blocks: list[tuple[np.ndarray, np.ndarray]]
    """(payloads uint8 [c, size], their indices into the messages) per message size, in order of appearance"""
    uid_runs: list[tuple[tuple[int, int, int], int]]
    """((run, episode, seed), count) per run of consecutive stamped messages of one episode"""


class DecisionStamper:
    """decision_ticks for the recorder, message by message, in the compiled core (GIL released): each request,
    answer and applied decision gets its episode uid and its decision's tick — an answer the tick of its request,
    pending or recently applied (a standalone recorder may take the simulator's decision_applied before the agent's
    answer; −1 for an answer to a request it never saw) — and each list of messages comes back as
    one uint8 block per message size. Layouts are learnt through a LayoutCache: the first message of each is
    validated by the codec. One thread at a time (the recorder's): the core keeps the pending requests."""

    _KINDS = {"decision_request": 0, "action": 1, "decision_applied": 2}
    """the message kinds stamped, and the core's code of each"""

    def __init__(self, layouts: LayoutCache) -> None:
        self._core = compiled.DecisionStamper(int(AgentId.FR), N_RESET_DECISIONS, float(codec.WIRE_VERSION))
        self._layouts = layouts
        self._registered: set[bytes] = set()

    def stamp(self, messages: list[bytes], learn: bool = True) -> StampedMessages:
        """Stamp the messages; `learn`: learn the layouts of those that match none first (False for a topic
        that carries no decisions, such as /clock)."""
        ticks, unstamped, blocks, uid_runs = self._core.stamp(messages, not learn)
        if ticks is None:  # layouts not seen yet: learn them, then stamp
            self._learn(messages, unstamped.tolist())
            ticks, unstamped, blocks, uid_runs = self._core.stamp(messages, True)
        return StampedMessages(ticks, unstamped.tolist(), blocks, uid_runs)

    def _learn(self, messages: list[bytes], rows: list[int]) -> None:
        for row in rows:
            data = messages[row]
            try:
                layout = self._layouts.layout(data)
                if layout.prefix in self._registered or layout.message_bytes != len(data):
                    continue
                self._layouts.validate(layout, np.frombuffer(data, "<f8", offset=len(layout.prefix)))
                kind = self._KINDS.get(layout.text("msg"))
            except codec.CodecError:
                continue  # malformed: left to the caller
            if kind is None:
                continue
            if len(self._registered) >= LayoutCache.MAX_LAYOUTS:  # ever-changing labels: start over
                self._core.clear_layouts()
                self._registered.clear()
            names = ("wire_version", "run", "episode", "seed", "k")
            if kind != self._KINDS["action"]:  # an answer's tick is its request's
                names += ("agent", "frame")
            offsets = {name: len(layout.prefix) + 8 * layout.columns(name).start for name in names}
            self._core.add_layout(len(data), layout.prefix, layout.prefix_words[1].tobytes(), kind, offsets)
            self._registered.add(layout.prefix)


def stamps_ns(ticks: np.ndarray) -> np.ndarray:
    """The one stamp rule of our bags: log_time = publish_time = tick_to_ns(the sim tick at publication), i.e. the
    /clock time the simulator had published when it sent the message (episode-relative sim time)."""
    return np.asarray(ticks, dtype=np.uint64) * np.uint64(tick_to_ns(1))


def clock_ticks(targets: np.ndarray) -> np.ndarray:
    """The /clock values the simulator node publishes during one episode, given the physical ticks of its decisions
    in k order followed by t_end: each target once (even when the time did not move), and in between one clock per
    CLOCK_PERIOD_TICKS after the previous one while the target is more than that ahead."""
    return episode_clock_ticks(targets, np.zeros(1, np.int64))[0]


def episode_clock_ticks(targets: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """clock_ticks of several episodes at once: `targets` holds each episode's targets one episode after another,
    episode e from index starts[e] on (starts[0] = 0, increasing). Returns the clocks, episode after episode, and
    each episode's number of clocks."""
    targets = np.asarray(targets, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    if targets.size == 0:
        return targets, np.zeros(len(starts), np.int64)
    # counts[i]: the clocks from target i (exclusive) to target i + 1 (inclusive)
    counts = np.maximum(1, -(-np.diff(targets) // CLOCK_PERIOD_TICKS))
    counts[starts[1:] - 1] = 1  # into the next episode: its first target, once
    ends = np.cumsum(counts)
    within = np.arange(counts.sum()) - np.repeat(ends - counts, counts)
    values = np.repeat(targets[:-1], counts) + CLOCK_PERIOD_TICKS * (within + 1)
    values[ends - 1] = targets[1:]
    clocks = np.concatenate([targets[:1], values])
    first_clocks = np.concatenate([[0], ends])[starts]
    return clocks, np.diff(np.append(first_clocks, len(clocks)))


def encode_clocks(ticks: np.ndarray) -> np.ndarray:
    """CDR bytes of rosgraph_msgs/msg/Clock messages, one per tick: [n, 12] uint8."""
    seconds, nanoseconds = np.divmod(stamps_ns(ticks), np.uint64(1_000_000_000))
    out = np.empty((len(seconds), CLOCK_MESSAGE_BYTES), dtype=np.uint8)
    out[:, :4] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
    out[:, 4:8] = seconds.astype("<i4")[:, None].view(np.uint8)
    out[:, 8:12] = nanoseconds.astype("<u4")[:, None].view(np.uint8)
    return out
