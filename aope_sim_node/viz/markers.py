"""The warehouse as markers, and what changed between two scenes (no ROS): what the simulator node publishes on
/aope/sim/markers (aope_sim_node.viz.feed turns these into visualization_msgs/MarkerArray).

`scene_markers` lays a FrameModel (aope_sim_node.viz.frame) out in metres in the one fixed frame `aope` (x to the
pick point and on to the flow rack, y up, z up), like the rendered frames: the three conveyors left, PR1 at the
pick points, the carousel, PR2, the four flow-rack boxes right. Every marker has a stable key (namespace, id):

    namespace  id                              what                                        present while
    static     0, 1, ...                       belts, queue zones, storage locations L1..L6,  always
                                               carousel track, box outlines, labels
    item       conveyor·1,000,000 + serial     an item on a conveyor (its serial: the how-    it is on the conveyor
                                               manieth put there, frame.ConveyorItem)
    carousel   slot 0..27                      the item in a carousel slot (the slot turns)  the slot holds one
    robot      0 PR1, 1 PR2                    the robot at its conveyor / box                always
    held       0 PR1, 1 PR2                    the item the robot holds                      it holds one
    box        0..3                            the box's fill (sorted pieces / pieces)       it holds sorted pieces
    box_label  0..3                            'sorted/pieces', 'box swap' or 'empty'         always
    info       0 time and orders, 1 policies   text above the scene                          always

`scene_diff` gives what changed from one scene to the next: the markers that are new or differ, and the keys of
those that left (to be sent as DELETE).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum

from aope_interfaces_py.agents import AGENT_NAMES, tick_to_s
from aope_sim_node.viz.frame import (
    N_LOCATIONS,
    N_SLOTS,
    QUEUE_SHARE,
    FrameModel,
    carousel_point,
    conveyor_share,
    entry_x,
    type_colour,
)

__all__ = ["FRAME_ID", "ITEM_ID_STRIDE", "Key", "MarkerDiff", "MarkerSpec", "Shape", "scene_diff", "scene_markers"]

FRAME_ID = "aope"
"""the one fixed frame of every marker"""
ITEM_ID_STRIDE = 1_000_000
"""item ids: conveyor · ITEM_ID_STRIDE + the item's serial on it"""

Key = tuple[str, int]
"""(namespace, id): a marker's identity"""
Point = tuple[float, float, float]
Colour = tuple[float, float, float, float]


class Shape(IntEnum):
    """visualization_msgs/Marker's type constants used here."""

    CUBE = 1
    LINE_STRIP = 4
    TEXT_VIEW_FACING = 9


@dataclass(frozen=True)
class MarkerSpec:
    """One marker, as visualization_msgs/Marker holds it (pose without rotation; sizes and colours as floats)."""

    namespace: str
    id: int
    shape: Shape
    position: Point
    scale: Point
    colour: Colour
    points: tuple[Point, ...] = ()
    text: str = ""

    @property
    def key(self) -> Key:
        return self.namespace, self.id


@dataclass(frozen=True)
class MarkerDiff:
    changed: tuple[MarkerSpec, ...]
    """new markers and those that differ (sent as ADD, which also modifies)"""
    deleted: tuple[Key, ...]
    """markers that left (sent as DELETE)"""

    def __bool__(self) -> bool:
        return bool(self.changed or self.deleted)


# the layout, in metres
_BELT_LENGTH = 8.0
_CONVEYOR_Y = (0.0, -0.6, -1.2)
_PR1_X = _BELT_LENGTH + 0.4
_CAROUSEL = (9.0, 0.3, 11.0, -1.5)
"""left, top, right, bottom of the carousel's track"""
_PR2_X = 11.5
_BOX_LEFT, _BOX_WIDTH, _BOX_HEIGHT = 12.0, 1.6, 0.4
_BOX_Y = tuple(0.15 - 0.55 * box for box in range(4))
_TOP_Y, _BOTTOM_Y = 0.3, -1.5
_ITEM, _SLOT_ITEM, _HELD, _ROBOT = 0.09, 0.18, 0.2, 0.36
"""cube sizes (m): the queue's item places are 0.1 m apart"""
_TEXT = 0.22

_GREY: Colour = (0.6, 0.6, 0.6, 1.0)
_LIGHT: Colour = (0.85, 0.85, 0.85, 1.0)
_QUEUE: Colour = (0.98, 0.96, 0.86, 1.0)
_DARK: Colour = (0.2, 0.2, 0.2, 1.0)
_BLUE: Colour = (0.24, 0.43, 0.71, 1.0)
_ROBOT_COLOUR: Colour = (0.24, 0.43, 0.71, 0.35)


def _type_rgba(kind: int) -> Colour:
    red, green, blue = type_colour(kind)
    return red / 255, green / 255, blue / 255, 1.0


def _belt_x(share: float) -> float:
    return share * _BELT_LENGTH


def _slot_xy(position: int) -> tuple[float, float]:
    left, top, right, bottom = _CAROUSEL
    u, v = carousel_point(position)
    return left + u * (right - left), top + v * (bottom - top)


def _text(namespace: str, marker_id: int, x: float, y: float, text: str, colour: Colour = _DARK,
          size: float = _TEXT) -> MarkerSpec:
    return MarkerSpec(namespace, marker_id, Shape.TEXT_VIEW_FACING, (x, y, 0.2), (0.0, 0.0, size), colour, text=text)


def _cube(namespace: str, marker_id: int, x: float, y: float, size: Point, colour: Colour) -> MarkerSpec:
    return MarkerSpec(namespace, marker_id, Shape.CUBE, (x, y, size[2] / 2), size, colour)


def _static_markers() -> tuple[MarkerSpec, ...]:
    markers: list[MarkerSpec] = []

    def add(**fields: object) -> None:
        markers.append(MarkerSpec("static", len(markers), **fields))  # type: ignore[arg-type]

    queue_length = QUEUE_SHARE * _BELT_LENGTH
    for conveyor, y in enumerate(_CONVEYOR_Y):
        add(shape=Shape.CUBE, position=(_BELT_LENGTH / 2, y, -0.01), scale=(_BELT_LENGTH, 0.2, 0.02), colour=_LIGHT)
        add(shape=Shape.CUBE, position=(_BELT_LENGTH - queue_length / 2, y, -0.005),
            scale=(queue_length, 0.22, 0.02), colour=_QUEUE)
        add(shape=Shape.TEXT_VIEW_FACING, position=(-0.5, y, 0.2), scale=(0.0, 0.0, _TEXT), colour=_DARK,
            text=f"PC {conveyor}")
    for location in range(N_LOCATIONS):
        x = _belt_x(conveyor_share(entry_x(location)))
        add(shape=Shape.CUBE, position=(x, (_TOP_Y + _BOTTOM_Y) / 2, 0.0), scale=(0.02, _TOP_Y - _BOTTOM_Y, 0.01),
            colour=_GREY)
        add(shape=Shape.TEXT_VIEW_FACING, position=(x, _BOTTOM_Y - 0.3, 0.2), scale=(0.0, 0.0, _TEXT * 0.8),
            colour=_GREY, text=f"L{location + 1}")
    track = tuple((*_slot_xy(position), 0.0) for position in (*range(N_SLOTS), 0))
    add(shape=Shape.LINE_STRIP, position=(0.0, 0.0, 0.0), scale=(0.02, 0.0, 0.0), colour=_GREY, points=track)
    for y in _BOX_Y:
        top, bottom = y + _BOX_HEIGHT / 2, y - _BOX_HEIGHT / 2
        right = _BOX_LEFT + _BOX_WIDTH
        outline = ((_BOX_LEFT, top, 0.0), (right, top, 0.0), (right, bottom, 0.0), (_BOX_LEFT, bottom, 0.0),
                   (_BOX_LEFT, top, 0.0))
        add(shape=Shape.LINE_STRIP, position=(0.0, 0.0, 0.0), scale=(0.02, 0.0, 0.0), colour=_DARK, points=outline)
    for text, x in (("PR1", _PR1_X), ("carousel", (_CAROUSEL[0] + _CAROUSEL[2]) / 2), ("PR2", _PR2_X),
                    ("FR boxes", _BOX_LEFT + _BOX_WIDTH / 2)):
        add(shape=Shape.TEXT_VIEW_FACING, position=(x, _TOP_Y + 0.35, 0.2), scale=(0.0, 0.0, _TEXT), colour=_DARK,
            text=text)
    return tuple(markers)


_STATIC = _static_markers()


def scene_markers(model: FrameModel) -> dict[Key, MarkerSpec]:
    """Every marker of the scene of `model`, by key (see the module docstring)."""
    markers = list(_STATIC)
    for conveyor, y in enumerate(_CONVEYOR_Y):
        for item in model.conveyor_items(conveyor):
            markers.append(_cube("item", conveyor * ITEM_ID_STRIDE + item.serial, _belt_x(conveyor_share(item.x)), y,
                                 (_ITEM, _ITEM, _ITEM), _type_rgba(item.kind)))
    for slot, kind in enumerate(model.carousel):
        if kind >= 0:
            markers.append(_cube("carousel", slot, *_slot_xy((slot + model.phase) % N_SLOTS),
                                 (_SLOT_ITEM, _SLOT_ITEM, _SLOT_ITEM), _type_rgba(kind)))
    pr1_y, pr2_y = _CONVEYOR_Y[model.pr1_pos], _BOX_Y[model.pr2_pos]
    markers.append(_cube("robot", 0, _PR1_X, pr1_y, (_ROBOT, _ROBOT, _ROBOT), _ROBOT_COLOUR))
    markers.append(_cube("robot", 1, _PR2_X, pr2_y, (_ROBOT, _ROBOT, _ROBOT), _ROBOT_COLOUR))
    for robot, (x, y, held) in enumerate(((_PR1_X, pr1_y, model.pr1_held[:1]), (_PR2_X, pr2_y,
                                                                                 (model.pr2_held,)))):
        if held and held[0] >= 0:
            markers.append(_cube("held", robot, x, y, (_HELD, _HELD, _HELD), _type_rgba(held[0])))
    for box, y in enumerate(_BOX_Y):
        fill = model.boxes[box] if box < len(model.boxes) else None  # the boxes come one by one at the start
        if fill is None or fill.swapping or fill.ship < 0:
            label = "box swap" if fill is not None and fill.swapping else "empty"
        else:
            label = f"{fill.sorted_pieces}/{fill.pieces}"
            if fill.sorted_pieces:
                width = _BOX_WIDTH * fill.sorted_pieces / fill.pieces
                markers.append(_cube("box", box, _BOX_LEFT + width / 2, y, (width, _BOX_HEIGHT, 0.05), _BLUE))
        markers.append(_text("box_label", box, _BOX_LEFT + _BOX_WIDTH + 0.5, y, label))
    markers.append(_text("info", 0, _BELT_LENGTH / 2, _TOP_Y + 1.1,
                         f"t = {tick_to_s(model.tick):.1f} s   orders done {model.orders_done}, left "
                         f"{model.orders_left}   items sorted {model.items_sorted}", _DARK, _TEXT * 1.3))
    markers.append(_text("info", 1, _BELT_LENGTH / 2, _TOP_Y + 0.75,
                         "   ".join(f"{name} {policy}" for name, policy in zip(AGENT_NAMES, model.policies))))
    return {marker.key: marker for marker in markers}


def scene_diff(before: Mapping[Key, MarkerSpec], after: Mapping[Key, MarkerSpec]) -> MarkerDiff:
    """What turns scene `before` into `after`: the markers new or changed, in `after`'s order, and the keys of
    those gone, in `before`'s order."""
    return MarkerDiff(tuple(marker for key, marker in after.items() if before.get(key) != marker),
                      tuple(key for key in before if key not in after))
