"""One wire layout (aope_interfaces_py.wire_layout): the codec's bytes, the block encoder's and the collector's are
its layouts' prefixes followed by the values; a parse gives the codec's dims back; the columns the compiled stamper
reads come from the codec's WIRE_FIELDS and are those of every layout of the kind."""

from __future__ import annotations

import numpy as np
import pytest

from aope_interfaces_py import codec
from aope_interfaces_py.agents import OBS_DIMS, RULE_FEATURE_DIMS, AgentId
from aope_interfaces_py.wire_layout import LayoutCache, layout_of, parse_layout
from aope_sim_node.recording.wire_blocks import encode_block, encoder_for
from aope_sim_node.sim import compiled

N_ACTIONS = 3


def _messages(agent: AgentId, with_features: bool) -> list[codec.WireMessage]:
    conveyor = 2 if agent == AgentId.PC else codec.NO_CONVEYOR
    features = np.arange(N_ACTIONS * RULE_FEATURE_DIMS[agent], dtype=float).reshape(N_ACTIONS, -1)
    uid = {"run": 4, "episode": 1, "seed": 9, "k": 6, "agent": agent}
    return [
        codec.DecisionRequestMsg(**uid, conveyor=conveyor, frame=77, attempt=1,
                                 observation=np.linspace(0, 1, OBS_DIMS[agent]), mask=np.array([1, 0, 1], np.int8),
                                 rule_features=features if with_features else None),
        codec.ActionMsg(**uid, action=2, log_prob=-0.25, policy=f"random:{int(agent)}"),
        codec.DecisionAppliedMsg(**uid, conveyor=conveyor, frame=77, applied_frame=80, action=2, log_prob=-0.25,
                                 global_state=np.arange(11.0), policy="rules:F3"),
    ]


ALL = [message for agent in AgentId for features in (False, True) for message in _messages(agent, features)]


@pytest.mark.parametrize("message", ALL, ids=lambda m: f"{m.KIND}-{int(m.agent)}")
def test_the_codec_writes_and_reads_the_layout_modules_bytes(message: codec.WireMessage) -> None:
    payload = codec.encode_serialized(message)
    layout = layout_of(codec.layout_of(message))
    assert payload == layout.prefix + codec.values_of(message).tobytes()  # the fast encoder's bytes too
    assert parse_layout(payload) is layout
    noisy = bytearray(payload)  # Fast CDR leaves the padding uninitialised: it is no part of the layout
    for index in sorted(set(range(len(layout.prefix))) - set(layout.significant.tolist())):
        noisy[index] = 0xA5
    assert LayoutCache().layout(bytes(noisy)) is layout
    assert codec.decode_serialized(bytes(noisy)).k == message.k


@pytest.mark.parametrize("message", ALL, ids=lambda m: f"{m.KIND}-{int(m.agent)}")
def test_the_stampers_columns_are_those_of_every_layout_of_the_kind(message: codec.WireMessage) -> None:
    layout = parse_layout(codec.encode_serialized(message))
    columns = codec.head_columns(type(message))
    assert {name: layout.columns(name).start for name in columns} == columns
    assert {"run", "episode", "seed", "k", "agent"} <= set(columns)


@pytest.mark.parametrize("message", ALL, ids=lambda m: f"{m.KIND}-{int(m.agent)}")
def test_the_collectors_encoder_is_made_from_the_kinds_wire_fields(message: codec.WireMessage) -> None:
    """encoder_for takes the columns by the kind's WIRE_FIELDS (extra columns left out) and gives encode()'s bytes."""
    fields = {spec.name: getattr(message, spec.name) for spec in message.WIRE_FIELDS}
    texts = {name: value for name, value in fields.items() if isinstance(value, str)}
    columns = {name: np.asarray([value, value], dtype=float) for name, value in fields.items()
               if name not in texts and value is not None}
    columns["unrelated"] = np.zeros(2)
    encoder = encoder_for(type(message), columns, **texts)
    out = np.zeros((2, encoder.layout.message_bytes), np.uint8)
    encoder.fill(np.array([1, 0]), out)
    assert out[0].tobytes() == out[1].tobytes() == codec.encode_serialized(message)
    expected = encode_block(encoder.layout, {k: v for k, v in columns.items() if k != "unrelated"}, 2)
    np.testing.assert_array_equal(out, expected)


def test_the_compiled_stamper_takes_its_columns_at_construction() -> None:
    columns = {kind: {"wire_version": 0, "run": 1, "episode": 2, "seed": 3, "k": 4, "agent": 5, "frame": 7}
               for kind in (0, 1, 2)}
    with pytest.raises(ValueError, match=r"no columns of kind 2"):
        compiled.DecisionStamper(0, 4, 2.0, {0: columns[0], 1: columns[1]})
    without_frame = {name: column for name, column in columns[0].items() if name != "frame"}
    with pytest.raises(ValueError, match=r"kind 0 has no column of frame"):
        compiled.DecisionStamper(0, 4, 2.0, {**columns, 0: without_frame})
    stamper = compiled.DecisionStamper(0, 4, 2.0, columns)
    layout = parse_layout(codec.encode_serialized(ALL[1]))  # an answer: 8 values
    with pytest.raises(ValueError, match=r"lies outside the message"):
        stamper.add_layout(len(layout.prefix) + 8 * 4, layout.prefix, layout.prefix_words[1].tobytes(), 1)
    stamper.add_layout(layout.message_bytes, layout.prefix, layout.prefix_words[1].tobytes(), 1)
