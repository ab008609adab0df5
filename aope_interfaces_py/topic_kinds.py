"""How each kind of topic is recorded and read: its stamp rule, its loss check and whether training reads it (no ROS
import). The recorder, the headless collector's bag writer, the chunking of both and the bag readers all take these
rules from here (`topic_kind(name, type_name)`), so a topic of a new kind is one entry of KINDS.

    kind           type                                 stamped with               loss check    training reads it
    aope           std_msgs/msg/Float64MultiArray       its wire message's tick    per episode   yes
    answers        std_msgs/msg/Float64MultiArray       its request's tick         per episode   no (skipped)
    clock          rosgraph_msgs/msg/Clock              its own value              per bag       no (skipped)
    diagnostics    diagnostic_msgs/msg/DiagnosticArray  its header.stamp           none          no (ignored)
    markers        visualization_msgs/msg/MarkerArray   the last /clock recorded   none          no (ignored)

A wire message's tick (aope_sim_node.recording.stamps): a decision's tick for requests and applied decisions, 0 for an
episode start, t_end for its end, the last /clock for the rest. The loss check compares what was recorded with each
episode end's counts (codec.EpisodeEndMsg.message_counts): per episode for topics whose messages carry the episode
uid, over the whole bag for those whose messages carry none. Messages the training reader skips (read_episodes with
skip_answers=True) are written into chunks of their own, which it then need not decompress.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from aope_interfaces_py.topics import (
    CLOCK_TYPE,
    DIAGNOSTIC_ARRAY_TYPE,
    FLOAT64_MULTI_ARRAY_TYPE,
    is_answer_topic,
    is_clock_topic,
)

__all__ = [
    "ANSWERS",
    "AOPE",
    "CLOCK",
    "DIAGNOSTICS",
    "DIAGNOSTIC_ARRAY_TYPE",
    "KINDS",
    "MARKERS",
    "MARKER_ARRAY_TYPE",
    "Counted",
    "Stamp",
    "TopicKind",
    "topic_kind",
]

MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"


class Stamp(Enum):
    """Which sim time the recorder gives a topic's messages (log_time = publish_time)."""

    WIRE = "wire"
    """the tick its AOPE message names (decisions, episode start and end; else the last /clock)"""
    CLOCK = "clock"
    """its own value (a /clock)"""
    HEADER = "header"
    """its header.stamp (a message whose first field is a std_msgs/Header)"""
    RECORDED_AT = "recorded_at"
    """the last /clock recorded before it"""


class Counted(Enum):
    """How the loss check counts a topic's messages against the episode ends' counts."""

    PER_EPISODE = "per_episode"
    """its messages carry the episode uid: counted per episode"""
    PER_BAG = "per_bag"
    """its messages carry no uid: counted over the whole bag"""
    NOT_COUNTED = "not_counted"
    """no episode end counts it"""


@dataclass(frozen=True)
class TopicKind:
    """How the messages of a kind of topic are stamped, checked for losses and read (see the module docstring)."""

    name: str
    type_name: str
    stamp: Stamp
    counted: Counted
    training: bool
    """whether the training reader reads its messages (else it skips them, and the writers put them into chunks of
    their own)"""
    decoded: bool
    """whether its messages are AOPE wire messages that the bag readers decode (else only counted)"""


AOPE = TopicKind("aope", FLOAT64_MULTI_ARRAY_TYPE, Stamp.WIRE, Counted.PER_EPISODE, training=True, decoded=True)
ANSWERS = TopicKind("answers", FLOAT64_MULTI_ARRAY_TYPE, Stamp.WIRE, Counted.PER_EPISODE, training=False,
                    decoded=True)
CLOCK = TopicKind("clock", CLOCK_TYPE, Stamp.CLOCK, Counted.PER_BAG, training=False, decoded=False)
DIAGNOSTICS = TopicKind("diagnostics", DIAGNOSTIC_ARRAY_TYPE, Stamp.HEADER, Counted.NOT_COUNTED, training=False,
                        decoded=False)
MARKERS = TopicKind("markers", MARKER_ARRAY_TYPE, Stamp.RECORDED_AT, Counted.NOT_COUNTED, training=False,
                    decoded=False)
KINDS: tuple[TopicKind, ...] = (AOPE, ANSWERS, CLOCK, DIAGNOSTICS, MARKERS)

_BY_TYPE = {kind.type_name: kind for kind in KINDS if kind.type_name != FLOAT64_MULTI_ARRAY_TYPE}


def topic_kind(name: str, type_name: str | None = None) -> TopicKind:
    """The kind of topic `name` of ROS type `type_name` (None: the type its name gives, for a topic a bag lacks).
    ValueError names a type no kind has."""
    if type_name is None:
        type_name = CLOCK_TYPE if is_clock_topic(name) else FLOAT64_MULTI_ARRAY_TYPE
    if type_name == FLOAT64_MULTI_ARRAY_TYPE:
        return ANSWERS if is_answer_topic(name) else AOPE
    kind = _BY_TYPE.get(type_name)
    if kind is None:
        raise ValueError(f"topic {name}: type {type_name!r} is of no topic kind (aope_interfaces_py.topic_kinds: "
                         f"{', '.join(k.type_name for k in KINDS)})")
    return kind

