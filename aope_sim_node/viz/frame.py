"""What a picture of the warehouse shows, from a Simulator.snapshot() (no ROS, no drawing): the `FrameModel` that the
rendered frames (aope_trainer.render.scene) and the simulator node's markers (aope_sim_node.viz.markers) are both
drawn from, and the layout facts both place things by (AOPE_SPEC.md §3 and §9).

Conveyors run to the pick point X_END; storage location L enters its items ENTRY_DISTANCE·(L + 1) before it. A
picture gives the last QUEUE_PLACES item places before the pick point (where items queue for PR1) the share
QUEUE_SHARE of a conveyor's length (`conveyor_share`). The carousel's 28 positions run clockwise around a rectangle
from its top-left corner (`carousel_point`); slot k is at position (k + phase) mod 28. Item colours are the item
types (`type_colour`).
"""

from __future__ import annotations

from dataclasses import dataclass

from aope_sim_node.sim.orders import OrderSet

__all__ = ["ENTRY_DISTANCE", "ITEM_SPACING", "N_LOCATIONS", "N_SLOTS", "QUEUE_PLACES", "QUEUE_SHARE", "TYPE_COLOURS",
           "X_END", "BoxFill", "ConveyorItem", "FrameModel", "carousel_point", "conveyor_share", "entry_x",
           "frame_model", "type_colour"]

X_END = 82
"""the conveyors' pick point (§3)"""
ENTRY_DISTANCE = 3600
"""storage location L enters items at X_END − 3600·(L + 1) (§3)"""
ITEM_SPACING = 6
"""items sit on a 6 px grid (§3)"""
QUEUE_PLACES = 30
"""the last item places before the pick point, shown magnified"""
QUEUE_SHARE = 0.375
"""the share of a conveyor's shown length that the last QUEUE_PLACES places take"""
N_SLOTS = 28
"""carousel slots and positions (§9)"""
N_LOCATIONS = 6
_FAR_X = X_END - N_LOCATIONS * ENTRY_DISTANCE
_QUEUE_X = X_END - ITEM_SPACING * QUEUE_PLACES

TYPE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (227, 119, 194),
    (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120), (152, 223, 138),
    (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (219, 219, 141), (158, 218, 229),
    (57, 59, 121))
"""item colours (RGB), repeated for types beyond 20"""


def type_colour(kind: int) -> tuple[int, int, int]:
    return TYPE_COLOURS[kind % len(TYPE_COLOURS)]


def conveyor_share(x: float) -> float:
    """Where conveyor position x is shown, from 0 (the farthest entry point, L6) to 1 (the pick point): the last
    QUEUE_PLACES places magnified to QUEUE_SHARE, the rest linear."""
    if x >= _QUEUE_X:
        return 1 - QUEUE_SHARE + QUEUE_SHARE * (x - _QUEUE_X) / (X_END - _QUEUE_X)
    return (1 - QUEUE_SHARE) * (x - _FAR_X) / (_QUEUE_X - _FAR_X)


def entry_x(location: int) -> int:
    """The conveyor position at which storage location `location` (0..5) enters its items."""
    return X_END - ENTRY_DISTANCE * (location + 1)


def carousel_point(position: int) -> tuple[float, float]:
    """Carousel position p (0..27) in the unit square, (0, 0) the top-left corner and v growing downwards
    (§9: clockwise from the top-left corner, 7 positions per side)."""
    side, step = divmod(position, N_SLOTS // 4)
    along = step / (N_SLOTS // 4)
    return [(along, 0.0), (1.0, along), (1.0 - along, 1.0), (0.0, 1.0 - along)][side]


@dataclass(frozen=True)
class BoxFill:
    ship: int
    """the shipment in the box (-1 none)"""
    sorted_pieces: int
    pieces: int
    swapping: bool


@dataclass(frozen=True)
class ConveyorItem:
    serial: int
    """the item's number on its conveyor (the how-manieth put there this episode, from 0): its identity"""
    x: int
    kind: int


@dataclass(frozen=True)
class FrameModel:
    """What one picture shows, all taken from the snapshot at `tick`."""

    tick: int
    conveyors: tuple[tuple[tuple[int, int], ...], ...]
    """per conveyor, its items (x, type), head first"""
    picked: tuple[int, ...]
    """per conveyor, the items that left it at the head so far (snapshot n_picked)"""
    carousel: tuple[int, ...]
    """type or -1 per slot 0..27"""
    phase: int
    """slot k is at position (k + phase) mod 28"""
    boxes: tuple[BoxFill, ...]
    pr1_pos: int
    pr1_held: tuple[int, ...]
    pr2_pos: int
    pr2_held: int
    orders_done: int
    orders_left: int
    items_sorted: int
    policies: tuple[str, ...]
    """policy id per agent (FR, PC, PR1, PR2)"""

    @property
    def items_per_conveyor(self) -> tuple[int, ...]:
        return tuple(len(items) for items in self.conveyors)

    @property
    def carousel_occupancy(self) -> int:
        return sum(slot >= 0 for slot in self.carousel)

    def conveyor_items(self, conveyor: int) -> tuple[ConveyorItem, ...]:
        """Conveyor `conveyor`'s items, head first, each with its serial: items never overtake, leave only at the
        head and enter only behind the last, so the head is the conveyor's item `picked`."""
        first = self.picked[conveyor]
        return tuple(ConveyorItem(first + i, x, kind) for i, (x, kind) in enumerate(self.conveyors[conveyor]))


def frame_model(snapshot: dict, orders: OrderSet, policies: tuple[str, ...]) -> FrameModel:
    boxes = []
    for box in snapshot["boxes"]:
        pieces = sum(count for _, count in orders.need[box["ship"]]) if box["ship"] >= 0 else 0
        left = sum(count for _, count in box["unsorted"])
        boxes.append(BoxFill(box["ship"], pieces - left, pieces, box["swap_timer"] > 0))
    in_progress = sum(not box["completed"] and box["ship"] >= 0 for box in snapshot["boxes"])
    done = snapshot["n_alloc"] - in_progress
    return FrameModel(
        tick=snapshot["t"],
        conveyors=tuple(tuple((x, kind) for x, kind in conveyor["items"]) for conveyor in snapshot["conveyors"]),
        picked=tuple(conveyor["n_picked"] for conveyor in snapshot["conveyors"]),
        carousel=tuple(snapshot["carousel"]),
        phase=snapshot["phase"],
        boxes=tuple(boxes),
        pr1_pos=snapshot["pr1"]["pos"],
        pr1_held=tuple(snapshot["pr1"]["held"]),
        pr2_pos=snapshot["pr2"]["pos"],
        pr2_held=snapshot["pr2"]["held"],
        orders_done=done,
        orders_left=orders.n_ship - done,
        items_sorted=snapshot["n_sorted"],
        policies=policies,
    )
