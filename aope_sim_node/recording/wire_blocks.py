"""Blocks of AOPE wire messages as numpy arrays: CDR encoding and decoding of fixed layouts (no ROS import).

Every AOPE message is a std_msgs/msg/Float64MultiArray (aope_interfaces_py.codec). Messages of one kind, agent and
policy share a layout — the same dims — and differ only in their float64 data. Their CDR bytes are therefore a
constant prefix (aope_interfaces_py.wire_layout.ArrayLayout) followed by the data, so n messages are encoded as one
[n, size] uint8 array (numpy for small blocks, BlockEncoder and the C++ core for the collector's large ones) and
decoded by slicing the data columns out of it. The layout always comes from the codec (`codec.layout_of` of a real
message: `encoder_for` builds one from the columns' first row), and decoding checks one message per layout with the
codec's own validation, so these blocks never drift from the wire format.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from aope_interfaces_py import codec
from aope_interfaces_py.wire_layout import ArrayLayout, LayoutCache, layout_of, parse_layout
from aope_sim_node.sim import compiled

__all__ = [
    "BlockEncoder",
    "DecodedGroup",
    "decode_block",
    "encode_block",
    "encode_into",
    "encoder_for",
    "layout_for",
    "validated_first",
]


def layout_for(message: Any) -> ArrayLayout:
    """The layout of a codec wire message (e.g. a prototype of each (kind, agent, policy) combination)."""
    return layout_of(codec.layout_of(message))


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
    values = layout.block_values(out)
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


def encoder_for(kind: type[codec.WireMessage], columns: dict[str, Any], **texts: str) -> BlockEncoder:
    """The BlockEncoder of messages of `kind` whose numeric wire fields come from `columns` (an array with a row per
    message, or a constant; keys that are no field of the kind are left out) and whose text fields are `texts`. The
    layout is that of the message the columns' first row makes, which the codec validates (CodecError)."""
    numeric = [spec.name for spec in kind.WIRE_FIELDS if spec.name not in texts and spec.name in columns]
    first = {name: columns[name] if np.ndim(columns[name]) == 0 else np.asarray(columns[name])[0] for name in numeric}
    prototype = kind(**first, **texts)  # type: ignore[arg-type]
    layout = layout_for(prototype)
    fields = {name for name, size, _ in layout.dims if size > 0}
    return BlockEncoder(layout, {name: columns[name] for name in numeric if name in fields})


def validated_first(layouts: LayoutCache, layout: ArrayLayout, values: np.ndarray) -> Any | None:
    """Decode and validate one message of `layout` (values: its float64 data) with the codec the first time `layouts`
    meets the layout: the decoded message then, None afterwards. Raises codec.CodecError."""
    if layout.prefix in layouts.checked:
        return None
    first = codec.decode_layout(layout, values)
    layouts.checked.add(layout.prefix)
    return first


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
        same = np.all((layout.block_prefixes(candidates) & mask) == prefix, axis=1)
        if same.all():
            rows, members = remaining, candidates
        else:
            rows, members = remaining[same], candidates[same]
        values = layout.block_values(members)
        if layouts is None:
            first = codec.decode_layout(layout, values[0])
        else:
            first = validated_first(layouts, layout, values[0])
        readable = np.isin(values[:, 0], codec.READABLE_WIRE_VERSIONS)
        if not readable.all():  # request and action kept their layout through every readable version
            bad = values[~readable, 0][0]
            raise codec.CodecError(f"wire-format version {bad:g} is not supported: this build reads versions "
                                   f"{', '.join(map(str, codec.READABLE_WIRE_VERSIONS))}")
        groups.append(DecodedGroup(layout, rows, values, first))
        remaining = remaining[~same]
        candidates = candidates[~same]
    return groups
