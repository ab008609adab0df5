"""spin_until_done and stop signals: a SIGINT that arrives while a callback runs lets the callback finish and
ends the spin after it (before, the interpreter raised KeyboardInterrupt inside the callback, where the executor
logged it as `FATAL Exception in 'subscriptions' callback` with a traceback; seen in sim.log after Ctrl-C)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.node import Node
from rclpy.task import Future
from ros_support import ros_environment

from aope_interfaces_py.codec import message_types
from aope_interfaces_py.params import spin_until_done

pytestmark = pytest.mark.ros


def test_a_stop_signal_waits_for_the_running_callback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    finished: list[float] = []
    with ros_environment(tmp_path) as env:
        for name in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(name, env[name])
        message_types()  # first: the codec keeps rosidl's code generator (lark, which warns) out of the process
        rclpy.init()
        try:
            node = Node("spin_test", enable_rosout=False)

            def busy() -> None:
                timer.cancel()
                os.kill(os.getpid(), signal.SIGINT)
                deadline = time.monotonic() + 0.3
                while time.monotonic() < deadline:  # Python bytecode: where a signal handler would run
                    pass
                finished.append(time.monotonic())

            timer = node.create_timer(0.01, busy)
            give_up = Future()
            node.create_timer(3.0, lambda: give_up.set_result(None))
            with pytest.raises(KeyboardInterrupt):
                spin_until_done(node, give_up)
            assert not give_up.done(), "the spin went on after the signal"
            node.destroy_node()
        finally:
            rclpy.try_shutdown()
    assert len(finished) == 1, "the callback was interrupted"
