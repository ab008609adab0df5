"""How the simulator node moves sim time, without ROS: the /clock ticks on the way to the next decision, and with a
real-time factor how long to wait before each (sim seconds per wall second, counted from the episode's start), and
the tick a paced run has reached (with a fallback, sim time runs on to it while an answer is late)."""

from __future__ import annotations

import math

from aope_interfaces_py.agents import CLOCK_PERIOD_TICKS, TICKS_PER_S, tick_to_s

__all__ = ["next_clock_tick", "pace_wait_s", "paced_start_s", "paced_tick"]

_MIN_WAIT_S = 0.0005
"""A shorter wait is not worth a timer: the tick goes out at once."""


def next_clock_tick(last: int, target: int) -> int:
    """The next /clock tick on the way to `target` after `last` (-1: none sent yet in the episode): one every
    CLOCK_PERIOD_TICKS, then the target itself."""
    return last + CLOCK_PERIOD_TICKS if last >= 0 and target - last > CLOCK_PERIOD_TICKS else target


def pace_wait_s(started_s: float, tick: int, real_time_factor: float, now_s: float) -> float:
    """Wall seconds to wait before sim time reaches `tick` (0: now); real_time_factor 0 never waits."""
    if real_time_factor <= 0:
        return 0.0
    wait_s = started_s + tick_to_s(tick) / real_time_factor - now_s
    return wait_s if wait_s > _MIN_WAIT_S else 0.0


def paced_start_s(last_tick: int, real_time_factor: float, now_s: float) -> float:
    """The episode start from which `real_time_factor` paces on after a change of the factor at sim tick
    `last_tick` (-1: none sent yet): sim time goes on from here, not from the episode's start."""
    elapsed_s = tick_to_s(max(last_tick, 0)) / real_time_factor if real_time_factor > 0 else 0.0
    return now_s - elapsed_s


def paced_tick(started_s: float, real_time_factor: float, now_s: float) -> int:
    """The last tick whose wall time has come in a run paced from started_s (real_time_factor > 0)."""
    return math.floor((now_s - started_s) * real_time_factor * TICKS_PER_S)
