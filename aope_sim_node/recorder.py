"""The recorder: a ROS 2 node that writes every AOPE topic and /clock to a rosbag2-conformant MCAP bag directory.

    python -m aope_sim_node.recorder --ros-args -p output:=runs/x [-p orders:=LM] [-r __ns:=/cell2/aope]

It subscribes (raw CDR, the publishers' QoS) to every topic of aope_interfaces_py.topics.Topics.all(), announces
itself on the latched `recorder/ready` topic once every simulator and agent publisher is matched (the simulator
waits for that with wait_for_recorder:=true), and writes the messages through aope_sim_node.bag.BagFileWriter,
taking them in bursts every poll_period_s (the reader queues are 1000 deep per topic; fewer wake-ups disturb the
recorded round trips less). Stamps follow the bags' one rule (aope_sim_node.wire_blocks.stamps_ns): the sim
tick at which the simulator sent the message — the decision's tick for requests, answers and applied decisions,
0 for an episode start, t_end for its end, the value of a /clock message, and the last /clock for the rest.

No loss: every episode end message lists what the simulator published on each topic during the episode; at the
end of the recording the recorder compares those counts with what it recorded of that episode (for /clock, over
the whole recording), writes the result as the `aope.recorder` metadata record and logs it. Exit codes: 0 after
SIGINT/SIGTERM with nothing lost, 1 when messages were lost, 2 bad configuration.

On SIGINT/SIGTERM it keeps recording until no message has arrived for `drain_s` (at most `drain_max_s`), then
finishes the file in a `finally`, so messages still in flight when the deployment stops are kept.
"""

from __future__ import annotations

import os
import signal
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock as ClockMsg

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AgentId, tick_to_ns
from aope_interfaces_py.params import ConfigError, config_field, declare_config, init_ros
from aope_interfaces_py.qos import LATCHED_QOS, PROFILES
from aope_interfaces_py.topics import AOPE_NAMESPACE, CLOCK_TYPE, RECORDER_NODE, Topics
from aope_sim_node.bag import BagError, BagFileWriter, OfferedQos, TopicSpec, write_bag_metadata
from aope_sim_node.bag_episodes import RECORDER_METADATA, write_replay_data
from aope_sim_node.orders import OrderDataError, OrderSet, load_orders
from aope_sim_node.wire_blocks import LayoutCache, decision_tick

__all__ = ["EXIT_CONFIG", "EXIT_LOST", "LossCheck", "RecorderConfig", "RecorderNode", "main"]

EXIT_LOST = 1
EXIT_CONFIG = 2
_READY_CHECK_PERIOD_S = 0.05
_CLOCK_STAMP = struct.Struct("<iI")
_ONE_VALUE = struct.Struct("<d")
_THREE_VALUES = struct.Struct("<ddd")
_EPISODE_KINDS = frozenset(("decision_request", "action", "decision_applied", "episode_start", "episode_end"))
"""The message kinds that carry an episode uid."""
Uid = tuple[int, int, int]


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters (one ROS parameter per field)."""

    output: str = config_field("", "bag directory to create (it must not exist yet, or be empty)")
    orders: str = config_field("", "order set of the run, attached to the bag for replay ('' = none): LM | HM | ...")
    locations: str = config_field("", "storage-location file, for orders:=PATH.csv")
    zstd_level: int = config_field(1, "zstd level of the chunks", minimum=-7, maximum=19)
    chunk_bytes: int = config_field(1 << 20, "uncompressed bytes per chunk", minimum=4096)
    poll_period_s: float = config_field(0.1, "sleep between bursts of taking the waiting messages (the reader "
                                        "queues hold 1000 per topic)", minimum=0.0, maximum=0.5)
    drain_s: float = config_field(0.3, "after SIGINT/SIGTERM, stop once no message came for this long", minimum=0.0)
    drain_max_s: float = config_field(5.0, "after SIGINT/SIGTERM, stop after this long in any case", minimum=0.0)

    def __post_init__(self) -> None:
        if not self.output:
            raise ConfigError("parameter 'output' is required: the bag directory to write")

    def load_orders(self) -> OrderSet | None:
        if not self.orders:
            return None
        return load_orders(self.orders, locations=self.locations or None)


class LossCheck:
    """Recorded messages per (episode uid, topic) against each episode end's published counts."""

    def __init__(self, clock_topic: str) -> None:
        self.clock_topic = clock_topic
        self.recorded: dict[tuple[Uid, str], int] = {}
        self.totals: dict[str, int] = {}
        self.published: dict[Uid, dict[str, int]] = {}

    def count(self, uid: Uid | None, topic: str) -> None:
        self.totals[topic] = self.totals.get(topic, 0) + 1
        if uid is not None:
            self.recorded[(uid, topic)] = self.recorded.get((uid, topic), 0) + 1

    def episode_end(self, uid: Uid, published: dict[str, int]) -> None:
        self.published[uid] = published

    def report(self) -> dict[str, str]:
        """lost_messages, episodes_checked and, per topic with losses, 'published/recorded'."""
        lost: dict[str, tuple[int, int]] = {}
        clocks_published = 0
        for uid, published in self.published.items():
            for topic, count in published.items():
                if topic == self.clock_topic:
                    clocks_published += count
                    continue
                recorded = self.recorded.get((uid, topic), 0)
                if recorded < count:
                    before = lost.get(topic, (0, 0))
                    lost[topic] = (before[0] + count, before[1] + recorded)
        clocks_recorded = self.totals.get(self.clock_topic, 0)
        if clocks_recorded < clocks_published:
            lost[self.clock_topic] = (clocks_published, clocks_recorded)
        report = {
            "lost_messages": str(sum(published - recorded for published, recorded in lost.values())),
            "episodes_checked": str(len(self.published)),
        }
        report.update({f"lost.{topic}": f"{published}/{recorded}" for topic, (published, recorded) in lost.items()})
        return report


class RecorderNode(Node):
    """Records the deployment's topics; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(RECORDER_NODE, namespace=f"/{AOPE_NAMESPACE}")
        self.config = declare_config(self, RecorderConfig)
        namespace = self.get_namespace()
        if not namespace.endswith(f"/{AOPE_NAMESPACE}"):
            raise ConfigError(f"node namespace {namespace!r} must end in /{AOPE_NAMESPACE}")
        self.topics = Topics(namespace[: -len(AOPE_NAMESPACE) - 1])
        self.orders = self.config.load_orders()
        directory = Path(self.config.output)
        if directory.exists() and any(directory.iterdir()):
            raise ConfigError(f"parameter 'output': {directory} is not empty (a bag is written into a new directory)")
        self.directory = directory
        self.loss = LossCheck(self.topics.clock)
        self.last_message_s = time.monotonic()
        self.received = 0
        self._clock_ns = 0
        self._request_ticks: dict[tuple[Uid, int], int] = {}
        """Sim tick of each pending request, to stamp its answer."""
        self._layouts = LayoutCache()
        self._starts: list[codec.EpisodeStartMsg] = []
        self._channels: dict[str, int] = {}
        self._topic_subscriptions: dict[str, Any] = {}
        self._awaited = [*(self.topics.request(a) for a in AgentId), *(self.topics.action(a) for a in AgentId),
                         self.topics.applied, self.topics.episode_start, self.topics.episode_end, self.topics.clock]
        """Topics whose publishers must be matched before the recorder announces that it is ready."""
        self.writer = BagFileWriter(directory / f"{directory.name}_0.mcap", zstd_level=self.config.zstd_level,
                                    chunk_bytes=self.config.chunk_bytes).start()
        try:
            self._subscribe()
        except BaseException:
            self.writer.finish()  # never leave a file without its summary
            raise
        self.get_logger().info(f"config {self.config}; recording {len(self._channels)} topics to {directory}")

    def _subscribe(self) -> None:
        float_array = codec.message_types()[0]
        for spec in self.topics.all():
            message_type = ClockMsg if spec.type_name == CLOCK_TYPE else float_array
            profile = PROFILES[spec.qos]
            self._channels[spec.name] = self.writer.add_topic(
                TopicSpec(spec.name, spec.type_name, OfferedQos.from_profile(profile)))
            self._topic_subscriptions[spec.name] = self.create_subscription(
                message_type, spec.name, lambda data, topic=spec.name: self._on_message(topic, data), profile, raw=True)
        self._ready_pub = self.create_publisher(float_array, self.topics.recorder_ready, LATCHED_QOS)
        self._ready_timer = self.create_timer(_READY_CHECK_PERIOD_S, self._check_ready,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _check_ready(self) -> None:
        if any(self._topic_subscriptions[topic].get_publisher_count() == 0 for topic in self._awaited):
            return
        self._ready_timer.cancel()
        self._ready_pub.publish(codec.encode(codec.ReadyMsg(pid=os.getpid(), role="recorder",
                                                            node=self.get_fully_qualified_name())))
        self.get_logger().info("every simulator and agent publisher is matched: ready")

    def _on_message(self, topic: str, data: bytes) -> None:
        self.last_message_s = time.monotonic()
        self.received += 1
        uid, tick = self._inspect(topic, data)
        stamp = tick_to_ns(tick) if tick is not None else self._clock_ns
        self.writer.write(self._channels[topic], stamp, stamp, data)
        self.loss.count(uid, topic)

    def _inspect(self, topic: str, data: bytes) -> tuple[Uid | None, int | None]:
        """(episode uid, sim tick) of a message; (None, None) for what carries neither, malformed ones included
        (they are recorded as they were sent)."""
        if topic == self.topics.clock:
            seconds, nanoseconds = _CLOCK_STAMP.unpack_from(data, 4)
            self._clock_ns = seconds * 1_000_000_000 + nanoseconds
            return None, self._clock_ns // tick_to_ns(1)
        try:
            layout = self._layouts.layout(data)
            kind = layout.text("msg")
            if kind not in _EPISODE_KINDS:
                return None, None
            run, episode, seed = _THREE_VALUES.unpack_from(data, layout.value_offset("run"))
            uid: Uid = (int(run), int(episode), int(seed))
            if kind == "episode_start":
                values = np.frombuffer(data, dtype="<f8", offset=len(layout.prefix))
                self._starts.append(codec.decode(layout.ros_message(values), codec.EpisodeStartMsg))
                return uid, 0
            if kind == "episode_end":
                values = np.frombuffer(data, dtype="<f8", offset=len(layout.prefix))
                end = codec.decode(layout.ros_message(values), codec.EpisodeEndMsg)
                self.loss.episode_end(uid, end.published)
                return uid, end.t_end
            (k,) = _ONE_VALUE.unpack_from(data, layout.value_offset("k"))
            if kind == "action":
                return uid, self._request_ticks.get((uid, int(k)))
            (agent,) = _ONE_VALUE.unpack_from(data, layout.value_offset("agent"))
            (frame,) = _ONE_VALUE.unpack_from(data, layout.value_offset("frame"))
        except (codec.CodecError, ValueError, struct.error):
            return None, None
        tick = decision_tick(int(agent), int(k), int(frame))
        if kind == "decision_request":
            self._request_ticks[(uid, int(k))] = tick
        else:
            self._request_ticks.pop((uid, int(k)), None)
        return uid, tick

    def finish(self) -> dict[str, str]:
        """Check for losses, write the report and the replay data, finish the file and write metadata.yaml."""
        report = self.loss.report()
        try:
            self.writer.add_metadata(RECORDER_METADATA, report)
            self._write_replay_data()
        finally:
            info = self.writer.finish()
            write_bag_metadata(self.directory, [info])
        lost = int(report["lost_messages"])
        log = self.get_logger().error if lost else self.get_logger().info
        details = ", ".join(f"{key[5:]} {value}" for key, value in report.items() if key.startswith("lost."))
        log(f"recorded {info.message_count} messages of {report['episodes_checked']} finished episodes to "
            f"{self.directory}: {lost} lost" + (f" (published/recorded: {details})" if details else ""))
        return report

    def _write_replay_data(self) -> None:
        orders = self.orders
        if orders is not None and any(start.orders_sha256 != orders.sha256 for start in self._starts):
            self.get_logger().error(f"parameter 'orders' {orders.name} ({orders.sha256}) is not the order set of "
                                    "the recorded episodes: no order data attached")
            orders = None
        write_replay_data(self.writer, orders, {
            "run": ",".join(sorted({str(start.run) for start in self._starts})),
            "seeds": ",".join(str(start.seed) for start in self._starts),
            "sim_version": ",".join(sorted({start.sim_version for start in self._starts})),
            "policies": ";".join(sorted({",".join(f"{k}={v}" for k, v in start.policies.items())
                                         for start in self._starts})),
        })


class _StopRequest:
    """SIGINT/SIGTERM set a flag instead of shutting rclpy down, so the recorder can drain in-flight messages."""

    def __init__(self) -> None:
        self.requested_s: float | None = None
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, self._handle)

    def _handle(self, number: int, frame: FrameType | None) -> None:
        if self.requested_s is None:
            self.requested_s = time.monotonic()


def _spin_until_drained(executor: Any, node: RecorderNode, stop: _StopRequest) -> None:
    """Take messages in bursts: sleep poll_period_s while the (deep) reader queues fill, then take everything that
    is waiting. Fewer wake-ups keep the recorder out of the way of the lockstep round trips it records."""
    config = node.config
    while True:
        time.sleep(config.poll_period_s)
        while True:
            received = node.received
            executor.spin_once(timeout_sec=0)
            if node.received == received:
                break
        if stop.requested_s is None:
            continue
        now = time.monotonic()
        if now - node.last_message_s >= config.drain_s or now - stop.requested_s >= config.drain_max_s:
            return


def main(argv: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM; returns the exit code."""
    if init_ros("aope_recorder", argv, signal_handler_options=SignalHandlerOptions.NO) is None:
        return EXIT_CONFIG
    stop = _StopRequest()
    node: RecorderNode | None = None
    code = 0
    try:
        node = RecorderNode()
        executor = EventsExecutor()
        executor.add_node(node)
        _spin_until_drained(executor, node, stop)
    except (ConfigError, OrderDataError, BagError, ValueError) as error:
        print(f"aope_recorder: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            report = node.finish()
            code = EXIT_LOST if int(report["lost_messages"]) else 0
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
