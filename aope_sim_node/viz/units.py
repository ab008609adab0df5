"""The units of the warehouse and their statuses, as the simulator's status events report them (no ROS):
aope_sim_node.sim.simulator's docstring lists them. The Gantt charts (aope_trainer.render.gantt) draw one lane per
unit, and the simulator node publishes each unit's status on /aope/sim/status (`unit_statuses`).

    unit                 statuses (status, reason)
    FR slot 0..3         swapping/"box swap", working, idle
    PC conveyor 0..2     blocked/"upstream item", loading, working, idle
    PR1                  idle/"not started", waiting/"pick point", waiting/"carousel", idle, working
    PR2                  idle/"not started", waiting/"carousel", idle, working
    any unit             waiting/"controller": its decision is owed while sim time runs on (--fallback, paced)

A unit that waits or is blocked is reported at level WARN, any other status at OK.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from aope_interfaces_py.agents import tick_to_s
from aope_interfaces_py.diagnostics import Level, UnitStatus

__all__ = ["NOT_STARTED", "STATUSES", "UNITS", "WORKING", "Event", "Status", "Unit", "UnitStates", "check_event",
           "status_label", "unit_name", "unit_statuses"]

Unit = tuple[str, int]
"""(process, index) as the status events name a unit: ("FR", 0..3), ("PC", 0..2), ("PR1", 0), ("PR2", 0)"""
UNITS: tuple[Unit, ...] = (*((("FR", slot) for slot in range(4))), *((("PC", c) for c in range(3))),
                           ("PR1", 0), ("PR2", 0))
"""every unit, in lane order (top to bottom)"""

Status = tuple[str, str]
"""(status, reason) of a status event, e.g. ("waiting", "carousel")"""
STATUSES: tuple[Status, ...] = (("working", ""), ("loading", ""), ("swapping", "box swap"),
                                ("blocked", "upstream item"), ("waiting", "pick point"), ("waiting", "carousel"),
                                ("idle", ""), ("idle", "not started"), ("waiting", "controller"))
"""every status the simulator reports (legend order)"""
WORKING: Status = ("working", "")
NOT_STARTED: Status = ("idle", "not started")
"""a unit's status before its first event (every unit reports at the first update, tick 4)"""
_WARNING = ("waiting", "blocked")

Event = tuple[int, str, int, str, str]
"""(tick, process, index, status, reason): Simulator.drain_events()"""


def unit_name(unit: Unit) -> str:
    process, index = unit
    return {"FR": f"FR slot {index}", "PC": f"PC conveyor {index}"}.get(process, process)


def status_label(status: Status) -> str:
    """'waiting (carousel)', 'working'"""
    return status[0] + (f" ({status[1]})" if status[1] else "")


def check_event(event: Event) -> None:
    """ValueError naming an event of an unknown unit or status."""
    tick, process, index, status, reason = event
    if (process, index) not in UNITS or (status, reason) not in STATUSES:
        raise ValueError(f"status event at tick {tick}: unknown status {status!r} / {reason!r} of {process} {index}")


def unit_statuses(states: Mapping[Unit, tuple[int, Status]]) -> list[UnitStatus]:
    """One UnitStatus per unit, in UNITS order, from each unit's (tick since when, status): the name is the
    unit's (unit_name), the message its status label, the values its status, reason and since_s."""
    out = []
    for unit in UNITS:
        since, status = states[unit]
        out.append(UnitStatus(name=unit_name(unit), level=Level.WARN if status[0] in _WARNING else Level.OK,
                              message=status_label(status), hardware_id=f"{unit[0]}/{unit[1]}",
                              values={"status": status[0], "reason": status[1], "since_s": f"{tick_to_s(since):.1f}"}))
    return out


class UnitStates:
    """Every unit's status as an episode's status events go by: `apply` the events of ticks in order, and read
    each tick's statuses after them."""

    def __init__(self) -> None:
        self.states: dict[Unit, tuple[int, Status]] = dict.fromkeys(UNITS, (0, NOT_STARTED))

    def by_tick(self, events: Iterable[Event]) -> list[tuple[int, list[UnitStatus]]]:
        """For each tick of `events` (in tick order) the statuses of all units after that tick's events."""
        out: list[tuple[int, list[UnitStatus]]] = []
        for event in events:
            check_event(event)
            tick, process, index, status, reason = event
            if out and out[-1][0] != tick:
                out[-1] = (out[-1][0], unit_statuses(self.states))
            if not out or out[-1][0] != tick:
                out.append((tick, []))
            self.states[(process, index)] = (tick, (status, reason))
        if out:
            out[-1] = (out[-1][0], unit_statuses(self.states))
        return out
