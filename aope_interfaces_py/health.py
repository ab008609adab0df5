"""A node's health: what every node of a deployment (the simulator, the four agents, a standalone recorder) says
of itself once a second on its instance's diagnostics topic (Topics.diagnostics; `/diagnostics` for the default
instance), as one DiagnosticStatus of a diagnostic_msgs/DiagnosticArray stamped with wall time, built with
aope_interfaces_py.diagnostics (the one builder). `aope_ctl.sh status` reads them back into a table.

One status per node: name = the node's full name (/aope/pc), hardware_id = `pid N`, message = why its level is
what it is, and the values of HEALTH_KEYS (a value a node has no part in is left out):

    key              simulator                          agent                                 recorder
    run              the run id                         the run id                            -
    policy           AGENT=policy id, ...               its policy id                         -
    decisions        decisions applied                  decisions answered                    messages recorded
    latency_p50_ms   round trip, last 10 s              request to answer, last 10 s          -
    latency_p99_ms   round trip, last 10 s              request to answer, last 10 s          -
    rejected         answers rejected                   requests refused                      -
    resent           requests sent again                re-sent requests answered again       -
    fallback         decisions it answered itself       -                                     -
    fallback.AGENT   per agent (aope_ctl shows them in the agents' rows)
    restarts         0 (never respawned)                respawns by launch.sh --respawn       respawns

Level: ERROR while the node is stuck (the simulator waits longer than answer_timeout_s for an answer), WARN while
its rejected, re-sent or fallback counts grew in the last 10 s or the recorder's loss check found messages lost in
the episodes ended so far (a recorder respawned mid-episode), else OK. No ROS here but in start_health_reports
(imported when called), so the rules are tested without a node.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aope_interfaces_py.diagnostics import Level, UnitStatus, diagnostic_array

__all__ = ["DECISIONS", "FALLBACK", "HEALTH_KEYS", "HEALTH_PERIOD_S", "LATENCY_P50", "LATENCY_P99",
           "LATENCY_WINDOW_S", "POLICY", "REJECTED", "RESENT", "RESTARTS", "RUN", "LatencyWindow", "NodeHealth",
           "fallback_key", "start_health_reports"]

HEALTH_PERIOD_S = 1.0
"""Wall seconds between two health reports of a node."""
LATENCY_WINDOW_S = 10.0
"""The latency percentiles and the WARN level look this far back (wall seconds)."""

RUN = "run"
POLICY = "policy"
DECISIONS = "decisions"
LATENCY_P50 = "latency_p50_ms"
LATENCY_P99 = "latency_p99_ms"
REJECTED = "rejected"
RESENT = "resent"
FALLBACK = "fallback"
RESTARTS = "restarts"
HEALTH_KEYS = (RUN, POLICY, DECISIONS, LATENCY_P50, LATENCY_P99, REJECTED, RESENT, FALLBACK, RESTARTS)
"""The values of a health status, in this order (the module docstring says what each node puts in them)."""


def fallback_key(agent_name: str) -> str:
    """The simulator's value of the decisions it answered itself for one agent ('fallback.PC')."""
    return f"{FALLBACK}.{agent_name}"


class LatencyWindow:
    """Samples, with the wall time each was taken, in a ring of fixed size allocated once (a node serving for days
    must not keep one per decision), with the count and the maximum of all of them."""

    def __init__(self, size: int) -> None:
        self._ring = np.empty(size)
        self._taken_s = np.full(size, -np.inf)
        self.count = 0
        self.max = -np.inf

    def append(self, value: float, taken_s: float) -> None:
        """One sample taken at `taken_s` (time.monotonic())."""
        slot = self.count % self._ring.size
        self._ring[slot] = value
        self._taken_s[slot] = taken_s
        self.count += 1
        self.max = max(self.max, value)

    def recent(self, since_s: float | None = None) -> np.ndarray:
        """The last min(count, size) samples, or those of them taken at `since_s` or later (in no particular order)."""
        kept = self._ring[: min(self.count, self._ring.size)]
        return kept if since_s is None else kept[self._taken_s[: kept.size] >= since_s]


@dataclass
class NodeHealth:
    """The counts a node keeps for its health reports; `status` turns them into its DiagnosticStatus."""

    name: str
    """the node's full name"""
    run: int | None = None
    restarts: int = 0
    latencies_ms: LatencyWindow = field(default_factory=lambda: LatencyWindow(1 << 16))
    decisions: int = 0
    rejected: int = 0
    resent: int = 0
    fallback: int | None = None
    """None: not a count of this node's (only the simulator answers decisions itself)"""
    _troubles: deque[tuple[float, int]] = field(default_factory=lambda: deque([(-math.inf, 0)]), repr=False)
    """(time, rejected + resent + fallback) of the reports of the last LATENCY_WINDOW_S, after the count before
    them (none at the start)"""

    def status(self, now_s: float, policy: str | None = None, stuck: str = "", trouble: str = "",
               extra: Mapping[str, Any] | None = None, with_latency: bool = True) -> UnitStatus:
        """The status now (time.monotonic()): `stuck` says why the node cannot go on (ERROR), `trouble` what else
        is wrong (WARN), `extra` adds values after HEALTH_KEYS'; a node without a latency (the recorder) leaves it
        out."""
        troubles = self.rejected + self.resent + (self.fallback or 0)
        history = self._troubles
        history.append((now_s, troubles))
        while len(history) > 1 and history[1][0] <= now_s - LATENCY_WINDOW_S:
            history.popleft()  # the oldest one kept is the count LATENCY_WINDOW_S ago
        grown = troubles - history[0][1]
        values: dict[str, Any] = {RUN: self.run, POLICY: policy, DECISIONS: self.decisions}
        if with_latency:
            recent = self.latencies_ms.recent(now_s - LATENCY_WINDOW_S)
            # both in one partition of the window (the node's executor waits for this report once a second)
            quantiles = np.percentile(recent, (50, 99)) if recent.size else (None, None)
            for key, quantile in zip((LATENCY_P50, LATENCY_P99), quantiles):
                values[key] = None if quantile is None else f"{quantile:.3f}"
            values |= {REJECTED: self.rejected, RESENT: self.resent, FALLBACK: self.fallback}
        values[RESTARTS] = self.restarts
        values |= dict(extra or {})
        if stuck:
            level, message = Level.ERROR, stuck
        elif trouble:
            level, message = Level.WARN, trouble
        elif grown > 0:
            level, message = Level.WARN, f"{grown} rejected, re-sent or fallback in the last {LATENCY_WINDOW_S:g} s"
        else:
            level, message = Level.OK, "ok"
        return UnitStatus(name=self.name, level=level, message=message, hardware_id=f"pid {os.getpid()}",
                          values={key: str(value) for key, value in values.items() if value is not None})


def start_health_reports(node: Any, diagnostics_topic: str, status: Callable[[], UnitStatus]) -> None:
    """Publish `status()` on `diagnostics_topic` every HEALTH_PERIOD_S (a steady-clock timer of `node`, so a
    node's executor sends it between its callbacks), stamped with wall time."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.clock import Clock, ClockType

    from aope_interfaces_py.qos import DIAGNOSTICS_QOS
    from aope_interfaces_py.ros_messages import with_type_support

    publisher = node.create_publisher(with_type_support(DiagnosticArray), diagnostics_topic, DIAGNOSTICS_QOS)
    node.create_timer(HEALTH_PERIOD_S, lambda: publisher.publish(diagnostic_array(time.time_ns(), [status()])),
                      clock=Clock(clock_type=ClockType.STEADY_TIME))
