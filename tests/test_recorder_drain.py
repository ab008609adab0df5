"""The recorder's bursts on a real RecorderNode and a real bag: whatever was handed over before the stop is in the
bag, even when the stop lands in the middle of a slow burst (a loaded machine) — the composed recorder once lost the
simulator's last messages so; and an answer taken in a later burst than its decision_applied (the standalone
recorder gets the two from two publishers) keeps its decision's stamp."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from ros_support import ros_environment

from aope_interfaces_py.agents import OBS_DIMS, AgentId, tick_to_ns
from aope_interfaces_py.codec import (
    NO_CONVEYOR,
    ActionMsg,
    DecisionAppliedMsg,
    DecisionRequestMsg,
    encode_clock,
    encode_serialized,
    message_types,
)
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


class _ScriptedBursts(RecorderNode):
    """Before each burst, the messages of the next step of `script` are handed over as they would arrive; after the
    last, the recording stops. The messages are one PR1 decision at tick FRAME: its request and decision_applied
    (the simulator's) and its answer (the agent's)."""

    FRAME = 1234

    def __init__(self, stop: StopFlag, script: list[list[str]]) -> None:
        topics = Topics("")
        self.messages = {"request": topics.request(AgentId.PR1), "answer": topics.action(AgentId.PR1),
                         "applied": topics.applied}
        super().__init__(in_process_topics=list(self.messages.values()))
        self.stop = stop
        self.script = list(script)
        uid = {"run": 5, "episode": 0, "seed": 9, "k": 7, "agent": AgentId.PR1}
        self.payloads = {
            "request": encode_serialized(DecisionRequestMsg(
                **uid, conveyor=NO_CONVEYOR, frame=self.FRAME, attempt=0, observation=np.zeros(OBS_DIMS[AgentId.PR1]),
                mask=np.ones(3, np.int8))),
            "answer": encode_serialized(ActionMsg(**uid, action=1, log_prob=-1.0, policy="first-valid")),
            "applied": encode_serialized(DecisionAppliedMsg(
                **uid, conveyor=NO_CONVEYOR, frame=self.FRAME, applied_frame=self.FRAME, action=1, log_prob=-1.0,
                global_state=np.zeros(4), policy="first-valid"))}

    def take_waiting(self) -> None:
        for name in self.script.pop(0) if self.script else ():
            self.deliver(self.messages[name], self.payloads[name])
        super().take_waiting()
        if not self.script:
            self.stop.request()


def _record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, make_recorder) -> dict[str, list[int]]:
    """Run the recorder made by make_recorder(stop) until drained; the log times of its bag per topic."""
    out = tmp_path / "bag"
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        rclpy.init(args=["--ros-args", "-p", f"output:={out}", "-p", "poll_period_s:=0.01",
                         "-p", f"drain_s:={DRAIN_S}"])
        try:
            message_types()  # first: it loads the ROS type support with its warning silenced
            stop = StopFlag()
            recorder = make_recorder(stop)
            executor = SingleThreadedExecutor()
            executor.add_node(recorder)
            spin_until_drained(executor, recorder, stop)
            executor.shutdown()
            recorder.finish()
            recorder.destroy_node()
        finally:
            rclpy.try_shutdown()
    stamps: dict[str, list[int]] = {}
    with next(out.glob("*.mcap")).open("rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            stamps.setdefault(channel.topic, []).append(message.log_time)
    return stamps


def test_a_message_handed_over_during_the_burst_of_the_stop_is_recorded(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    stamps = _record(tmp_path, monkeypatch, lambda stop: _StoppedInASlowBurst(stop, encode_clock(3601 * 10)))
    assert stamps["/clock"] == [3601 * 1_000_000_000]


@pytest.mark.parametrize("script", [[["request", "applied"], ["answer"]],  # the agent's answer comes in last
                                    [["answer"], ["request"], ["applied"]],  # ... or first
                                    [["answer"], [], ["request", "applied"]]])
def test_an_answer_keeps_its_decisions_stamp_whichever_publisher_comes_first(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch,
                                                                            script: list[list[str]]) -> None:
    stamps = _record(tmp_path, monkeypatch, lambda stop: _ScriptedBursts(stop, script))
    topics, stamp = Topics(""), tick_to_ns(_ScriptedBursts.FRAME)
    assert stamps[topics.request(AgentId.PR1)] == stamps[topics.applied] == [stamp]
    assert stamps[topics.action(AgentId.PR1)] == [stamp]


def test_an_answer_whose_request_never_comes_is_recorded_at_the_end(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    stamps = _record(tmp_path, monkeypatch, lambda stop: _ScriptedBursts(stop, [["answer"]]))
    assert stamps == {Topics("").action(AgentId.PR1): [0]}  # the last clock: none yet
