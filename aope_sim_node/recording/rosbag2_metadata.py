"""What rosbag2 says about a bag besides its messages (no ROS import): the offered QoS of each topic (channel
metadata `offered_qos_profiles`), and `metadata.yaml` (format 9: topics with their types, QoS, type hashes and counts;
the bag's files and times), which may list several .mcap files (one per collector worker). The same YAML goes into
each file's `rosbag2` Metadata record (`serialized_metadata`).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap.well_known import MessageEncoding

from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.ros_interfaces import type_hash

__all__ = [
    "BAG_METADATA_FILE",
    "ROSBAG2_METADATA_RECORD",
    "ROSBAG2_VERSION",
    "ROS_DISTRO",
    "BagFileInfo",
    "OfferedQos",
    "TopicSpec",
    "bag_metadata",
    "bag_metadata_yaml",
    "write_bag_metadata",
]

ROSBAG2_VERSION = 9
ROS_DISTRO = "jazzy"
BAG_METADATA_FILE = "metadata.yaml"
ROSBAG2_METADATA_RECORD = "rosbag2"
_INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
"""How rosbag2 writes an infinite (unset) QoS duration."""


@dataclass(frozen=True)
class OfferedQos:
    """A publisher's QoS as rosbag2 records it (durations are always written as infinite)."""

    reliability: str = "reliable"
    """'reliable' | 'best_effort'"""
    durability: str = "volatile"
    """'volatile' | 'transient_local'"""
    history: str = "keep_last"
    """'keep_last' | 'keep_all'"""
    depth: int = 10

    def __post_init__(self) -> None:
        for name, allowed in (
            ("reliability", ("reliable", "best_effort")),
            ("durability", ("volatile", "transient_local")),
            ("history", ("keep_last", "keep_all")),
        ):
            if getattr(self, name) not in allowed:
                raise BagError(f"OfferedQos.{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        if self.depth < 0:
            raise BagError(f"OfferedQos.depth: expected >= 0, got {self.depth}")

    @classmethod
    def from_profile(cls, profile: Any) -> OfferedQos:
        """From an rclpy QoSProfile (read by attribute, so this module needs no rclpy import)."""
        return cls(
            reliability=profile.reliability.name.lower(),
            durability=profile.durability.name.lower(),
            history=profile.history.name.lower(),
            depth=int(profile.depth),
        )

    @functools.lru_cache(maxsize=None)  # noqa: B019 - frozen, hashable and few
    def yaml(self) -> str:
        """The channel metadata value: a YAML list holding this profile."""
        return _dump_yaml([self.as_rosbag2()])

    def as_rosbag2(self) -> dict[str, object]:
        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": dict(_INFINITE_DURATION),
            "lifespan": dict(_INFINITE_DURATION),
            "liveliness": "automatic",
            "liveliness_lease_duration": dict(_INFINITE_DURATION),
            "avoid_ros_namespace_conventions": False,
        }


@dataclass(frozen=True)
class TopicSpec:
    """One recorded topic: name, ROS type ('pkg/msg/Type') and the QoS its publisher offers."""

    name: str
    type: str
    qos: OfferedQos = OfferedQos()


@dataclass
class BagFileInfo:
    """What metadata.yaml says about one written .mcap file (picklable: collector workers return it)."""

    path: str
    """File name relative to the bag directory."""
    topics: list[TopicSpec]
    message_counts: dict[str, int]
    start_ns: int = 0
    end_ns: int = 0

    @property
    def message_count(self) -> int:
        return sum(self.message_counts.values())


def _topic_entry(topic: TopicSpec, count: int) -> dict[str, object]:
    return {
        "topic_metadata": {
            "name": topic.name,
            "type": topic.type,
            "serialization_format": MessageEncoding.CDR,
            "offered_qos_profiles": [topic.qos.as_rosbag2()],
            "type_description_hash": type_hash(topic.type),
        },
        "message_count": count,
    }


def bag_metadata(files: Sequence[BagFileInfo], custom_data: Mapping[str, str] | None = None) -> dict[str, object]:
    """The rosbag2 `rosbag2_bagfile_information` mapping (format 9) for a bag made of these files."""
    topics: dict[str, TopicSpec] = {}
    counts: dict[str, int] = {}
    for info in files:
        for topic in info.topics:
            known = topics.setdefault(topic.name, topic)
            if known.type != topic.type:
                raise BagError(f"{info.path}: topic {topic.name} has type {topic.type}, other files {known.type}")
            counts[topic.name] = counts.get(topic.name, 0) + info.message_counts.get(topic.name, 0)
    nonempty = [info for info in files if info.message_count]
    start = min((info.start_ns for info in nonempty), default=0)
    end = max((info.end_ns for info in nonempty), default=0)
    return {
        "version": ROSBAG2_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(counts.values()),
        "topics_with_message_count": [_topic_entry(topic, counts[name]) for name, topic in topics.items()],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [info.path for info in files],
        "files": [
            {
                "path": info.path,
                "starting_time": {"nanoseconds_since_epoch": info.start_ns},
                "duration": {"nanoseconds": info.end_ns - info.start_ns},
                "message_count": info.message_count,
            }
            for info in files
        ],
        "custom_data": dict(custom_data or {}),
        "ros_distro": ROS_DISTRO,
    }


_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def _dump_yaml(value: object) -> str:
    return yaml.dump(value, Dumper=_YAML_DUMPER, sort_keys=False, default_flow_style=False)


def write_bag_metadata(
    directory: str | os.PathLike[str], files: Sequence[BagFileInfo], custom_data: Mapping[str, str] | None = None
) -> Path:
    """Write <directory>/metadata.yaml (atomically: a reader never sees half a file)."""
    path = Path(directory) / BAG_METADATA_FILE
    temporary = path.with_suffix(".yaml.tmp")
    temporary.write_text(_dump_yaml({"rosbag2_bagfile_information": bag_metadata(files, custom_data)}))
    temporary.replace(path)
    return path


def bag_metadata_yaml(files: Sequence[BagFileInfo]) -> str:
    """bag_metadata of these files as rosbag2's `serialized_metadata` YAML."""
    return _dump_yaml(bag_metadata(files))
