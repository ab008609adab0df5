"""The named QoS profiles of every AOPE topic (STACK.md: best effort drops the first sample, so all reliable).

`PROFILES[TopicSpec.qos]` gives the profile of a topic listed by aope_interfaces_py.topics.Topics.all().
The deep keep-last histories let a slower subscriber (the recorder) catch up without losing samples.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ["CLOCK_QOS", "COMMAND_QOS", "DECISION_QOS", "DIAGNOSTICS_QOS", "EPISODE_QOS", "LATCHED_QOS",
           "LATCHED_READER_QOS", "PROFILES", "STREAM_DEPTH", "VIZ_QOS"]

STREAM_DEPTH = 1000
"""Keep-last depth of the streaming topics: more than a slow subscriber can fall behind during one episode."""


def _reliable(durability: DurabilityPolicy, depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=durability
    )


DECISION_QOS = _reliable(DurabilityPolicy.VOLATILE, STREAM_DEPTH)
"""Requests and actions."""
EPISODE_QOS = _reliable(DurabilityPolicy.VOLATILE, STREAM_DEPTH)
"""Decision-applied, episode start and episode end."""
LATCHED_QOS = _reliable(DurabilityPolicy.TRANSIENT_LOCAL, 1)
"""Announcements (policy info, recorder ready): a late joiner gets the last one."""
LATCHED_READER_QOS = _reliable(DurabilityPolicy.TRANSIENT_LOCAL, 100)
"""Subscriptions to announcements: a topic without keys has one history for all its writers, so a depth of 1
kept only one of the announcements that several writers (two deployments on one domain) delivered at once."""
COMMAND_QOS = _reliable(DurabilityPolicy.VOLATILE, 100)
"""Episode requests to a serving simulator (the sender waits for a match before publishing)."""
CLOCK_QOS = _reliable(DurabilityPolicy.VOLATILE, STREAM_DEPTH)
"""/clock; rclpy's own best-effort /clock subscription matches a reliable publisher."""
VIZ_QOS = _reliable(DurabilityPolicy.VOLATILE, 100)
"""The scene and the unit statuses (viz_hz): a few messages per wall second; only what changed, so a viewer
that joins late has the whole scene from the next episode on (each episode's first scene is whole)."""
DIAGNOSTICS_QOS = _reliable(DurabilityPolicy.VOLATILE, 10)
"""Every node's health, once a second (ROS's diagnostics default: reliable, volatile, keep-last 10)."""

PROFILES: dict[str, QoSProfile] = {
    "decision": DECISION_QOS,
    "episode": EPISODE_QOS,
    "latched": LATCHED_QOS,
    "command": COMMAND_QOS,
    "clock": CLOCK_QOS,
    "viz": VIZ_QOS,
    "diagnostics": DIAGNOSTICS_QOS,
}
