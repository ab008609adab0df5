"""The recorder's stop: whatever was handed over before the stop is in the bag, even when the stop lands in the
middle of a slow burst (a loaded machine) — the composed recorder once lost the simulator's last messages so."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import rclpy
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from ros_support import ros_environment

from aope_interfaces_py.codec import encode_clock, message_types
from aope_interfaces_py.topics import Topics
from aope_sim_node.recording.recorder import RecorderNode, StopFlag, spin_until_drained

pytestmark = pytest.mark.ros

DRAIN_S = 0.2


class _StoppedInASlowBurst(RecorderNode):
    """During its first burst, the simulator hands over its last message and stops the recording; the burst
    then takes longer than drain_s to finish."""

    def __init__(self, stop: StopFlag, last_message: bytes) -> None:
        super().__init__(in_process_topics=[Topics("").clock])
        self.stop = stop
        self.last_message: bytes | None = last_message

    def take_waiting(self) -> None:
        super().take_waiting()
        if self.last_message is not None:
            self.deliver(self.topics.clock, self.last_message)
            self.last_message = None
            self.stop.request()
            time.sleep(DRAIN_S * 1.5)


def test_a_message_handed_over_during_the_burst_of_the_stop_is_recorded(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        rclpy.init(args=["--ros-args", "-p", f"output:={out}", "-p", "poll_period_s:=0.01",
                         "-p", f"drain_s:={DRAIN_S}"])
        try:
            message_types()  # first: it loads the ROS type support with its warning silenced
            stop = StopFlag()
            recorder = _StoppedInASlowBurst(stop, encode_clock(3601 * 10))
            executor = SingleThreadedExecutor()
            executor.add_node(recorder)
            spin_until_drained(executor, recorder, stop)
            executor.shutdown()
            recorder.finish()
            recorder.destroy_node()
        finally:
            rclpy.try_shutdown()
    with next(out.glob("*.mcap")).open("rb") as stream:
        clocks = [message.log_time for _, channel, message in make_reader(stream).iter_messages()
                  if channel.topic == "/clock"]
    assert clocks == [3601 * 1_000_000_000]
