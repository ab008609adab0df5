"""The live view: a Foxglove WebSocket server (foxglove-sdk) on 127.0.0.1 that serves the simulator node's scene and
unit statuses as they go out on ROS, the same CDR bytes, on channels of the same names with the ros2msg schemas
rosbag2 stores (so one Foxglove layout, aope_sim_node/viz/foxglove_layout.json, shows a bag and the live server).

It binds to the loopback address only. Its clock is the simulator's (broadcast sim time), and a client that
subscribes to the markers gets the whole scene with the next publication (the ROS topic carries only changes).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

from aope_interfaces_py.param_fields import ConfigError
from aope_interfaces_py.topics import TopicSpec
from aope_sim_node.recording.ros_interfaces import message_definition

__all__ = ["LOOPBACK", "LiveServer"]

LOOPBACK = "127.0.0.1"
"""the only address the server binds to"""
_SCHEMA_ENCODING = "ros2msg"
_MESSAGE_ENCODING = "cdr"


class _Subscriptions:
    """foxglove.websocket.ServerListener: notes that a client subscribed to the markers (called on the server's
    thread)."""

    def __init__(self, markers_topic: str) -> None:
        self.markers_topic = markers_topic
        self.new_subscriber = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if channel.topic == self.markers_topic:
            self.new_subscriber.set()


class LiveServer:
    """A foxglove-sdk WebSocket server on LOOPBACK:`port` with one channel per topic of `topics`."""

    def __init__(self, port: int, topics: Sequence[TopicSpec], markers_topic: str) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self._context = foxglove.Context()  # this server's channels only, not the SDK's global ones
        self._channels = {
            spec.name: foxglove.Channel(spec.name, message_encoding=_MESSAGE_ENCODING, context=self._context,
                                        schema=foxglove.Schema(name=spec.type_name, encoding=_SCHEMA_ENCODING,
                                                               data=message_definition(spec.type_name).encode()))
            for spec in topics}
        self._subscriptions = _Subscriptions(markers_topic)
        try:
            self._server = foxglove.start_server(name="aope", host=LOOPBACK, port=port, context=self._context,
                                                 capabilities=[Capability.Time],
                                                 server_listener=self._subscriptions)
        except RuntimeError as error:
            raise ConfigError(f"parameter 'foxglove': no Foxglove server on {LOOPBACK}:{port}: {error}") from None

    @property
    def port(self) -> int:
        return self._server.port

    def take_new_subscriber(self) -> bool:
        """Whether a client subscribed to the markers since the last call (it needs the whole scene)."""
        if not self._subscriptions.new_subscriber.is_set():
            return False
        self._subscriptions.new_subscriber.clear()
        return True

    def log(self, topic: str, payload: bytes, stamp_ns: int) -> None:
        self._channels[topic].log(payload, log_time=stamp_ns)

    def broadcast_time(self, stamp_ns: int) -> None:
        self._server.broadcast_time(stamp_ns)

    def stop(self) -> None:
        self._server.stop()
