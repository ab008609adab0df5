"""The one DiagnosticArray builder: what it writes reads back the same through rclpy's serialisation and through an
independent reader (rosbags' CDR decoder)."""

from __future__ import annotations

from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore

from aope_interfaces_py.diagnostics import Level, UnitStatus, diagnostic_array, read_statuses
from aope_interfaces_py.topic_kinds import DIAGNOSTIC_ARRAY_TYPE

STATUSES = [
    UnitStatus("pc", Level.WARN, "2 fallbacks", hardware_id="aope/pc", values={"answered": "17", "p99_ms": "3.5"}),
    UnitStatus("conveyor 1", Level.OK, "blocked"),
]
STAMP_NS = 12_345_678_901


def test_an_array_reads_back_through_rclpy_and_rosbags_as_built():
    from diagnostic_msgs.msg import DiagnosticArray

    raw = serialize_message(diagnostic_array(STAMP_NS, STATUSES))
    assert read_statuses(deserialize_message(raw, DiagnosticArray)) == (STAMP_NS, STATUSES)
    decoded = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(raw, DIAGNOSTIC_ARRAY_TYPE)
    assert read_statuses(decoded) == (STAMP_NS, STATUSES)
    assert decoded.status[0].level == 1 and decoded.status[0].values[1].key == "p99_ms"
