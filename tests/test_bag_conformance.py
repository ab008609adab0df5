"""A headless bag is what rosbag2 writes, and two independent readers (rosbags' AnyReader, mcap_ros2's decoder)
see exactly the messages our numpy reader sees."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_agents.policies.registry import resolve
from aope_interfaces_py import codec
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.ros_interfaces import message_definition, type_hash
from aope_sim_node.recording.rosbag2_metadata import OfferedQos, TopicSpec, write_bag_metadata
from aope_sim_node.recording.bag_reader import read_bag
from aope_trainer.data.collector import Collector, CollectorConfig

SHARE = Path(__import__("sys").prefix) / "share"


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags") / "headless"
    with Collector(CollectorConfig(orders="LM", lockstep=2)) as collector:
        collector.collect(resolve("random:3"), [5, 6, 7], out)
    return out


def _our_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    messages: dict[str, list[tuple[int, bytes]]] = {}
    for file in read_bag(path):
        for channel in file.channels.values():
            messages.setdefault(channel.topic, []).extend(file.messages(channel.topic))
    return {topic: sorted(items) for topic, items in messages.items()}


def _content(message: object) -> tuple:
    """A comparable view of a decoded Float64MultiArray, Clock or DiagnosticArray, whichever reader decoded it."""
    if hasattr(message, "clock"):
        return ("clock", message.clock.sec, message.clock.nanosec)  # type: ignore[attr-defined]
    if hasattr(message, "status"):
        return ("diagnostics", message.header.stamp.sec, message.header.stamp.nanosec,  # type: ignore[attr-defined]
                tuple((status.name, status.message, tuple((pair.key, pair.value) for pair in status.values))
                      for status in message.status))  # type: ignore[attr-defined]
    layout = message.layout  # type: ignore[attr-defined]
    dims = tuple((d.label, d.size, d.stride) for d in layout.dim)
    return (dims, layout.data_offset, tuple(np.asarray(message.data).tolist()))  # type: ignore[attr-defined]


def _decoded_ours(path: Path) -> dict[str, list[tuple[int, tuple]]]:
    """Our bytes decoded by rclpy (a third decoder) for the comparison."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    float_array = codec.message_types()[0]
    decoded = {}
    for topic, items in _our_messages(path).items():
        kind = Clock if topic.endswith("/clock") else DiagnosticArray if topic.endswith("/diagnostics") else float_array
        decoded[topic] = sorted((t, _content(deserialize_message(data, kind))) for t, data in items)
    return decoded


def test_file_follows_rosbag2_conventions(bag: Path) -> None:
    [mcap_path] = sorted(bag.glob("*.mcap"))
    with mcap_path.open("rb") as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert header.profile == "ros2"
    assert summary is not None and summary.statistics is not None
    types = {schema.name: schema for schema in summary.schemas.values()}
    assert set(types) == {"std_msgs/msg/Float64MultiArray", "rosgraph_msgs/msg/Clock"}
    for name, schema in types.items():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == message_definition(name)
    float_text = types["std_msgs/msg/Float64MultiArray"].data.decode()
    assert float_text.startswith((SHARE / "std_msgs/msg/Float64MultiArray.msg").read_text())
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayLayout\n" in float_text
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayDimension\n" in float_text
    hashes = json.loads((SHARE / "std_msgs/msg/Float64MultiArray.json").read_text())["type_hashes"]
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}
        [profile] = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert profile["reliability"] == "reliable" and profile["history"] == "keep_last"
        if schema_name(summary, channel.schema_id) == "std_msgs/msg/Float64MultiArray":
            assert channel.metadata["topic_type_hash"] == hashes[0]["hash_string"]
    assert summary.chunk_indexes and all(index.compression == "zstd" for index in summary.chunk_indexes)
    assert all(index.message_index_offsets for index in summary.chunk_indexes)
    counts = summary.statistics.channel_message_counts
    assert summary.statistics.message_count == sum(counts.values()) > 0
    serialized = yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])
    assert serialized["version"] == 9 and serialized["storage_identifier"] == "mcap"
    assert {"orders.csv", "locations.csv"} <= attachments
    assert metadata["aope"]["wire_version"] == str(codec.WIRE_VERSION)
    assert metadata["aope"]["seeds"] == "5,6,7"
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["relative_file_paths"] == [mcap_path.name]
    assert info["message_count"] == summary.statistics.message_count


def schema_name(summary: object, schema_id: int) -> str:
    return summary.schemas[schema_id].name  # type: ignore[attr-defined]


def independent_readings(bag: Path) -> tuple[dict, dict, dict, dict[str, int]]:
    """(ours decoded by rclpy, rosbags, mcap_ros2, rosbags' counts): per topic the sorted (log_time, content)."""
    ours = {topic: items for topic, items in _decoded_ours(bag).items() if items}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        by_rosbags: dict[str, list[tuple[int, tuple]]] = {}
        for connection, timestamp, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            by_rosbags.setdefault(connection.topic, []).append((timestamp, _content(message)))
        rosbags_counts = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
    by_mcap_ros2: dict[str, list[tuple[int, tuple]]] = {}
    for mcap_path in sorted(bag.glob("*.mcap")):
        with mcap_path.open("rb") as stream:
            for _, channel, message, decoded in make_reader(stream, decoder_factories=[DecoderFactory()]
                                                            ).iter_decoded_messages():
                by_mcap_ros2.setdefault(channel.topic, []).append((message.log_time, _content(decoded)))
    return (ours, {t: sorted(v) for t, v in by_rosbags.items()}, {t: sorted(v) for t, v in by_mcap_ros2.items()},
            rosbags_counts)


def test_rosbags_and_mcap_ros2_read_the_same_messages(bag: Path) -> None:
    ours, by_rosbags, by_mcap_ros2, rosbags_counts = independent_readings(bag)
    assert by_rosbags == ours
    assert by_mcap_ros2 == ours
    assert rosbags_counts == {topic: len(items) for topic, items in ours.items()}


def test_blocks_of_one_and_of_many_messages_mix_in_one_file(tmp_path: Path) -> None:
    from rclpy.serialization import serialize_message

    message = codec.encode(codec.ReadyMsg(pid=1, role="test", node="/n"))
    data = serialize_message(message)
    path = tmp_path / "mixed" / "mixed_0.mcap"
    with BagFileWriter(path, chunk_bytes=4096) as writer:
        channel = writer.add_topic(TopicSpec("/t", "std_msgs/msg/Float64MultiArray", OfferedQos(depth=1)))
        row = np.frombuffer(data, np.uint8)[None, :]
        for i in range(50):
            writer.write_block(channel, np.array([i]), np.array([i]), row)
        writer.write_block(channel, np.arange(50, 250), np.arange(50, 250), np.tile(row, (200, 1)))
        writer.write_block(channel, np.array([999]), np.array([999]), row)
    write_bag_metadata(path.parent, [writer.info()])
    [file] = read_bag(path.parent)
    assert file.message_counts() == {"/t": 251}
    times = sorted(t for t, _ in file.messages("/t"))
    assert times == [*range(250), 999]
    with AnyReader([path.parent], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert Counter(c.topic for c, _, _ in reader.messages()) == {"/t": 251}
    assert type_hash("rosgraph_msgs/msg/Clock").startswith("RIHS01_")
