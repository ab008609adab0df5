"""Gantt charts of an episode's status events: one lane per unit, coloured by status, with each unit's
utilisation (working time / T_end); and the comparison of two policies on one time axis with their time per status.

Units and statuses are those of the simulator's status events (aope_sim_node.viz.units): FR slots 0..3, PC conveyors
0..2, PR1 and PR2; a status is (status, reason), e.g. ("waiting", "carousel").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from aope_interfaces_py.agents import tick_to_s  # noqa: E402
from aope_sim_node.viz.units import (  # noqa: E402
    NOT_STARTED,
    STATUSES,
    UNITS,
    WORKING,
    Status,
    check_event,
    status_label,
    unit_name,
)

__all__ = ["STATUS_COLOURS", "StatusIntervals", "plot_comparison", "plot_gantt", "status_intervals"]

STATUS_COLOURS: dict[Status, str] = dict(zip(STATUSES, (
    "#2e8b57", "#8fd19e", "#9467bd", "#d62728", "#ff7f0e", "#f2c12e", "#c7c7c7", "#ececec", "#1f77b4"), strict=True))
"""the colour of each status (aope_sim_node.viz.units.STATUSES, legend order)"""


@dataclass(frozen=True)
class StatusIntervals:
    """Each unit's statuses as back-to-back intervals [start, end) in ticks from its first event to T_end."""

    t_end: int
    lanes: dict[tuple[str, int], list[tuple[int, int, Status]]]

    def time_in(self, unit: tuple[str, int], status: Status) -> int:
        return sum(end - start for start, end, s in self.lanes[unit] if s == status)

    def utilisation(self, unit: tuple[str, int]) -> float:
        """Working time / T_end."""
        return self.time_in(unit, WORKING) / self.t_end


def status_intervals(events: Sequence[tuple[int, str, int, str, str]], t_end: int) -> StatusIntervals:
    """The intervals of the status events of one episode: each status lasts until the unit's next event, the last
    until T_end. Every unit reports at the first update (tick 4, after FR's four reset decisions); before it the
    units count as not started."""
    changes: dict[tuple[str, int], list[tuple[int, Status]]] = {unit: [] for unit in UNITS}
    for event in events:
        check_event(event)
        tick, process, index, status, reason = event
        changes[(process, index)].append((tick, (status, reason)))
    lanes = {}
    for unit, unit_changes in changes.items():
        if not unit_changes:
            raise ValueError(f"no status events of {unit_name(unit)}")
        if unit_changes[0][0] > 0:
            unit_changes.insert(0, (0, NOT_STARTED))
        ends = [tick for tick, _ in unit_changes[1:]] + [t_end]
        lanes[unit] = [(tick, end, status) for (tick, status), end in zip(unit_changes, ends) if end > tick]
    return StatusIntervals(t_end, lanes)


def _draw_lanes(ax: Axes, intervals: StatusIntervals, title: str) -> None:
    for row, unit in enumerate(UNITS):
        for status in STATUSES:
            spans = [(tick_to_s(start), tick_to_s(end - start))
                     for start, end, s in intervals.lanes[unit] if s == status]
            if spans:
                ax.broken_barh(spans, (row - 0.4, 0.8), facecolors=STATUS_COLOURS[status], linewidth=0)
        ax.text(1.005, row, f"{intervals.utilisation(unit):.0%}", transform=ax.get_yaxis_transform(),
                va="center", fontsize=8)
    ax.set_yticks(range(len(UNITS)), [unit_name(unit) for unit in UNITS], fontsize=8)
    ax.set_ylim(len(UNITS) - 0.5, -0.5)
    ax.set_title(title, fontsize=9, loc="left")
    ax.text(1.005, -0.75, "working", transform=ax.get_yaxis_transform(), fontsize=7, va="center")


def _legend(fig: plt.Figure) -> None:
    fig.legend(handles=[Patch(color=colour, label=status_label(status)) for status, colour in STATUS_COLOURS.items()],
               loc="lower center", ncol=4, fontsize=7, frameon=False)


def plot_gantt(intervals: StatusIntervals, title: str, path: str | Path, description: str = "") -> None:
    """One chart: a lane per unit, the utilisation at the end of each lane (`description`: the PNG's
    Description text, e.g. the command and code revision)."""
    fig, ax = plt.subplots(figsize=(11, 4.2))
    _draw_lanes(ax, intervals, f"{title}: T_end {tick_to_s(intervals.t_end):.1f} s")
    ax.set_xlim(0, tick_to_s(intervals.t_end))
    ax.set_xlabel("sim time (s)")
    fig.subplots_adjust(left=0.1, right=0.94, top=0.92, bottom=0.25)
    _legend(fig)
    fig.savefig(path, dpi=110, metadata={"Description": description})
    plt.close(fig)


def plot_comparison(runs: Sequence[tuple[str, StatusIntervals]], title: str, path: str | Path,
                    description: str = "") -> None:
    """Two runs' Gantt charts one above the other on one time axis, and a bar chart of each unit's time per
    status for every run (bars side by side per unit)."""
    fig = plt.figure(figsize=(11, 3.2 * len(runs) + 3.6))
    grid = fig.add_gridspec(len(runs) + 1, 1, height_ratios=[3] * len(runs) + [2.6], hspace=0.45)
    longest = max(tick_to_s(intervals.t_end) for _, intervals in runs)
    first = None
    for row, (name, intervals) in enumerate(runs):
        ax = fig.add_subplot(grid[row], sharex=first)
        first = first or ax
        _draw_lanes(ax, intervals, f"{name}: T_end {tick_to_s(intervals.t_end):.1f} s")
        ax.set_xlim(0, longest)
    first.figure.axes[-1].set_xlabel("sim time (s)")
    bars = fig.add_subplot(grid[len(runs)])
    width = 0.8 / len(runs)
    for offset, (name, intervals) in enumerate(runs):
        x = [unit_position + (offset - (len(runs) - 1) / 2) * width for unit_position in range(len(UNITS))]
        bottom = [0.0] * len(UNITS)
        for status, colour in STATUS_COLOURS.items():
            heights = [tick_to_s(intervals.time_in(unit, status)) for unit in UNITS]
            bars.bar(x, heights, width * 0.92, bottom=bottom, color=colour, edgecolor="white", linewidth=0.3)
            bottom = [b + h for b, h in zip(bottom, heights)]
        for position in x:
            bars.text(position, 0, "AB"[offset], ha="center", va="bottom", fontsize=6, color="white")
    bars.set_xticks(range(len(UNITS)), [unit_name(unit) for unit in UNITS], fontsize=8)
    bars.set_ylabel("time (s)", fontsize=8)
    letters = ", ".join(f"{letter} = {name}" for letter, (name, _) in zip("AB", runs))
    bars.set_title(f"time per status and unit: {letters}", fontsize=9, loc="left")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.94, top=0.94, bottom=0.09)
    _legend(fig)
    fig.savefig(path, dpi=100, metadata={"Description": description})
    plt.close(fig)
