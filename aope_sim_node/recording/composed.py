"""The simulator node and the recorder in one process: what scripts/launch.sh --record runs by default.

    python -m aope_sim_node.recording.composed --ros-args -p output:=runs/x -p orders:=LM -p episodes:=3 [...]

rclpy has no intra-process transport, so this is its counterpart of rosbag2's composed recorder: the recorder
(aope_sim_node.recording.recorder) gets every message of a decision straight from the simulator, the very CDR bytes — what
the simulator publishes (requests, /clock, decision-applied, episode start and end) just before it goes out, and
the agents' answers as the simulator's subscriptions receive them — and subscribes over DDS to the rest (the
announcements, run_episodes). Every DDS reader more of the per-decision messages slows the lockstep round trips
down (bench_mcap.sh measures both ways); `launch.sh --recorder standalone` runs the recorder as a process of its
own that subscribes to every topic, like scripts/record.sh, and writes the same bag (tested).

Parameters: those of aope_sim_node.ros.node and aope_sim_node.recording.recorder (`orders` and `locations` are shared). The
recorder runs on a thread of its own and takes its messages in bursts, as the standalone one does, but every
poll_period_s = 0.5 s by default (recorder.ComposedRecorderConfig); once the simulator is done (or on
SIGINT/SIGTERM) it drains what is in flight and finishes the bag. The simulator writes and logs an episode's result
only once the recorder has the episode in the bag file, flushed and synced (recorder.RecorderNode.when_recorded):
a crash of this process never loses an episode whose result was shown. Exit code: the
simulator's (aope_sim_node.ros.node); 5 if the recorder failed while recording (the simulator stops then); 6 if the
simulator succeeded but the recording lost messages (or an episode's end). With split_requests:=true the bags are
split by run_episodes request (aope_sim_node.recording.recorder).
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from aope_interfaces_py.param_fields import ConfigError
from aope_interfaces_py.params import end_process, init_ros
from aope_sim_node.recording.errors import BagError
from aope_sim_node.ros.node import EXIT_CONFIG, SimNode
from aope_sim_node.sim.orders import OrderDataError
from aope_sim_node.recording.recorder import (
    ComposedRecorderConfig,
    RecorderNode,
    StopFlag,
    recording_incomplete,
    spin_until_drained,
)

__all__ = ["EXIT_RECORDER_FAILED", "EXIT_RECORDING_LOST", "main"]

EXIT_RECORDER_FAILED = 5
EXIT_RECORDING_LOST = 6


class _RecorderThread(threading.Thread):
    """Spins the recorder until its stop flag is set and it drained; a failure ends the simulator too."""

    def __init__(self, recorder: RecorderNode, sim: SimNode) -> None:
        super().__init__(name="aope-recorder", daemon=True)
        self.recorder = recorder
        self.sim = sim
        self.stop = StopFlag()

    def run(self) -> None:
        executor = SingleThreadedExecutor()
        executor.add_node(self.recorder)
        try:
            spin_until_drained(executor, self.recorder, self.stop)
        except Exception as error:  # noqa: BLE001 — reported, and the simulator is stopped with its own code
            self.recorder.get_logger().fatal(f"recording failed: {type(error).__name__}: {error}")
            if not self.sim.finished.done():
                self.sim.finished.set_result(EXIT_RECORDER_FAILED)
        finally:
            executor.shutdown()


def _interrupt(number: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # SIGTERM too: the recorder then drains and finishes the bag in main's finally


def _finish_recording(recorder: RecorderNode, code: int) -> int:
    """Finish the bag; the exit code with the recording's outcome."""
    try:
        report = recorder.finish()
    except (BagError, OSError) as error:
        recorder.get_logger().fatal(f"the bag could not be finished: {error}")
        return code or EXIT_RECORDER_FAILED
    # the simulator succeeded, so it ended every episode it started: an episode without its end lost the end
    incomplete = recording_incomplete(report) or recorder.incomplete_bags
    return EXIT_RECORDING_LOST if code == 0 and incomplete else code


def main(argv: list[str] | None = None) -> int:
    """Run the simulator's episodes while recording them; returns the exit code."""
    if init_ros("aope_sim_node", argv, signal_handler_options=SignalHandlerOptions.NO) is None:
        return EXIT_CONFIG
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, _interrupt)
    recorder: RecorderNode | None = None
    sim: SimNode | None = None
    thread: _RecorderThread | None = None
    code = 0
    try:
        sim = SimNode()
        recorder = RecorderNode(in_process_topics=sim.tapped_topics(), config_class=ComposedRecorderConfig)
        sim.tap = recorder.deliver
        sim.when_recorded = recorder.when_recorded
        if recorder.split_requests:
            sim.on_request_done = recorder.finish_request_bag
        thread = _RecorderThread(recorder, sim)
        thread.start()
        code = sim.run()
    except (ConfigError, OrderDataError, BagError, ValueError) as error:
        print(f"aope_sim_node.recording.composed: {error}", file=sys.stderr)
        code = EXIT_CONFIG
    except KeyboardInterrupt:
        code = 0
    finally:
        for number in (signal.SIGINT, signal.SIGTERM):  # a second signal must not leave the bag unfinished
            signal.signal(number, signal.SIG_IGN)
        if thread is not None:
            thread.stop.request()
            thread.join()
        if recorder is not None:
            code = _finish_recording(recorder, code)
            recorder.destroy_node()
        if sim is not None:
            sim.members.linger()
            sim.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    end_process(main())
