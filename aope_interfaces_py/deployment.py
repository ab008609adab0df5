"""Which nodes make one deployment: the launcher gives its five nodes one run id (parameter `run_id`).

Every node announces itself (a latched codec.NodeInfoMsg on Topics.nodes: run, pid, role, node, host) and
watches the others' announcements. Two deployments on one ROS domain without an instance namespace share every
topic; requests and answers carry the run id, so each node drops what belongs to another run and says so once
per run id (`Membership.foreign`). A node of the same run and role in another process is a second simulator or a
second agent of the same role: both nodes see each other's announcement and end with EXIT_CONFLICT and a
message naming both. A node that saw the conflict stays in the graph until the other has its announcement too
(`linger`): the other may not have discovered it yet, and would never meet its announcement once it is gone. An agent restarted after a crash meets no announcement of the process it replaces (a new
participant never discovers a dead one), so a restart is no conflict.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable

from rclpy.duration import Duration
from rclpy.node import Node

from aope_interfaces_py.codec import CodecError, NodeInfoMsg, decode_serialized, encode_serialized, message_types
from aope_interfaces_py.qos import LATCHED_QOS, LATCHED_READER_QOS
from aope_interfaces_py.topics import Topics

__all__ = ["CONFLICT_LINGER_S", "EXIT_CONFLICT", "Membership"]

EXIT_CONFLICT = 7
"""Exit code of a node that met a second node of its role in its deployment."""
CONFLICT_LINGER_S = 10.0
"""The longest a node that met a second one of its role waits, before exiting, for the other to have its
announcement (2 s were too short on a loaded machine: the other never learnt of the conflict)."""
_LINGER_POLL_S = 0.05


def _describe(info: NodeInfoMsg) -> str:
    return f"{info.role} {info.node} (pid {info.pid} on {info.host})"


class Membership:
    """This node's membership of the deployment of run `run` as `role` ('sim', 'FR', 'PC', 'PR1' or 'PR2')."""

    def __init__(self, node: Node, topics: Topics, run: int, role: str,
                 on_conflict: Callable[[str], None]) -> None:
        float_array = message_types()[0]
        self.run = run
        self.me = NodeInfoMsg(run=run, pid=os.getpid(), role=role, node=node.get_fully_qualified_name(),
                              host=socket.gethostname() or "localhost")
        self._node = node
        self._topic = topics.nodes
        self._on_conflict = on_conflict
        self._foreign: set[int] = set()
        self._conflict_s: float | None = None
        self._publisher = node.create_publisher(float_array, self._topic, LATCHED_QOS)
        node.create_subscription(float_array, self._topic, self._on_info, LATCHED_READER_QOS, raw=True)
        self._publisher.publish(encode_serialized(self.me))

    def foreign(self, run: int, what: str) -> bool:
        """Whether `run` is another deployment's (its traffic is to be dropped); logged once per run id."""
        if run == self.run:
            return False
        if run not in self._foreign:
            self._foreign.add(run)
            self._node.get_logger().warn(
                f"another deployment (run {run}) shares this node's topics, seen first in {what}: its traffic is "
                f"ignored (this is run {self.run}); --instance or ROS_DOMAIN_ID keep deployments apart")
        return True

    def _on_info(self, message: bytes) -> None:
        try:
            info = decode_serialized(message, NodeInfoMsg)
        except CodecError as error:
            self._node.get_logger().error(f"{self._topic}: announcement ignored: {error}")
            return
        me = self.me
        if self.foreign(info.run, f"the announcement of {_describe(info)} on {self._topic}"):
            return
        if info.role == me.role and (info.pid, info.host) != (me.pid, me.host):
            self._conflict_s = time.monotonic()
            self._on_conflict(f"two {me.role} nodes in the deployment of run {me.run}: {_describe(me)} (this one) "
                              f"and {_describe(info)}; a deployment has one of each")

    def linger(self) -> None:
        """After a conflict, before the node is destroyed: wait (at most CONFLICT_LINGER_S after the conflict)
        until the other node has this announcement: the graph lists its subscription (a second one of this
        node's name), every subscription it lists is matched, and every matched one acknowledged. The middleware
        delivers it; nothing needs to be spun."""
        if self._conflict_s is None:
            return
        node, topic, deadline = self._node, self._topic, self._conflict_s + CONFLICT_LINGER_S
        while time.monotonic() < deadline:
            mine = [e for e in node.get_subscriptions_info_by_topic(topic)
                    if (e.node_name, e.node_namespace) == (node.get_name(), node.get_namespace())]
            if len(mine) >= 2 and self._publisher.get_subscription_count() >= node.count_subscribers(topic):
                self._publisher.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
                return
            time.sleep(_LINGER_POLL_S)
