"""What the simulator node publishes of the warehouse with viz_hz > 0: the scene on /aope/sim/markers
(visualization_msgs/MarkerArray) and every unit's status on /aope/sim/status (diagnostic_msgs/DiagnosticArray),
each as sim time reaches it, and the same to the live Foxglove server (aope_sim_node.viz.live) when there is one.

The simulator runs ahead of /clock in a paced run: after a decision it is already at the next one while the clock
catches up. So the node hands the feed each state as soon as it has it (`capture`: the snapshot and the status
events since the last one), and on its viz_hz timer asks for what the clock has reached (`due`):

- markers: the scene of the last decision at or before the clock, if it was not shown yet, as the markers that
  changed since the scene shown before and DELETE for those that left (aope_sim_node.viz.markers); an episode's
  first scene starts with DELETEALL and holds every marker. Every marker's header has frame `aope` and the
  scene's sim time as its stamp (the recorder stamps the array with it: topic_kinds.MARKERS);
- statuses: for every tick at or before the clock at which a unit's status changed, one DiagnosticArray with one
  status per unit (aope_sim_node.viz.units), its header stamped with that tick.

Nothing here feeds back into the simulation: the snapshot and the events are read-only views of the core (status
recording only turns off the core's skipping of idle stretches, which gives the same ticks).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

from rclpy.serialization import serialize_message

from aope_interfaces_py.agents import tick_to_ns
from aope_interfaces_py.diagnostics import diagnostic_array
from aope_interfaces_py.ros_messages import with_type_support
from aope_interfaces_py.topics import Topics, TopicSpec
from aope_sim_node.sim.orders import OrderSet
from aope_sim_node.viz.frame import frame_model
from aope_sim_node.viz.live import LiveServer
from aope_sim_node.viz.markers import FRAME_ID, Key, MarkerDiff, MarkerSpec, scene_diff, scene_markers
from aope_sim_node.viz.units import Event, UnitStates

__all__ = ["VizFeed", "marker_array"]

_ADD, _DELETE, _DELETEALL = 0, 2, 3
"""visualization_msgs/Marker's action constants"""


def marker_array(diff: MarkerDiff, stamp_ns: int, reset: bool = False) -> Any:
    """A visualization_msgs.msg.MarkerArray of `diff` (DELETE for its deleted keys, ADD for its changed markers;
    `reset`: a DELETEALL first), every marker in frame FRAME_ID stamped `stamp_ns`."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)

    def marker(action: int, namespace: str = "", marker_id: int = 0) -> Any:
        message = Marker(ns=namespace, id=marker_id, action=action)
        message.header.frame_id = FRAME_ID
        message.header.stamp = stamp
        return message

    def added(spec: MarkerSpec) -> Any:
        message = marker(_ADD, spec.namespace, spec.id)
        message.type = int(spec.shape)
        message.pose.position.x, message.pose.position.y, message.pose.position.z = spec.position
        message.pose.orientation.w = 1.0
        message.scale.x, message.scale.y, message.scale.z = spec.scale
        message.color = ColorRGBA(r=spec.colour[0], g=spec.colour[1], b=spec.colour[2], a=spec.colour[3])
        message.points = [Point(x=x, y=y, z=z) for x, y, z in spec.points]
        message.text = spec.text
        return message

    array = with_type_support(MarkerArray)()
    array.markers = ([marker(_DELETEALL)] if reset else []) + [marker(_DELETE, *key) for key in diff.deleted] + [
        added(spec) for spec in diff.changed]
    return array


class VizFeed:
    """The scene and unit statuses of one simulator node's episodes, released as sim time reaches them."""

    def __init__(self, topics: Topics, orders: OrderSet, foxglove_port: int = 0) -> None:
        self.orders = orders
        self.markers_topic, self.status_topic = topics.markers, topics.status
        self.topics: tuple[TopicSpec, ...] = tuple(spec for spec in topics.all()
                                                   if spec.name in (self.markers_topic, self.status_topic))
        """the two topics, with their types and QoS"""
        self.live = LiveServer(foxglove_port, self.topics, self.markers_topic) if foxglove_port else None
        self._shown: dict[Key, MarkerSpec] = {}
        """the scene the published markers show"""
        self._shown_ns = 0
        """its sim time"""
        self._reached: tuple[dict, tuple[str, ...]] | None = None
        """the last captured state the clock has reached, not published yet: (snapshot, policies)"""
        self._ahead: tuple[dict, tuple[str, ...]] | None = None
        """the last captured state, which the clock may not have reached yet"""
        self._new_episode = False
        """the next scene published is an episode's first (DELETEALL, then every marker)"""
        self._units = UnitStates()
        self._events: deque[Event] = deque()
        """status events captured, not published yet, in tick order"""
        self._flushed: list[tuple[str, bytes, int]] = []
        """(topic, payload, stamp) of an episode that ended, due at once"""

    def capture(self, snapshot: dict, events: Iterable[Event], policies: tuple[str, ...],
                new_episode: bool = False) -> None:
        """The simulator's state after a reset (`new_episode`) or a step, and the status events since the last
        capture; `policies`: each agent's policy id."""
        if new_episode:  # what the episode before left is due now, whatever the new episode's clock says
            self._flushed += self._take(None)
            self._new_episode = True
            self._units = UnitStates()
        elif self._ahead is not None:
            self._reached = self._ahead  # the clock reached it before the simulator could step on
        self._ahead = (snapshot, policies)
        self._events.extend(events)

    def due(self, clock_tick: int | None) -> list[tuple[str, bytes]]:
        """(topic, CDR bytes) of every message sim time `clock_tick` (None: the episode's end, all) has reached,
        in the order to publish them; also logged to the live server."""
        messages = [*self._flushed, *self._take(clock_tick)]
        self._flushed = []
        if self.live is not None:
            for topic, payload, stamp_ns in messages:
                self.live.log(topic, payload, stamp_ns)
            if self.live.take_new_subscriber() and self._shown:
                whole = MarkerDiff(tuple(self._shown.values()), ())
                self.live.log(self.markers_topic, serialize_message(marker_array(whole, self._shown_ns, reset=True)),
                              self._shown_ns)
            if clock_tick is not None:
                self.live.broadcast_time(tick_to_ns(clock_tick))
        return [(topic, payload) for topic, payload, _ in messages]

    def _take(self, clock_tick: int | None) -> list[tuple[str, bytes, int]]:
        reached = []
        while self._events and (clock_tick is None or self._events[0][0] <= clock_tick):
            reached.append(self._events.popleft())
        out = [(self.status_topic, serialize_message(diagnostic_array(tick_to_ns(tick), statuses)), tick_to_ns(tick))
               for tick, statuses in self._units.by_tick(reached)]
        if self._ahead is not None and (clock_tick is None or self._ahead[0]["t"] <= clock_tick):
            self._reached, self._ahead = self._ahead, None
        if self._reached is not None:
            snapshot, policies = self._reached
            self._reached = None
            scene = scene_markers(frame_model(snapshot, self.orders, policies))
            reset, self._new_episode = self._new_episode, False
            diff = scene_diff({} if reset else self._shown, scene)
            self._shown, self._shown_ns = scene, tick_to_ns(snapshot["t"])
            if diff or reset:
                out.append((self.markers_topic, serialize_message(marker_array(diff, self._shown_ns, reset)),
                            self._shown_ns))
        return out

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
