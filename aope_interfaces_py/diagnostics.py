"""diagnostic_msgs/DiagnosticArray, built and read in one place: the simulator's unit statuses and every node's health
report go through `diagnostic_array`, and whoever shows them (aope_ctl.sh status, tests, a bag reader) reads them
back with `read_statuses`.

A status is ROS-free (`UnitStatus`); only the two converters import the message package, so code that only builds or
compares statuses needs no ROS.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from aope_interfaces_py.ros_messages import with_type_support

__all__ = ["Level", "UnitStatus", "diagnostic_array", "read_statuses"]


class Level(IntEnum):
    """diagnostic_msgs/DiagnosticStatus's levels (its byte constants)."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


@dataclass(frozen=True)
class UnitStatus:
    """One DiagnosticStatus: who (`name`, `hardware_id`), how it is (`level`, `message`) and its key/value pairs,
    in the order given (values are written as strings, as the message type holds them)."""

    name: str
    level: Level
    message: str
    hardware_id: str = ""
    values: Mapping[str, str] = field(default_factory=dict)


def diagnostic_array(stamp_ns: int, statuses: Iterable[UnitStatus]) -> Any:
    """A diagnostic_msgs.msg.DiagnosticArray of `statuses`, its header stamped `stamp_ns` (ns; the caller says whose
    time: sim time for unit statuses, wall time for node health)."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    message = with_type_support(DiagnosticArray)()
    message.header.stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    message.status = [
        DiagnosticStatus(level=bytes([int(status.level)]), name=status.name, message=status.message,
                         hardware_id=status.hardware_id,
                         values=[KeyValue(key=key, value=str(value)) for key, value in status.values.items()])
        for status in statuses
    ]
    return message


def read_statuses(message: Any) -> tuple[int, list[UnitStatus]]:
    """(header stamp in ns, its statuses) of a DiagnosticArray: a deserialised rclpy message or any object of the
    same fields (a rosbags-decoded one reads the same; level may be bytes or an int)."""
    stamp = message.header.stamp
    statuses = []
    for status in message.status:
        level = status.level[0] if isinstance(status.level, (bytes, bytearray)) else int(status.level)
        statuses.append(UnitStatus(name=status.name, level=Level(level), message=status.message,
                                   hardware_id=status.hardware_id,
                                   values={pair.key: pair.value for pair in status.values}))
    return stamp.sec * 1_000_000_000 + stamp.nanosec, statuses
