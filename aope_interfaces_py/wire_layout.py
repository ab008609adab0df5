"""The CDR bytes of our messages: the one module that knows how a Float64MultiArray and a /clock lie on the wire.

Every AOPE message is a std_msgs/msg/Float64MultiArray (aope_interfaces_py.codec says what its dims mean). In CDR
(little endian, XCDR1 as rmw_fastrtps writes it) it is a 4-byte encapsulation header, then uint32 dim count; per dim
a uint32 string length (with the NUL), the label, NUL, padding to 4, uint32 size, uint32 stride; uint32 data_offset;
uint32 data length; padding to 8; the float64 values. Alignment counts from after the header. Fast CDR leaves the
padding bytes uninitialised, so recognising a layout ignores them.

Messages of one layout (the same dims) differ only in their values: their bytes are the layout's constant prefix
followed by the data. So the codec (one message), the block encoder and reader (aope_sim_node.recording.wire_blocks)
and the recorder's compiled stamper all work from an ArrayLayout of this module: `layout_of(dims)` when writing,
`LayoutCache.layout(payload)` when reading. Both keep at most MAX_LAYOUTS layouts and start over beyond (ever-changing
labels, e.g. many policy ids); what a user derives from a layout once (the codec's field plan, the stamper's
registration) goes into its `memo` and is forgotten with it.

A rosgraph_msgs/msg/Clock (and the header.stamp that begins a message with a std_msgs/Header) is the header, int32 sec
and uint32 nanosec: `clock_bytes`, `clock_block` and `stamp_ns_of` write and read it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

__all__ = [
    "CDR_LE_HEADER",
    "CLOCK_MESSAGE_BYTES",
    "MAX_LAYOUTS",
    "ArrayLayout",
    "CodecError",
    "Dims",
    "LayoutCache",
    "WireBlockError",
    "clock_block",
    "clock_bytes",
    "layout_of",
    "parse_layout",
    "stamp_ns_of",
]

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""CDR encapsulation: little-endian plain CDR, options 0 (the first 4 bytes of every message)"""
CLOCK_MESSAGE_BYTES = 12
"""rosgraph_msgs/msg/Clock in CDR: encapsulation header, int32 sec, uint32 nanosec."""
MAX_LAYOUTS = 4096
"""Layouts a table keeps before it starts over (ever-changing labels, e.g. many policy ids)."""
_U32 = struct.Struct("<I")
_U32_PAIR = struct.Struct("<II")
_CLOCK = struct.Struct("<4siI")

Dims = tuple[tuple[str, int, int], ...]
"""(label, size, stride) per dim"""


class CodecError(ValueError):
    """A message that is not a valid AOPE wire-format message; the text names the message kind and field."""


class WireBlockError(CodecError):
    """CDR bytes that are not a Float64MultiArray; the message names the byte count and the problem."""


@dataclass(frozen=True, eq=False)
class ArrayLayout:
    """One Float64MultiArray layout and the CDR bytes in front of its data."""

    dims: Dims
    data_offset: int
    n_values: int
    prefix: bytes
    """CDR bytes before the first float64 (padding written as 0)"""
    significant: np.ndarray
    """indices of the prefix bytes that are not padding"""
    memo: dict[Any, Any] = field(default_factory=dict, repr=False)
    """what users derive from this layout once (keys of their own), forgotten with the layout"""

    @cached_property
    def prefix_words(self) -> tuple[np.ndarray, np.ndarray]:
        """(prefix, mask) as little-endian uint32 words, the mask 0 on padding bytes: the prefix is a multiple of 4
        bytes long, so n prefixes compare as n × len/4 masked words."""
        mask = np.zeros(len(self.prefix), np.uint8)
        mask[self.significant] = 0xFF
        return np.frombuffer(self.prefix, "<u4") & mask.view("<u4"), mask.view("<u4")

    @cached_property
    def _prefix_integer(self) -> tuple[int, int]:
        """(mask, prefix & mask) as integers: one message's prefix is recognised by one masked comparison."""
        mask = int.from_bytes(self.prefix_words[1].tobytes(), "little")
        return mask, int.from_bytes(self.prefix, "little") & mask

    @property
    def message_bytes(self) -> int:
        return len(self.prefix) + 8 * self.n_values

    def matches(self, data: bytes) -> bool:
        """Whether the message `data` has this layout (its padding aside) and this layout's length."""
        if len(data) != self.message_bytes:
            return False
        mask, expected = self._prefix_integer
        return int.from_bytes(data[: len(self.prefix)], "little") & mask == expected

    def values(self, data: bytes | np.ndarray) -> np.ndarray:
        """The float64 data of one message of this layout (a view of `data`)."""
        if not self.n_values:
            return np.zeros(0)
        return np.frombuffer(data, dtype="<f8", count=self.n_values, offset=len(self.prefix))

    def block_values(self, payloads: np.ndarray) -> np.ndarray:
        """The float64 data of a block of messages of this layout, [n, message_bytes] uint8: a (strided, possibly
        unaligned) [n, n_values] view."""
        return payloads[:, len(self.prefix) :].view("<f8")

    def block_prefixes(self, payloads: np.ndarray) -> np.ndarray:
        """The prefix bytes of a block of messages of this length as [n, len(prefix) / 4] uint32 words (a view): n
        prefixes compare as whole words (prefix_words gives this layout's own, and the padding mask)."""
        return payloads[:, : len(self.prefix)].view("<u4")

    def columns(self, label: str) -> slice:
        """The data columns of the numeric field `label`."""
        for name, size, stride in self.dims:
            if name == label and size > 0:
                return slice(stride, stride + size)
        raise CodecError(f"layout has no numeric field {label!r}: fields are {[d[0] for d in self.dims]}")

    def value_offset(self, label: str) -> int:
        """Byte offset in the CDR message of the first float64 of the numeric field `label`."""
        return len(self.prefix) + 8 * self.columns(label).start

    def text(self, key: str) -> str:
        """The value of the zero-size text field 'key=value'."""
        for name, size, _ in self.dims:
            field_key, equals, value = name.partition("=")
            if equals and field_key == key and size == 0:
                return value
        raise CodecError(f"layout has no text field {key!r}=: fields are {[d[0] for d in self.dims]}")


def _build(dims: Dims, data_offset: int, n_values: int) -> ArrayLayout:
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
        put(_U32_PAIR.pack(size, stride))
    put(_U32_PAIR.pack(data_offset, n_values))
    if n_values:
        align(8)
    return ArrayLayout(dims, data_offset, n_values, bytes(out), np.asarray(significant, dtype=np.int64))


_by_dims: dict[Dims, ArrayLayout] = {}


def layout_of(dims: Dims) -> ArrayLayout:
    """The layout of dims whose values fill the data from its start (data_offset 0, as our writers write)."""
    layout = _by_dims.get(dims)
    if layout is None:
        layout = _build(dims, 0, sum(size for _, size, _ in dims))
        if len(_by_dims) >= MAX_LAYOUTS:
            _by_dims.clear()
        _by_dims[dims] = layout
    return layout


def parse_layout(payload: bytes | np.ndarray, exact: bool = True) -> ArrayLayout:
    """The layout of one Float64MultiArray's CDR bytes; WireBlockError when they are not one. `exact`: the bytes
    must end with the last value (else they may go on)."""
    raw = payload.tobytes() if isinstance(payload, np.ndarray) else bytes(payload)

    def fail(problem: str) -> WireBlockError:
        return WireBlockError(f"not a serialized Float64MultiArray ({len(raw)} bytes): {problem}")

    if len(raw) < 4:
        raise fail("no encapsulation header")
    if raw[:2] != CDR_LE_HEADER[:2]:
        raise fail(f"encapsulation header {raw[:4].hex()} is not CDR little endian")
    position = 4

    def u32() -> int:
        nonlocal position
        position += -(position - 4) % 4
        if position + 4 > len(raw):
            raise fail(f"the layout ends inside it (byte {position})")
        (value,) = _U32.unpack_from(raw, position)
        position += 4
        return value

    dims = []
    for _ in range(u32()):
        length = u32()
        if length == 0 or position + length > len(raw):
            raise fail(f"bad label length {length} at byte {position - 4}")
        try:
            label = raw[position : position + length - 1].decode()
        except UnicodeDecodeError:
            raise fail(f"the label at byte {position} is not UTF-8") from None
        position += length
        size, stride = u32(), u32()
        dims.append((label, size, stride))
    data_offset = u32()
    n_values = u32()
    shared = tuple(dims)
    described = sum(size for _, size, _ in shared)
    layout = layout_of(shared) if data_offset == 0 and n_values == described else _build(shared, data_offset,
                                                                                           n_values)
    if len(raw) < layout.message_bytes or (exact and len(raw) != layout.message_bytes):
        raise fail(f"{n_values} values announced, {len(raw) - len(layout.prefix)} bytes left")
    return layout


class LayoutCache:
    """Recognises the layout of single messages fast: per message length, the layouts seen so far, each checked by
    comparing its prefix bytes under a padding mask as one integer — a few µs instead of the tens of µs of a parse.
    Keeps MAX_LAYOUTS at most, then starts over."""

    def __init__(self) -> None:
        self._known: dict[int, list[ArrayLayout]] = {}
        self._count = 0
        self.checked: set[bytes] = set()
        """the prefixes of the layouts a user checked one message of (the block reader validates one per layout),
        forgotten with the layouts"""

    def find(self, data: bytes) -> ArrayLayout | None:
        """The known layout of the message `data`, else None."""
        for layout in self._known.get(len(data), ()):
            if layout.matches(data):
                return layout
        return None

    def layout(self, data: bytes, exact: bool = True) -> ArrayLayout:
        """The layout of the message `data` (parse_layout, once per layout; WireBlockError)."""
        layout = self.find(data)
        if layout is None:
            layout = parse_layout(data, exact)
            if self._count >= MAX_LAYOUTS:
                self._known.clear()
                self.checked.clear()
                self._count = 0
            if layout.message_bytes == len(data):
                self._known.setdefault(len(data), []).append(layout)
                self._count += 1
        return layout


def clock_bytes(stamp_ns: int) -> bytes:
    """The CDR bytes of the rosgraph_msgs/msg/Clock at `stamp_ns`: header, sec, nanosec."""
    seconds, nanoseconds = divmod(stamp_ns, 1_000_000_000)
    return _CLOCK.pack(CDR_LE_HEADER, seconds, nanoseconds)


def clock_block(stamps_ns: np.ndarray) -> np.ndarray:
    """The CDR bytes of one rosgraph_msgs/msg/Clock per stamp: [n, CLOCK_MESSAGE_BYTES] uint8."""
    seconds, nanoseconds = np.divmod(np.asarray(stamps_ns, dtype=np.uint64), np.uint64(1_000_000_000))
    out = np.empty((len(seconds), CLOCK_MESSAGE_BYTES), dtype=np.uint8)
    out[:, :4] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
    out[:, 4:8] = seconds.astype("<i4")[:, None].view(np.uint8)
    out[:, 8:12] = nanoseconds.astype("<u4")[:, None].view(np.uint8)
    return out


def stamp_ns_of(payloads: np.ndarray, offset: int = 4) -> np.ndarray:
    """The time in ns of each message of [n, ≥ offset + 8] uint8 CDR payloads that hold a builtin_interfaces/Time at
    byte `offset`: 4 for a /clock or a message whose first field is a std_msgs/Header (its header.stamp); other
    offsets: topic_kinds.Stamp.cdr_offset."""
    seconds = payloads[:, offset : offset + 4].copy().view("<i4")[:, 0].astype(np.int64)
    nanoseconds = payloads[:, offset + 4 : offset + 8].copy().view("<u4")[:, 0].astype(np.int64)
    return seconds * 1_000_000_000 + nanoseconds
