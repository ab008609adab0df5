"""The wire format: every message kind round-trips (as ROS objects and as CDR bytes) and decoding refuses
anything malformed with a CodecError that names the problem."""

from __future__ import annotations

import array
import dataclasses

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from aope_interfaces_py.agents import AgentId
from aope_interfaces_py.codec import (
    MESSAGE_KINDS,
    REJECT_REASONS,
    WIRE_VERSION,
    ActionMsg,
    CodecError,
    DecisionAppliedMsg,
    DecisionRequestMsg,
    EpisodeEndMsg,
    EpisodeStartMsg,
    NodeInfoMsg,
    NonFiniteError,
    PolicyInfoMsg,
    ReadyMsg,
    RunEpisodesDoneMsg,
    RunEpisodesMsg,
    decode,
    decode_any,
    decode_serialized,
    encode,
    encode_clock,
    encode_serialized,
    layout_of,
    values_of,
)


def _request(rule_features: bool = True) -> DecisionRequestMsg:
    return DecisionRequestMsg(
        run=123456789,
        episode=2,
        seed=7,
        k=11,
        agent=AgentId.PC,
        conveyor=2,
        frame=530,
        attempt=1,
        observation=np.linspace(-1.0, 1.0, 28),
        mask=np.array([0, 1] * 8, dtype=np.int8),
        rule_features=np.arange(32.0).reshape(16, 2) if rule_features else None,
    )


def _samples() -> list:
    return [
        _request(),
        _request(rule_features=False),
        ActionMsg(run=1, episode=0, seed=1, k=0, agent=AgentId.FR, action=3, log_prob=-1.25, policy="random:0"),
        DecisionAppliedMsg(
            run=1,
            episode=0,
            seed=1,
            k=5,
            agent=AgentId.PR1,
            conveyor=-1,
            frame=88,
            applied_frame=88,
            action=2,
            log_prob=0.0,
            global_state=np.arange(242.0) / 7,
            policy="R4",
        ),
        EpisodeStartMsg(
            run=1,
            episode=0,
            seed=1,
            t_ofs=6.6,
            n_ship=42,
            n_type=16,
            n_items=201,
            n_orders=179,
            orders="LM",
            orders_sha256="ab" * 32,
            sim_version="0.1.0",
            backend="cpp",
            policies={"FR": "F3", "PC": "P7", "PR1": "R4", "PR2": "fr=x,weird=value"},
        ),
        EpisodeEndMsg(
            run=1,
            episode=0,
            seed=1,
            t_end=51189,
            makespan_s=5118.9,
            decisions={"FR": 42, "PC": 171, "PR1": 201, "PR2": 201},
            rejected={reason: index for index, reason in enumerate(REJECT_REASONS)},
            duplicates=3,
            resent=1,
            published={"/aope/fr/request": 42, "/clock": 615},
            received={"/aope/fr/action": 43},
        ),
        PolicyInfoMsg(
            run=2**40,
            agent=AgentId.PR2,
            change=1,
            k_from=40,
            obs_dim=119,
            n_actions=4,
            rule_feature_dim=2,
            needs_actor_input=False,
            needs_rule_features=True,
            n_ship=42,
            n_type=16,
            n_items=201,
            policy="S2",
            orders="LM",
            orders_sha256="cd" * 32,
        ),
        RunEpisodesMsg(request_id=4, seeds=(1, 2, 2**40)),
        RunEpisodesDoneMsg(run=7, request_id=4, episodes=3, bag="/tmp/bags/request_4"),
        ReadyMsg(pid=4242, role="recorder", node="/aope/recorder"),
        NodeInfoMsg(run=7, pid=4243, role="PC", node="/cell2/aope/pc", host="box-1"),
    ]


def _equal(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:  # type: ignore[attr-defined]
        left, right = getattr(a, name), getattr(b, name)
        if isinstance(left, np.ndarray) or isinstance(right, np.ndarray):
            if left is None or right is None or not np.array_equal(left, right):
                return False
        elif left != right:
            return False
    return True


def _build(dims: list[tuple[str, int, int]], data: list[float]) -> Float64MultiArray:
    message = Float64MultiArray()
    message.layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    )
    message.data = array.array("d", data)
    return message


def _tampered(message: object, index: int, label: str | None = None, size: int | None = None) -> Float64MultiArray:
    dims = list(layout_of(message))  # type: ignore[arg-type]
    old_label, old_size, stride = dims[index]
    dims[index] = (old_label if label is None else label, old_size if size is None else size, stride)
    return _build(dims, values_of(message).tolist())  # type: ignore[arg-type]


def test_every_kind_round_trips_as_message_and_as_cdr_bytes() -> None:
    samples = _samples()
    assert {sample.KIND for sample in samples} == set(MESSAGE_KINDS)
    for sample in samples:
        ros_message = encode(sample)
        assert ros_message.layout.dim[0].label == "wire_version" and ros_message.data[0] == WIRE_VERSION
        assert ros_message.layout.dim[1].label == f"msg={sample.KIND}"
        assert _equal(decode(ros_message, type(sample)), sample), sample.KIND
        assert _equal(decode_any(ros_message), sample), sample.KIND
        assert _equal(decode_serialized(serialize_message(ros_message)), sample), sample.KIND


def test_direct_cdr_bytes_are_what_rclpy_reads_and_writes() -> None:
    for sample in _samples():
        payload = encode_serialized(sample)
        assert _equal(decode_serialized(payload, type(sample)), sample), sample.KIND
        # rclpy reads our bytes as the same message, and writes the same bytes (its padding may differ: ignore it)
        through_rclpy = serialize_message(deserialize_message(payload, Float64MultiArray))
        assert len(through_rclpy) == len(payload) and _equal(decode_serialized(through_rclpy), sample), sample.KIND


def test_trusted_construction_encodes_like_the_validated_one() -> None:
    for sample in _samples():
        values = {spec.name: getattr(sample, spec.name) for spec in dataclasses.fields(sample)}
        trusted = type(sample).trusted(**values)
        assert encode_serialized(trusted) == encode_serialized(sample) and _equal(trusted, sample), sample.KIND


def test_layout_is_contiguous_and_labelled() -> None:
    request = _request()
    dims = layout_of(request)
    labels = [label for label, _, _ in dims]
    assert labels[:10] == [
        "wire_version",
        "msg=decision_request",
        "run",
        "episode",
        "seed",
        "k",
        "agent",
        "conveyor",
        "frame",
        "attempt",
    ]
    assert labels[10:] == ["observation", "mask", "rule_features"]
    offset = 0
    for _, size, stride in dims:
        assert stride == offset
        offset += size
    assert offset == values_of(request).size == 10 - 1 + 28 + 16 + 32
    decoded = decode(encode(request), DecisionRequestMsg)
    assert decoded.mask.dtype == np.int8 and decoded.rule_features is not None
    assert decoded.rule_features.shape == (16, 2)
    assert np.array_equal(decoded.actor_input(), np.concatenate([request.observation, request.mask, [530 / 5e4]]))


def test_another_wire_version_is_refused_first() -> None:
    message = encode(_request())
    message.data[0] = WIRE_VERSION + 1
    with pytest.raises(CodecError, match=rf"wire-format version {WIRE_VERSION + 1} is not supported"):
        decode_any(message)


@pytest.mark.parametrize(
    ("dims", "data", "pattern"),
    [
        ([], [], r"not an AOPE message"),
        ([("version", 1, 0), ("msg=action", 0, 1)], [1.0], r"dim\[0\] must be"),
        ([("wire_version", 1, 0), ("kind=action", 0, 1)], [float(WIRE_VERSION)], r"dim\[1\] must be"),
        ([("wire_version", 1, 0), ("msg=teleport", 0, 1)], [float(WIRE_VERSION)], r"unknown message kind 'teleport'"),
    ],
)
def test_headers_are_checked(dims: list[tuple[str, int, int]], data: list[float], pattern: str) -> None:
    with pytest.raises(CodecError, match=pattern):
        decode_any(_build(dims, data))


def test_wrong_kind_for_the_topic() -> None:
    with pytest.raises(CodecError, match=r"expected a action message, got decision_request"):
        decode(encode(_request()), ActionMsg)


def test_labels_sizes_and_strides_are_checked() -> None:
    request = _request()
    with pytest.raises(CodecError, match=r"expected field 'seed', found 'sed'"):
        decode_any(_tampered(request, 4, label="sed"))
    with pytest.raises(CodecError, match=r"field 'k' must have size 1, got 2"):
        dims = list(layout_of(request))
        dims[5] = ("k", 2, dims[5][2])
        dims[6:] = [(label, size, stride + 1) for label, size, stride in dims[6:]]
        data = values_of(request).tolist()
        data.insert(4, 0.0)
        decode_any(_build(dims, data))
    with pytest.raises(CodecError, match=r"stride"):
        dims = list(layout_of(request))
        dims[3] = (dims[3][0], dims[3][1], dims[3][2] + 1)
        decode_any(_build(dims, values_of(request).tolist()))
    with pytest.raises(CodecError, match=r"describe 85 values but data holds 84"):
        decode_any(_build(list(layout_of(request)), values_of(request).tolist()[:-1]))
    with pytest.raises(CodecError, match=r"field 'observation' must have 28 values"):
        dims = list(layout_of(request))
        dims[10] = ("observation", 27, dims[10][2])
        dims[11:] = [(label, size, stride - 1) for label, size, stride in dims[11:]]
        data = values_of(request).tolist()
        del data[10]
        decode_any(_build(dims, data))
    with pytest.raises(CodecError, match=r"unexpected field 'extra'"):
        dims = [*layout_of(request), ("extra", 0, values_of(request).size)]
        decode_any(_build(dims, values_of(request).tolist()))


def test_values_are_checked() -> None:
    action = ActionMsg(run=1, episode=0, seed=1, k=4, agent=AgentId.FR, action=3, log_prob=-1.0, policy="x")
    message = encode(action)
    message.data[layout_of(action)[8][2]] = float("nan")  # log_prob
    with pytest.raises(NonFiniteError, match=r"field 'log_prob' holds nan"):
        decode(message, ActionMsg)
    message = encode(action)
    message.data[layout_of(action)[7][2]] = 2.5  # action
    with pytest.raises(CodecError, match=r"field 'action' must be an integer, got 2.5"):
        decode(message, ActionMsg)
    message = encode(action)
    message.data[layout_of(action)[6][2]] = 9  # agent
    with pytest.raises(CodecError, match=r"field 'agent' = 9 is outside 0..3"):
        decode(message, ActionMsg)
    request = _request()
    message = encode(request)
    message.data[layout_of(request)[11][2]] = 0.5  # first mask entry
    with pytest.raises(CodecError, match=r"field 'mask' must hold only 0 and 1, got 0.5"):
        decode(message, DecisionRequestMsg)
    message = encode(request)
    message.data[layout_of(request)[7][2]] = -1  # PC must name its conveyor
    with pytest.raises(CodecError, match=r"field 'conveyor' = -1 is outside 0..2"):
        decode(message, DecisionRequestMsg)


def test_construction_validates_too() -> None:
    with pytest.raises(CodecError, match=r"text field 'policy' must be a non-empty single-line string"):
        ActionMsg(run=1, episode=0, seed=1, k=0, agent=AgentId.FR, action=0, log_prob=0.0, policy="")
    with pytest.raises(NonFiniteError, match=r"field 'global_state'\[3\] must be finite"):
        DecisionAppliedMsg(
            run=1,
            episode=0,
            seed=1,
            k=0,
            agent=AgentId.FR,
            conveyor=-1,
            frame=0,
            applied_frame=0,
            action=0,
            log_prob=0.0,
            global_state=np.array([0.0, 1.0, 2.0, np.inf]),
            policy="x",
        )
    with pytest.raises(CodecError, match=r"field 'obs_dim' = 8 is outside 7..7"):
        PolicyInfoMsg(
            run=0,
            agent=AgentId.FR,
            change=0,
            k_from=0,
            obs_dim=8,
            n_actions=42,
            rule_feature_dim=4,
            needs_actor_input=True,
            needs_rule_features=False,
            n_ship=42,
            n_type=16,
            n_items=201,
            policy="first-valid",
            orders="LM",
            orders_sha256="00",
        )
    with pytest.raises(CodecError, match=r"field 'rejected' must have the keys"):
        EpisodeEndMsg(
            run=1,
            episode=0,
            seed=1,
            t_end=1,
            makespan_s=0.1,
            decisions={"FR": 1, "PC": 0, "PR1": 0, "PR2": 0},
            rejected={"malformed": 0},
            duplicates=0,
            resent=0,
            published={},
        )
    with pytest.raises(CodecError, match=r"field 'seed' = 9007199254740993 is beyond the exact float64 range"):
        ActionMsg(run=1, episode=0, seed=2**53 + 1, k=0, agent=AgentId.FR, action=0, log_prob=0.0, policy="x")


def test_bad_cdr_bytes() -> None:
    with pytest.raises(CodecError, match=r"not a serialized Float64MultiArray \(3 bytes\)"):
        decode_serialized(b"\x00\x01\x02")
    payload = encode_serialized(_request())
    with pytest.raises(CodecError, match=r"85 values announced, 679 bytes left"):
        decode_serialized(payload[:-1])
    with pytest.raises(CodecError, match=r"encapsulation header 00000000 is not CDR little endian"):
        decode_serialized(b"\x00\x00\x00\x00" + payload[4:])


def test_clock_bytes_are_rclpy_clock_messages() -> None:
    clock = deserialize_message(encode_clock(51189), Clock)
    assert (clock.clock.sec, clock.clock.nanosec) == (5118, 900_000_000)
    assert serialize_message(clock) == encode_clock(51189)


def test_an_episode_end_of_a_bag_made_before_received_existed_decodes_with_no_answers_counted() -> None:
    """The received counts are new in the episode end; older bags' ends (the same layout without them) still decode,
    and message_counts() then holds what the simulator published."""
    end = EpisodeEndMsg(run=1, episode=0, seed=1, t_end=1, makespan_s=0.1, decisions={"FR": 1, "PC": 0, "PR1": 0,
                        "PR2": 0}, rejected=dict.fromkeys(REJECT_REASONS, 0), duplicates=0, resent=0,
                        published={"/aope/fr/request": 1}, received={"/aope/fr/action": 2})
    old = decode_serialized(encode_serialized(dataclasses.replace(end, received={})))
    assert [label for label, _, _ in layout_of(old) if label.startswith("received")] == []
    assert isinstance(old, EpisodeEndMsg) and old.received == {}
    assert old.message_counts() == {"/aope/fr/request": 1}
    assert decode_serialized(encode_serialized(end)).message_counts() == {"/aope/fr/request": 1,
                                                                        "/aope/fr/action": 2}
