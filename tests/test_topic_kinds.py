"""Topics of standard types that are not ours (aope_interfaces_py.topic_kinds): a real DiagnosticArray publisher
recorded by the real recorder (extra_topics), read back by rosbags (an independent reader) with the header stamps
as log times; the training reader ignores the topic and the loss check does not count it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from ros_support import ros_context, ros_environment, wait_for
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from aope_interfaces_py.topic_kinds import (
    ANSWERS,
    AOPE,
    CLOCK,
    DIAGNOSTICS,
    MARKERS,
    Counted,
    Stamp,
    topic_kind,
)
from aope_sim_node.recording.bag_episodes import read_episodes

pytestmark = pytest.mark.ros

DIAGNOSTICS_TOPIC = "/units/diagnostics"
"""Not the nodes' own /diagnostics, which the recorder records anyway (its own health reports among them)."""
STAMPS_NS = [1_500_000_000, 2_000_000_007, 3_250_000_000]


def test_every_topic_has_a_kind_that_says_how_it_is_stamped_checked_and_read() -> None:
    assert topic_kind("/aope/pc/request", "std_msgs/msg/Float64MultiArray") is AOPE
    assert topic_kind("/cell2/aope/pc/action", "std_msgs/msg/Float64MultiArray") is ANSWERS
    assert topic_kind("/cell2/clock", "rosgraph_msgs/msg/Clock") is CLOCK
    assert topic_kind("/cell2/clock") is CLOCK  # a topic a bag lacks: its kind from its name
    assert topic_kind("/d", "diagnostic_msgs/msg/DiagnosticArray") is DIAGNOSTICS
    assert topic_kind("/m", "visualization_msgs/msg/MarkerArray") is MARKERS
    assert (DIAGNOSTICS.stamp, DIAGNOSTICS.counted, DIAGNOSTICS.training) == (Stamp.HEADER, Counted.NOT_COUNTED,
                                                                             False)
    assert not ANSWERS.training and AOPE.training and CLOCK.counted is Counted.PER_BAG
    with pytest.raises(ValueError, match=r"topic /x: type 'std_msgs/msg/String' is of no topic kind"):
        topic_kind("/x", "std_msgs/msg/String")


def test_a_bad_extra_topic_is_refused_before_recording(tmp_path: Path) -> None:
    with ros_environment(tmp_path) as env:
        done = subprocess.run([sys.executable, "-m", "aope_sim_node.recording.recorder", "--ros-args", "-p",
                               f"output:={tmp_path / 'bag'}", "-p", "extra_topics:=/x=std_msgs/msg/String"],
                              env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "parameter 'extra_topics': topic /x: type 'std_msgs/msg/String' is of no topic kind" in done.stderr
    assert not (tmp_path / "bag").exists()


def test_a_diagnostics_publisher_is_recorded_with_its_header_stamps(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env, ros_context(env, monkeypatch) as context:
        recorder = subprocess.Popen(
            [sys.executable, "-m", "aope_sim_node.recording.recorder", "--ros-args", "-p", f"output:={out}",
             "-p", f"extra_topics:={DIAGNOSTICS_TOPIC}=diagnostic_msgs/msg/DiagnosticArray"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        node = rclpy.create_node("diagnostics_publisher", context=context)
        try:
            publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
            wait_for(lambda: publisher.get_subscription_count() > 0 or recorder.poll() is not None, 60,
                     "the recorder's diagnostics subscription")
            assert recorder.poll() is None
            for number, stamp_ns in enumerate(STAMPS_NS):
                message = DiagnosticArray()
                message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
                message.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name="sim", message=f"late {number}")]
                publisher.publish(message)
            time.sleep(1.0)  # a few of the recorder's bursts
            recorder.send_signal(signal.SIGINT)
            output, _ = recorder.communicate(timeout=60)
        finally:
            node.destroy_node()
            if recorder.poll() is None:
                os.killpg(recorder.pid, signal.SIGKILL)
                recorder.wait()
    assert recorder.returncode == 0, output
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        recorded = [(timestamp, reader.deserialize(raw, connection.msgtype)) for connection, timestamp, raw
                    in reader.messages() if connection.topic == DIAGNOSTICS_TOPIC]
    assert [timestamp for timestamp, _ in recorded] == STAMPS_NS
    assert [message.status[0].message for _, message in recorded] == ["late 0", "late 1", "late 2"]
    episodes = read_episodes(out)  # the training reader: the topic counted, never decoded
    assert episodes.episodes == [] and episodes.topic_counts[DIAGNOSTICS_TOPIC] == len(STAMPS_NS)
    assert episodes.recorder_reports()[0]["lost_messages"] == "0"
    assert read_episodes(out, skip_answers=True).topic_counts[DIAGNOSTICS_TOPIC] == len(STAMPS_NS)
