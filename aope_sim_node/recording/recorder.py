"""The recorder: a ROS 2 node that writes every AOPE topic and /clock to a rosbag2-conformant MCAP bag directory.

    python -m aope_sim_node.recording.recorder --ros-args -p output:=runs/x [-p orders:=LM] [-r __ns:=/cell2/aope]

It subscribes (raw CDR, the publishers' QoS) to every topic of aope_interfaces_py.topics.Topics.all() (the nodes'
health on diagnostics among them) and to the `extra_topics` (topics of the standard types
aope_interfaces_py.topic_kinds knows, e.g. diagnostics), announces
itself to the simulators started on this machine (aope_interfaces_py.domain.announce_recorder) and on the latched
`recorder/ready` topic once every simulator and agent publisher is matched (a simulator that knows of a recorder,
from that announcement or as a publisher on the topic, waits for it before its first episode, and with
wait_for_recorder:=true for one in any case), withdraws the announcement when they are gone (a recorder
outliving a deployment waits again for the next one), and writes the messages through
aope_sim_node.recording.bag_writer.BagFileWriter,
taking them in bursts every poll_period_s (the reader queues are 1000 deep per topic; fewer wake-ups disturb the
recorded round trips less). Composed with the simulator in one process (aope_sim_node.recording.composed, what
launch.sh --record runs), it gets the per-decision topics through deliver() instead of subscriptions, and
records them the same way, in bursts every 0.5 s (ComposedRecorderConfig). Stamps follow the bags' one rule
(aope_sim_node.recording.stamps.stamps_ns): the sim tick at which the simulator sent the message — the decision's
tick for requests, answers and applied decisions, 0 for an episode start, t_end for its end, the value of a
/clock message, and the last /clock for the rest; each topic as its kind says (topic_kinds.TopicKind.stamp:
header.stamp for diagnostics, the first marker's for markers). The per-message work on the decisions (recognising the
layout, reading the uid, stamping, pairing an answer with its request, grouping a burst by message size) runs in
the compiled core, stamps.DecisionStamper, without the GIL: the simulator's thread of the composed recorder
goes on meanwhile. Each burst is written episode by episode (chunking.EpisodeChunks), so that a bag cut short
keeps every episode that ended before the cut.

Crash safety: the order data (parameter `orders`) is attached at the start of the file, and each episode's
start message, which carries its seed, comes before its other messages. After a burst that completes an episode
(its end and every message the end counts recorded), the file is flushed and synced (BagFileWriter.flush, on the
recorder's thread), and only then is the episode reported: composed, the simulator writes and prints its result
(when_recorded); standalone, the recorder logs `episode E seed S (run R): in the bag file`. So a recorder killed
at any moment leaves a bag whose salvage read keeps every episode reported, and can re-simulate it.

No loss: every episode end message lists what the simulator published and received (the agents' answers) on each
topic during the episode; at the end of the recording the recorder compares those counts with what it recorded of
that episode (for /clock, over the whole recording), writes the result as the `aope.recorder` metadata record and
logs it, with the episodes recorded in part but without their end (a recording started or stopped mid-episode, or
a lost end: the counts were in it). Exit codes: 0 after SIGINT/SIGTERM with every recorded episode complete, 1
when messages were lost or an episode lacks its end (recording_incomplete), 2 bad configuration.

On SIGINT/SIGTERM it keeps recording until no message (the nodes' health aside) has arrived for `drain_s` (at
most `drain_max_s`), with at least one burst begun after the stop, then finishes the file in a `finally`, so
messages still in flight when the deployment stops are kept.

Composed with split_requests:=true (launch.sh --serve --record DIR --bag-per-request), `output` is a directory of
bags: the recording goes into output/recording, and when the simulator's last episode of a run_episodes request
has ended (before it says so on run_episodes_done, which carries the bag's path) that bag is finished, loss
check included, and becomes output/request_<id>; the recording goes on in a new output/recording. Each request's
bag holds its episodes whole, and what else came since the bag before (announcements).
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import resource
import signal
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.cli import check_output_directory
from aope_interfaces_py.diagnostics import UnitStatus
from aope_interfaces_py.domain import announce_recorder
from aope_interfaces_py.health import NodeHealth, start_health_reports
from aope_interfaces_py.memtrace import EpisodeSnapshots
from aope_interfaces_py.param_fields import ConfigError, config_field
from aope_interfaces_py.params import declare_config, init_ros
from aope_interfaces_py.qos import LATCHED_QOS, PROFILES
from aope_interfaces_py.topic_kinds import ANSWERS, Counted, Stamp, TopicKind, topic_kind
from aope_interfaces_py.topics import FLOAT64_MULTI_ARRAY_TYPE, AOPE_NAMESPACE, RECORDER_NODE, Topics
from aope_interfaces_py.topics import TopicSpec as NamedTopic
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.chunking import CHUNK_BYTES, EPISODE_BODY, EPISODE_END, EPISODE_START, EpisodeChunks
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.rosbag2_metadata import OfferedQos, TopicSpec, write_bag_metadata
from aope_sim_node.recording.bag_episodes import RECORDER_METADATA, BagEpisodes, read_episodes
from aope_sim_node.recording.recovery import bag_file_name, recover_bag
from aope_sim_node.recording.replay_data import REPLAY_METADATA, replay_metadata, write_replay_data
from aope_sim_node.sim.orders import OrderDataError, OrderSet, load_orders
from aope_interfaces_py.wire_layout import CLOCK_MESSAGE_BYTES, LayoutCache, stamp_ns_of
from aope_sim_node.recording.stamps import DecisionStamper, stamps_ns, ticks_of
from aope_sim_node.recording.wire_blocks import decode_block

__all__ = ["EXIT_CONFIG", "EXIT_LOST", "ComposedRecorderConfig", "LossCheck", "RecorderConfig", "RecorderNode",
           "StopFlag", "main", "recording_incomplete", "spin_until_drained"]

EXIT_LOST = 1
EXIT_CONFIG = 2
_READY_CHECK_PERIOD_S = 0.05
CURRENT_BAG = "recording"
"""split_requests: the bag being written, under `output`"""
_SHORT_PERIOD_S = 0.1
"""The longest sleep between bursts before the recorder is ready and once it is stopping."""
_ANSWER_HOLD_S = 1.0
"""How long an answer whose request has not been taken yet waits for it (the request comes from the simulator, the
answer from an agent: a loaded machine may deliver them to a standalone recorder the other way round)."""
Uid = tuple[int, int, int]


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters (one ROS parameter per field)."""

    output: str = config_field("", "bag directory to create (it must not exist yet, or be empty)")
    orders: str = config_field("", "order set of the run, attached to the bag for replay ('' = none): LM | HM | ...")
    locations: str = config_field("", "storage-location file, for orders:=PATH.csv")
    t_ofs: float = config_field(0.0, "t_ofs in ksec of the terminal reward, attached with the orders (0 = the order "
                                "set's own; the simulator's value)", minimum=0.0)
    zstd_level: int = config_field(1, "zstd level of the chunks", minimum=-7, maximum=19)
    chunk_bytes: int = config_field(CHUNK_BYTES, "uncompressed bytes per chunk", minimum=4096)
    poll_period_s: float = config_field(0.1, "sleep between bursts of taking the waiting messages (the reader "
                                        "queues hold 1000 per topic)", minimum=0.0, maximum=0.5)
    drain_s: float = config_field(0.3, "after SIGINT/SIGTERM, stop once no message came for this long", minimum=0.0)
    drain_max_s: float = config_field(5.0, "after SIGINT/SIGTERM, stop after this long in any case", minimum=0.0)
    extra_topics: str = config_field("", "more topics to record, 'NAME=pkg/msg/Type' separated by ',': of the types "
                                     "of aope_interfaces_py.topic_kinds (e.g. /diagnostics=diagnostic_msgs/msg/"
                                     "DiagnosticArray), subscribed with the 'episode' QoS")
    restarts: int = config_field(0, "times the supervisor restarted this recorder (launch.sh --respawn; in its "
                                    "health): > 0 continues the bag in `output` with a file of its own, after "
                                    "recovering the files its predecessor's death cut short (recording.recovery)",
                                 minimum=0)

    def __post_init__(self) -> None:
        if not self.output:
            raise ConfigError("parameter 'output' is required: the bag directory to write")
        self.extra_topic_specs()

    def extra_topic_specs(self) -> tuple[NamedTopic, ...]:
        """The extra_topics (ConfigError names a malformed entry or a type of no topic kind)."""
        specs = []
        for entry in filter(None, (part.strip() for part in self.extra_topics.split(","))):
            name, equals, type_name = entry.partition("=")
            if not equals or not name.startswith("/") or type_name.count("/") != 2:
                raise ConfigError(f"parameter 'extra_topics': {entry!r} is not 'NAME=pkg/msg/Type'")
            try:
                topic_kind(name, type_name)
            except ValueError as error:
                raise ConfigError(f"parameter 'extra_topics': {error}") from None
            specs.append(NamedTopic(name, type_name, "episode"))
        return tuple(specs)

    def load_orders(self) -> OrderSet | None:
        if not self.orders:
            return None
        return load_orders(self.orders, locations=self.locations or None, t_ofs=self.t_ofs or None)


@dataclass(frozen=True)
class ComposedRecorderConfig(RecorderConfig):
    """The recorder's parameters in the simulator's process (aope_sim_node.recording.composed): its per-decision messages
    are handed over in-process, not kept in reader queues, so it takes them in longer bursts — each burst costs
    the simulator's process a few ms of CPU whatever its size (measured: 0.5 s instead of 0.1 s between bursts
    takes the recording's overhead on the episode wall time from +11 % to +3 %)."""

    poll_period_s: float = config_field(0.5, "sleep between bursts of taking the waiting messages (the per-decision "
                                        "ones come in-process; the announcements' reader queues hold 1000)",
                                        minimum=0.0, maximum=2.0)
    split_requests: bool = config_field(False, "one bag per run_episodes request: output/request_<id>, finished "
                                               "when the request's last episode has ended (the rest in "
                                               "output/recording)")


class LossCheck:
    """Recorded messages per (episode uid, topic) against what each episode end says the simulator sent and received
    in the episode (codec.EpisodeEndMsg.message_counts), for the topics whose kind is counted per episode; over the
    whole recording for those counted per bag (/clock: topic_kinds.Counted)."""

    def __init__(self, kinds: dict[str, TopicKind]) -> None:
        self.kinds = kinds
        """the kind of each recorded topic"""
        self.recorded: dict[tuple[Uid, str], int] = {}
        self.totals: dict[str, int] = {}
        self.expected: dict[Uid, dict[str, int]] = {}
        self.seen: set[Uid] = set()
        """the episodes of which a message was recorded (settled ones aside)"""
        self.settled: dict[Uid, None] = {}
        """the last SETTLED_KEPT episodes found whole and let go of (settle), oldest first: a late message of one
        of them (a duplicate answer) is counted nowhere"""
        self._settled_count = 0
        self._settled_per_bag: dict[str, int] = {}
        """per topic counted per bag (/clock), the messages the settled episodes' ends counted"""

    SETTLED_KEPT = 1024

    def count(self, topic: str, messages: int, uid_runs: list[tuple[Uid, int]]) -> None:
        """Count recorded messages of a topic: `messages` in all, of which uid_runs give ((run, episode, seed),
        count) per run of one episode's messages (those without a uid are in no run)."""
        self.totals[topic] = self.totals.get(topic, 0) + messages
        for uid, count in uid_runs:
            if uid in self.settled:
                continue
            key = (uid, topic)
            self.recorded[key] = self.recorded.get(key, 0) + count
            self.seen.add(uid)

    def episode_end(self, uid: Uid, expected: dict[str, int]) -> None:
        """An episode's end was recorded, with its messages per topic (EpisodeEndMsg.message_counts)."""
        self.expected[uid] = expected

    def whole(self, uid: Uid) -> bool:
        """Whether every message of the ended episode `uid` that its end counts per episode is recorded (/clock
        aside: its messages carry no uid)."""
        return all(self.recorded.get((uid, topic), 0) >= count for topic, count in self.expected[uid].items()
                   if self._counted(topic) is Counted.PER_EPISODE)

    def _counted(self, topic: str) -> Counted:
        kind = self.kinds.get(topic)
        return (topic_kind(topic) if kind is None else kind).counted

    def count_earlier(self, bag: BagEpisodes) -> None:
        """Count the messages of a file the recorder this one replaces wrote into the bag (read with
        read_episodes), so that the report covers the whole bag: an episode it began is checked whole."""
        for topic, total in bag.topic_counts.items():
            self.count(topic, total, [(record.uid, record.topic_counts[topic]) for record in bag.episodes
                                      if topic in record.topic_counts])
        for record in bag.episodes:
            if record.end is not None:
                self.episode_end(record.uid, record.end.message_counts())

    def settle(self, uid: Uid) -> None:
        """Let go of the counts of the whole episode `uid` (nothing of it is lost but what the per-bag totals tell):
        a recording of days holds per episode only its place among the SETTLED_KEPT last ones, not ~8 kB of counts
        per (episode, topic) until the bag is finished."""
        expected = self.expected.pop(uid)
        self._settled_count += 1
        for topic, count in expected.items():
            if self._counted(topic) is Counted.PER_BAG:
                self._settled_per_bag[topic] = self._settled_per_bag.get(topic, 0) + count
            self.recorded.pop((uid, topic), None)
        self.seen.discard(uid)
        self.settled[uid] = None
        if len(self.settled) > self.SETTLED_KEPT:
            del self.settled[next(iter(self.settled))]

    def report(self) -> dict[str, str]:
        """lost_messages, episodes_checked, episodes_unfinished (recorded in part, but no end recorded: stopped
        mid-episode, or the end was lost — which no counts can tell) and, per topic with losses,
        'expected/recorded'."""
        lost: dict[str, tuple[int, int]] = {}
        per_bag = dict(self._settled_per_bag)
        for uid, expected in self.expected.items():
            for topic, count in expected.items():
                counted = self._counted(topic)
                if counted is Counted.PER_BAG:
                    per_bag[topic] = per_bag.get(topic, 0) + count
                    continue
                recorded = self.recorded.get((uid, topic), 0)
                if counted is Counted.PER_EPISODE and recorded < count:
                    before = lost.get(topic, (0, 0))
                    lost[topic] = (before[0] + count, before[1] + recorded)
        for topic, expected_total in per_bag.items():
            recorded_total = self.totals.get(topic, 0)
            if recorded_total < expected_total:
                lost[topic] = (expected_total, recorded_total)
        report = {
            "lost_messages": str(sum(expected - recorded for expected, recorded in lost.values())),
            "episodes_checked": str(len(self.expected) + self._settled_count),
            "episodes_unfinished": str(len(self.seen - set(self.expected))),
        }
        report.update({f"lost.{topic}": f"{expected}/{recorded}" for topic, (expected, recorded) in lost.items()})
        return report


@dataclass
class _StartsRecorded:
    """What the bag's replay data says of the episode starts recorded (not the messages: a recording of days)."""

    runs: set[int] = field(default_factory=set)
    seeds: array = field(default_factory=lambda: array("q"))
    """in the order recorded"""
    sim_versions: set[str] = field(default_factory=set)
    policies: set[str] = field(default_factory=set)
    """each start's 'AGENT=policy,...'"""
    orders_sha256: set[str] = field(default_factory=set)

    def add(self, start: codec.EpisodeStartMsg) -> None:
        self.runs.add(start.run)
        self.seeds.append(start.seed)
        self.sim_versions.add(start.sim_version)
        self.policies.add(",".join(f"{k}={v}" for k, v in start.policies.items()))
        self.orders_sha256.add(start.orders_sha256)


def _message_class(type_name: str) -> Any:
    """The Python message class of a ROS type 'pkg/msg/Type'."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def recording_incomplete(report: dict[str, str]) -> int:
    """Lost messages and unfinished episodes of a LossCheck report: a recording is complete when this is 0."""
    return int(report["lost_messages"]) + int(report["episodes_unfinished"])


class RecorderNode(Node):
    """Records the deployment's topics; see the module docstring."""

    def __init__(self, in_process_topics: Collection[str] = (),
                 config_class: type[RecorderConfig] = RecorderConfig) -> None:
        """`in_process_topics` come through deliver() from a node of this process instead of a subscription."""
        super().__init__(RECORDER_NODE, namespace=f"/{AOPE_NAMESPACE}", enable_rosout=False)
        self.config = declare_config(self, config_class)
        self.announced_ready = False
        namespace = self.get_namespace()
        if not namespace.endswith(f"/{AOPE_NAMESPACE}"):
            raise ConfigError(f"node namespace {namespace!r} must end in /{AOPE_NAMESPACE}")
        self.topics = Topics(namespace[: -len(AOPE_NAMESPACE) - 1])
        self.orders = self.config.load_orders()
        self.output = Path(self.config.output)
        try:
            check_output_directory("parameter 'output'", str(self.output), new=not self.config.restarts)
        except ValueError as error:
            raise ConfigError(str(error)) from None
        self.split_requests = isinstance(self.config, ComposedRecorderConfig) and self.config.split_requests
        self.incomplete_bags: list[Path] = []
        """split_requests: the request bags finished with losses or unfinished episodes"""
        self._on_recorded: dict[Uid, Callable[[], None]] = {}
        """per episode uid, what reports it once it is in the bag file (when_recorded)"""
        self._lock = threading.RLock()
        """held by a burst and by finishing a bag: the simulator's thread finishes request bags"""
        self._layouts = LayoutCache()
        self.last_message_s = time.monotonic()
        self._clock_ns = 0
        self._stamper = DecisionStamper(self._layouts)
        self._channels: dict[str, int] = {}
        self._topic_subscriptions: dict[str, Any] = {}
        self._in_process = frozenset(in_process_topics)
        known = self.topics.all()
        self._specs = (*known, *(spec for spec in self.config.extra_topic_specs()
                                 if spec.name not in {topic.name for topic in known}))  # e.g. /diagnostics
        self._kinds = {spec.name: topic_kind(spec.name, spec.type_name) for spec in self._specs}
        """the kind of each topic recorded (aope_interfaces_py.topic_kinds: how it is stamped and checked)"""
        self._waiting: dict[str, deque[bytes]] = {spec.name: deque() for spec in self._specs}
        """Per topic, messages handed over in-process or taken by the executor, for the next burst (deques:
        appends and pops are atomic, so deliver() may run on any thread)."""
        self._held: dict[str, list[tuple[bytes, float]]] = {}
        """Per answer topic, answers held back for their request (_ANSWER_HOLD_S), with the time each was taken."""
        self._last_latched: dict[str, bytes] = {}
        """per latched topic, the last sample recorded: DDS hands it out again when a writer matches anew"""
        self._awaited = self.topics.per_episode()
        """Topics whose publishers must be matched before the recorder announces that it is ready."""
        unknown = self._in_process - set(self._waiting)
        if unknown:
            raise ConfigError(f"in-process topics {sorted(unknown)} are not AOPE topics")
        self._snapshots = None if self._in_process else EpisodeSnapshots.from_env(RECORDER_NODE)
        """the standalone recorder's (the composed one's process is the simulator's, which dumps them)"""
        self._episodes_ended = 0
        self._start_bag(self.output / CURRENT_BAG if self.split_requests else self.output)
        try:
            self._subscribe()
        except BaseException:
            self.writer.finish()  # never leave a file without its summary
            raise
        if not self._in_process:  # the composed recorder's process reports as the simulator
            self.health = NodeHealth(self.get_fully_qualified_name(), restarts=self.config.restarts)
            start_health_reports(self, self.topics.diagnostics, self._health_status)
        self.get_logger().info(f"config {self.config}; recording {len(self._channels)} topics to {self.directory}")

    def _start_bag(self, directory: Path) -> None:
        """Begin a bag (restarts > 0: continue it): its file, its channels (one per topic) and its episodes'
        bookkeeping."""
        self.directory = directory
        specs = {spec.name: TopicSpec(spec.name, spec.type_name, OfferedQos.from_profile(PROFILES[spec.qos]))
                 for spec in self._specs}
        self._earlier_files = (recover_bag(directory, specs, self.orders, self.config.zstd_level)
                               if self.config.restarts else [])
        """the files of the bag written before this recorder's (restarts > 0), recovered"""
        self.writer = BagFileWriter(bag_file_name(directory, len(self._earlier_files)),
                                    zstd_level=self.config.zstd_level, chunk_bytes=self.config.chunk_bytes,
                                    fsync=True).start()
        for spec in self._specs:
            self._channels[spec.name] = self.writer.add_topic(specs[spec.name])
        # the order data first, on disk before any episode: a bag cut short can still be re-simulated
        write_replay_data(self.writer, self.orders, {})
        self.writer.flush()
        self._unreported: list[Uid] = []
        """the episodes whose end was recorded, not yet reported as in the file (_report_recorded)"""
        self.loss = LossCheck(self._kinds)
        for earlier in self._earlier_files:
            self.loss.count_earlier(read_episodes(directory / earlier.path))
        self._starts = _StartsRecorded()
        self._announced: dict[str, dict[str, dict[str, str]]] = {}
        """agent → policy id → its provenance ({"policy_id"} and, for a policy read from files, "spec", "path"),
        from the policy announcements recorded"""
        self._episode_starts: list[Uid] = []
        """the uids of the episode starts recorded, in order, from that of the episode the last /clock belonged to"""
        self._clock_position = -1
        """the index in _episode_starts of the episode the last /clock belonged to (−1: none known)"""

    def finish_request_bag(self, request_id: int) -> str:
        """split_requests, on the simulator's thread once a request's last episode has ended (everything of it is
        handed over): finish the bag as output/request_<id> and go on in a new one; returns the finished bag."""
        with self._lock:
            self.take_waiting()
            report = self.finish()
            final = self.output / f"request_{request_id}"
            repeat = 1
            while final.exists():  # a request id used again
                final, repeat = self.output / f"request_{request_id}.{repeat}", repeat + 1
            self.directory.rename(final)
            if recording_incomplete(report):
                self.incomplete_bags.append(final)
            self._start_bag(self.output / CURRENT_BAG)
        return str(final.resolve())

    def _subscribe(self) -> None:
        float_array = codec.message_types()[0]
        for spec in self._specs:
            message_type = float_array if spec.type_name == FLOAT64_MULTI_ARRAY_TYPE else _message_class(spec.type_name)
            profile = PROFILES[spec.qos]
            if spec.name in self._in_process:
                continue
            if spec.qos == "latched":
                self._last_latched[spec.name] = b""
            self._topic_subscriptions[spec.name] = self.create_subscription(
                message_type, spec.name, lambda data, topic=spec.name: self._on_message(topic, data), profile, raw=True)
        self._ready_pub = self.create_publisher(float_array, self.topics.recorder_ready, LATCHED_QOS)
        self._ready_timer = self.create_timer(_READY_CHECK_PERIOD_S, self._check_ready,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _check_ready(self) -> None:
        matched = all(self._topic_subscriptions[topic].get_publisher_count() > 0 for topic in self._awaited
                      if topic not in self._in_process)
        if matched == self.announced_ready:
            return
        self.announced_ready = matched
        if matched:
            self._ready_pub.publish(codec.encode(codec.ReadyMsg(pid=os.getpid(), role="recorder",
                                                                node=self.get_fully_qualified_name())))
            self.get_logger().info("every simulator and agent publisher is matched: ready")
            return
        # the deployment is gone: withdraw the latched announcement (a new publisher holds none), so that the next
        # simulator waits until this recorder has matched it too
        float_array = codec.message_types()[0]
        self.destroy_publisher(self._ready_pub)
        self._ready_pub = self.create_publisher(float_array, self.topics.recorder_ready, LATCHED_QOS)
        self.get_logger().info("a simulator or agent publisher is gone: not ready until it is matched again")

    def _health_status(self) -> UnitStatus:
        self.health.decisions = sum(self.loss.totals.values())
        lost = int(self.loss.report()["lost_messages"])
        return self.health.status(time.monotonic(), with_latency=False,
                                  trouble=f"{lost} messages lost in the episodes ended so far" if lost else "",
                                  extra={"episodes": self._episodes_ended, "lost": lost, "bag": str(self.directory)})

    def when_recorded(self, uid: Uid, report: Callable[[], None]) -> None:
        """Call report() once episode `uid` is in the bag file — its end and every message the end counts recorded,
        written and synced — on the recorder's thread, or at the latest when the bag is finished (then also when
        messages of it were lost). Call it before the episode's end is delivered. An ended episode nobody asked
        about is logged instead."""
        self._on_recorded[uid] = report

    def deliver(self, topic: str, payload: bytes) -> None:
        """Hand over a message sent or received by a node of this process (any thread): recorded with the next
        burst."""
        self._waiting[topic].append(payload)

    def take_waiting(self) -> None:
        """Record every message waiting, topic by topic in Topics.all() order: an agent's requests before its
        answers, which are stamped with their request's tick. The queues are emptied in the reverse order, so
        that every answer taken has its request taken too when the request was delivered first; an answer whose
        request is not in yet is held back for it (_ANSWER_HOLD_S at most; a bag's last burst holds nothing). The
        burst is written episode by episode (chunking.EpisodeChunks)."""
        with self._lock:
            self._take_waiting()

    def _take_waiting(self, final: bool = False) -> None:
        """`final`: the last burst of a bag, which holds nothing back."""
        taken: dict[str, list[bytes]] = {}
        for topic in reversed(self._channels):
            waiting = self._waiting[topic]
            messages = taken[topic] = [payload for payload, _ in self._held.get(topic, ())]
            messages += [waiting.popleft() for _ in range(len(waiting))]
            subscription = self._topic_subscriptions.get(topic)
            if subscription is None:
                continue
            with subscription.handle:
                while (message := subscription.handle.take_message(subscription.msg_type, True)) is not None:
                    messages.append(message[0])
        chunks = EpisodeChunks(self.writer)
        now = time.monotonic()
        for topic in self._channels:
            if taken[topic]:
                held = self._held.pop(topic, [])
                since = np.array([taken_s for _, taken_s in held] + [now] * (len(taken[topic]) - len(held)))
                self._record(topic, taken[topic], chunks, None if final else since)
        chunks.write()
        if not final:
            self._report_recorded()

    def _report_recorded(self, finished: bool = False) -> None:
        """Report the ended episodes that are whole in the bag (LossCheck.whole; none while an answer is held back)
        once the file is flushed and synced: their results are printed, or this recorder logs them, only when a
        process killed afterwards leaves them in its bag. `finished`: the bag is finished, report every one."""
        ready = [uid for uid in self._unreported if finished or (not self._held and self.loss.whole(uid))]
        if not ready:
            return
        if not finished:
            self.writer.flush()
        self._unreported = [uid for uid in self._unreported if uid not in ready]
        for uid in ready:
            report = self._on_recorded.pop(uid, None)
            whole = self.loss.whole(uid)
            if report is not None:
                report()
            else:
                self.get_logger().info(f"episode {uid[1]} seed {uid[2]} (run {uid[0]}): in the bag file"
                                       + ("" if whole else " (without all its messages)"))
            if whole and not finished:
                self.loss.settle(uid)

    def _on_message(self, topic: str, data: bytes) -> None:
        """The executor's path, for a message that arrives between two bursts: kept for the next one (recorded
        in topic order there, so that an answer never comes before its request)."""
        if topic in self._last_latched:
            if data == self._last_latched[topic]:
                return  # the latched sample delivered again (the writer matched anew), not a new announcement
            self._last_latched[topic] = bytes(data)
        self._waiting[topic].append(data)

    def _record(self, topic: str, messages: list[bytes], chunks: EpisodeChunks, taken_s: np.ndarray | None) -> None:
        """Stamp and count one topic's messages and queue their writes, per episode those of one size as one numpy
        block. `taken_s`: when each message was first taken, to hold back an answer whose request is not in yet
        (None: hold nothing)."""
        now = time.monotonic()
        kind = self._kinds[topic]
        if kind.counted is not Counted.NOT_COUNTED:  # the nodes' health, once a second, never ends a drain
            self.last_message_s = now
        wire = kind.stamp is Stamp.WIRE
        stamped = self._stamper.stamp(messages, learn=wire)
        ticks, uid_runs = stamped.ticks, stamped.uid_runs
        if taken_s is not None and kind is ANSWERS:
            hold = (ticks < 0) & (now - taken_s < _ANSWER_HOLD_S)
            hold[stamped.unstamped] = False
            if hold.any():
                self._held[topic] = [(messages[row], float(taken_s[row])) for row in np.flatnonzero(hold).tolist()]
                self._record(topic, [message for message, held in zip(messages, hold) if not held], chunks, None)
                return
        uids: list[Uid | None] = [None]
        codes = np.zeros(len(messages), np.int64)
        """per message, its uid's index in `uids` (0: none)"""
        if uid_runs:
            rows = np.ones(len(messages), bool)
            rows[stamped.unstamped] = False
            codes[rows] = np.repeat(np.arange(1, len(uid_runs) + 1), [count for _, count in uid_runs])
            uids += [uid for uid, _ in uid_runs]
        if wire:
            for row in stamped.unstamped:  # episode starts and ends, announcements, malformed messages
                episode = self._episode_message(messages[row])
                if episode is not None:
                    uid, ticks[row] = episode
                    uid_runs.append((uid, 1))
                    codes[row] = len(uids)
                    uids.append(uid)
        part = {self.topics.episode_start: EPISODE_START, self.topics.episode_end: EPISODE_END}.get(topic, EPISODE_BODY)
        for payloads, rows in stamped.blocks:
            if kind.stamp is Stamp.CLOCK:
                ticks[rows], codes[rows], uids = self._clock_episodes(payloads)
            offset = kind.stamp.cdr_offset
            if offset is not None and payloads.shape[1] >= offset + 8:  # a MarkerArray without markers has none
                stamps = stamp_ns_of(payloads, offset).astype(np.uint64)
            else:
                stamps = stamps_ns(ticks[rows], self._clock_ns)
            block_codes = codes[rows]
            present = np.unique(block_codes).tolist()
            for code in present:
                members = slice(None) if len(present) == 1 else block_codes == code
                chunks.add(uids[code], functools.partial(self.writer.write_block, self._channels[topic],
                                                         stamps[members], stamps[members], payloads[members],
                                                         handed_over=True), part=part, kind=kind)
        self.loss.count(topic, len(messages), uid_runs)

    def _clock_episodes(self, payloads: np.ndarray) -> tuple[np.ndarray | int, np.ndarray | int, list[Uid | None]]:
        """(ticks, uid codes, uids) of a block of /clock messages. A clock carries no uid, but each episode's clocks
        start again from its first decision's tick (0) after the last one's t_end: at each drop the clocks go on
        with the next episode started (the first clock after a start with none before it begins that episode)."""
        previous_ns = self._clock_ns if self._clock_position >= 0 else np.iinfo(np.int64).max
        clock_ticks = self._clock_ticks(payloads)
        if isinstance(clock_ticks, int):
            return clock_ticks, 0, [None]
        values = stamps_ns(clock_ticks).astype(np.int64)
        positions = np.full(len(values), self._clock_position, np.int64)
        """per clock, its episode's index in _episode_starts (−1: none known)"""
        for drop in np.flatnonzero(values < np.concatenate([[previous_ns], values[:-1]])).tolist():
            self._clock_position = min(self._clock_position + 1, len(self._episode_starts) - 1)
            positions[drop:] = self._clock_position
        low = max(0, int(positions[0]))  # the positions never decrease
        uids = [None, *self._episode_starts[low : self._clock_position + 1]]
        if self._clock_position > 0:  # the starts before the clocks' episode are never looked up again
            del self._episode_starts[: self._clock_position]
            self._clock_position = 0
        return clock_ticks, np.where(positions >= 0, positions - low + 1, 0), uids

    def _clock_ticks(self, payloads: np.ndarray) -> np.ndarray | int:
        if payloads.shape[1] != CLOCK_MESSAGE_BYTES:
            return -1  # not a rosgraph_msgs/Clock: recorded as it came, stamped with the last clock
        clock_ns = stamp_ns_of(payloads)
        self._clock_ns = int(clock_ns[-1])
        return ticks_of(clock_ns)

    def _episode_message(self, data: bytes) -> tuple[Uid, int] | None:
        """The uid and tick of an episode start (0) or end (t_end), whose contents are kept; None for anything
        else the stamper leaves alone, malformed messages included (recorded as sent, stamped with the last
        clock). A policy announcement's provenance is kept for the bag's replay data."""
        try:
            (group,) = decode_block(np.frombuffer(data, np.uint8)[None], self._layouts)
            kind = group.layout.text("msg")
            if kind == "episode_start":
                start = codec.decode_layout(group.layout, group.values[0], codec.EpisodeStartMsg)
                self._starts.add(start)
                uid = (start.run, start.episode, start.seed)
                self._episode_starts.append(uid)
                return uid, 0
            if kind == "policy_info":
                info = codec.decode_layout(group.layout, group.values[0], codec.PolicyInfoMsg)
                self._announced.setdefault(AGENT_NAMES[info.agent], {})[info.policy] = {"policy_id": info.policy,
                                                                                        **info.source}
                return None
            if kind == "episode_end":
                end = codec.decode_layout(group.layout, group.values[0], codec.EpisodeEndMsg)
                uid = (end.run, end.episode, end.seed)
                self.loss.episode_end(uid, end.message_counts())
                self._unreported.append(uid)
                self._episodes_ended += 1
                if self._snapshots is not None:
                    self._snapshots.episodes_seen(self._episodes_ended)
                return uid, end.t_end
        except codec.CodecError:
            pass
        return None

    def finish(self) -> dict[str, str]:
        """Check for losses, write the report and the replay data, finish the file and write metadata.yaml."""
        with self._lock:
            return self._finish()

    def _finish(self) -> dict[str, str]:
        if self._held:
            self._take_waiting(final=True)
        report = self.loss.report()
        try:
            self.writer.add_metadata(RECORDER_METADATA, report)
            self._write_replay_data()
        finally:
            info = self.writer.finish()
            write_bag_metadata(self.directory, [*self._earlier_files, info])
        self._report_recorded(finished=True)
        lost = int(report["lost_messages"])
        log = self.get_logger().error if recording_incomplete(report) else self.get_logger().info
        details = ", ".join(f"{key[5:]} {value}" for key, value in report.items() if key.startswith("lost."))
        usage = resource.getrusage(resource.RUSAGE_SELF)
        unfinished = int(report["episodes_unfinished"])
        log(f"recorded {info.message_count} messages of {report['episodes_checked']} finished episodes to "
            f"{self.directory} (cpu {usage.ru_utime + usage.ru_stime:.2f} s): {lost} lost"
            + (f" (sent or received by the simulator/recorded: {details})" if details else "")
            + (f"; {unfinished} episodes recorded without their end: incomplete" if unfinished else ""))
        return report

    def _write_replay_data(self) -> None:
        """The REPLAY_METADATA record again, with what the episodes told (the order data is attached at the start
        of the file)."""
        orders = self.orders
        starts = self._starts
        if orders is not None and starts.orders_sha256 - {orders.sha256}:
            self.get_logger().error(f"parameter 'orders' {orders.name} ({orders.sha256}) is not the order set of "
                                    "the recorded episodes: its order data is not theirs")
            orders = None
        self.writer.add_metadata(REPLAY_METADATA, replay_metadata(orders, {
            "run": ",".join(sorted(str(run) for run in starts.runs)),
            "seeds": ",".join(map(str, starts.seeds)),
            "sim_version": ",".join(sorted(starts.sim_versions)),
            "policies": ";".join(sorted(starts.policies)),
            # as the headless collector's (agent → provenance); a list where an agent announced several
            "policy_provenance": json.dumps({agent: entries[0] if len(entries) == 1 else entries
                                             for agent, entries in ((agent, list(by_id.values()))
                                                                    for agent, by_id in self._announced.items())}),
        }))


class StopFlag:
    """Set once the recording is to end: the recorder then drains what is still in flight (spin_until_drained)."""

    def __init__(self) -> None:
        self.requested_s: float | None = None

    def request(self) -> None:
        if self.requested_s is None:
            self.requested_s = time.monotonic()

    def on_signals(self) -> StopFlag:
        """SIGINT/SIGTERM set the flag instead of shutting rclpy down, so that the recorder can drain."""
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, lambda number, frame: self.request())
        return self


def spin_until_drained(executor: Any, node: RecorderNode, stop: StopFlag) -> None:
    """Take messages in bursts: sleep poll_period_s while the (deep) reader queues fill, then take everything that
    is waiting straight from the subscriptions. Fewer wake-ups, and no executor between DDS and the bag, keep the
    recorder out of the way of the lockstep round trips it records; the executor only serves the ready timer and
    the parameter services."""
    config = node.config
    while True:
        # short sleeps until ready (the simulator waits for it) and while draining (the deployment is ending)
        settled = node.announced_ready and stop.requested_s is None
        time.sleep(config.poll_period_s if settled else min(config.poll_period_s, _SHORT_PERIOD_S))
        # read before the burst: only a burst begun after the stop may end the recording, so everything handed
        # over before the stop is in it, however long the burst in progress at the stop took
        stopping_since = stop.requested_s
        node.take_waiting()
        executor.spin_once(timeout_sec=0)
        if stopping_since is None:
            continue
        now = time.monotonic()
        if now - node.last_message_s >= config.drain_s or now - stopping_since >= config.drain_max_s:
            return


def main(argv: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM; returns the exit code."""
    if init_ros("aope_recorder", argv, signal_handler_options=SignalHandlerOptions.NO) is None:
        return EXIT_CONFIG
    stop = StopFlag().on_signals()
    node: RecorderNode | None = None
    code = 0
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        with announce_recorder(node.topics.recorder_ready):
            spin_until_drained(executor, node, stop)
    except (ConfigError, OrderDataError, BagError, ValueError) as error:
        print(f"aope_recorder: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            report = node.finish()
            code = EXIT_LOST if recording_incomplete(report) else 0
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
