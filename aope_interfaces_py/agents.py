"""Agent ids, decision-layout constants and the tick-to-time rule: plain Python, no ROS import.

Everything that names an agent or converts a tick uses these constants, so the simulator core, the nodes,
the recorder and the trainer agree on them (AOPE_SPEC.md §0, §11, §14).
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "AGENT_NAMES",
    "FRAME_SCALE",
    "NO_CONVEYOR",
    "OBS_DIMS",
    "RULE_FEATURE_DIMS",
    "TICKS_PER_S",
    "N_RESET_DECISIONS",
    "CLOCK_PERIOD_TICKS",
    "AgentId",
    "agent_from_name",
    "tick_to_ns",
    "tick_to_s",
]


class AgentId(IntEnum):
    """The four processes, in the index order of the original (0 = FR … 3 = PR2)."""

    FR = 0
    PC = 1
    PR1 = 2
    PR2 = 3


AGENT_NAMES: tuple[str, ...] = tuple(a.name for a in AgentId)
"""("FR", "PC", "PR1", "PR2"): the names used in traces, topics, logs and checkpoints."""

OBS_DIMS: tuple[int, ...] = (7, 28, 27, 119)
"""Observation length per agent, before mask and time are appended (§14)."""

RULE_FEATURE_DIMS: tuple[int, ...] = (4, 2, 2, 2)
"""Columns of the §17 true-state feature table per agent (see aope_sim_node.sim.simulator.rule_features docs)."""

NO_CONVEYOR = -1
"""Conveyor index carried by requests of agents other than PC."""

TICKS_PER_S = 10
"""fps of the original: 10 ticks = 1 s (§1)."""

FRAME_SCALE = 5e4
"""The actor input's last element is frame / FRAME_SCALE (§14)."""

N_RESET_DECISIONS = 4
"""FR's decisions at reset, frames 0..3, while the physical time stays 0 (§1)."""

CLOCK_PERIOD_TICKS = 10 * TICKS_PER_S
"""The simulator publishes /clock at every decision and at least every 10 s of sim time."""


def agent_from_name(name: str) -> AgentId:
    """Parse 'FR'|'PC'|'PR1'|'PR2' (case-insensitive) with an error naming the bad value."""
    try:
        return AgentId[name.upper()]
    except KeyError:
        raise ValueError(f"unknown agent {name!r}: expected one of {', '.join(AGENT_NAMES)}") from None


def tick_to_s(tick: int) -> float:
    """Simulated seconds of a tick (the makespan is tick_to_s(T_end))."""
    return tick / TICKS_PER_S


def tick_to_ns(tick: int) -> int:
    """The one rule from sim time to ROS/MCAP stamps: tick × 100 ms, in integer nanoseconds."""
    return int(tick) * (1_000_000_000 // TICKS_PER_S)
