"""One frame of the warehouse, drawn like the paper's Fig. 1 (AOPE_SPEC.md §3 and §9 for the geometry).

aope_sim_node.viz.frame.frame_model turns a Simulator.snapshot() into what a frame shows — the `FrameModel`, which
tests compare with the snapshot, and which the simulator node's markers show too — and `draw` paints only that
model with Pillow into a palette image (a few flat colours: small GIFs,
fast frames). Left to right: the three conveyors running to the pick point (the last 30 item places magnified,
storage locations L1..L6 marked), PR1 at the conveyor it stands at, the carousel's 28 slots, PR2 at its box, and
the four flow-rack boxes with their fill (sorted pieces / pieces of the shipment; grey while a box is swapped).
Item colours are the item types.
"""

from __future__ import annotations

from PIL import Image, ImageDraw, ImageFont

from aope_interfaces_py.agents import AGENT_NAMES, tick_to_s
from aope_sim_node.viz.frame import (
    N_LOCATIONS,
    N_SLOTS,
    QUEUE_PLACES,
    QUEUE_SHARE,
    TYPE_COLOURS,
    FrameModel,
    carousel_point,
    conveyor_share,
    entry_x,
)

__all__ = ["HEIGHT", "WIDTH", "draw"]

WIDTH, HEIGHT = 800, 296
"""frame size in pixels (multiples of 8, as the H.264 encoder's macro blocks want)"""

_BASE = [(255, 255, 255), (30, 30, 30), (235, 235, 235), (150, 150, 150), (90, 90, 90), (250, 244, 220),
         (60, 110, 180), (210, 60, 50)]
WHITE, BLACK, LIGHT, GREY, DARK, QUEUE, BLUE, RED = range(len(_BASE))
_PALETTE = [channel for colour in [*_BASE, *TYPE_COLOURS] for channel in colour]

CONVEYOR_Y = (130, 180, 230)
CONVEYOR_LEFT, PICK_X = 20, 420
QUEUE_LEFT = CONVEYOR_LEFT + (1 - QUEUE_SHARE) * (PICK_X - CONVEYOR_LEFT)
PR1_X = 440
CAROUSEL = (475, 95, 605, 255)
"""left, top, right, bottom of the carousel's slot positions"""
PR2_X = 630
BOX_X = 660
BOX_W, BOX_H = 110, 30
BOX_Y = tuple(CAROUSEL[1] + 10 + 40 * b for b in range(4))


def _type_colour(kind: int) -> int:
    return len(_BASE) + kind % len(TYPE_COLOURS)


def _conveyor_x(x: int) -> float:
    """Screen x of conveyor position x (the queue zone magnified: frame.conveyor_share)."""
    return CONVEYOR_LEFT + conveyor_share(x) * (PICK_X - CONVEYOR_LEFT)


def _slot_xy(position: int) -> tuple[float, float]:
    """Screen centre of carousel position p."""
    left, top, right, bottom = CAROUSEL
    u, v = carousel_point(position)
    return left + u * (right - left), top + v * (bottom - top)


_FONT = ImageFont.load_default(size=13)
_SMALL = ImageFont.load_default(size=10)


def _item(canvas: ImageDraw.ImageDraw, x: float, y: float, kind: int, size: int = 4) -> None:
    canvas.rectangle((x - size / 2, y - size / 2, x + size / 2, y + size / 2), fill=_type_colour(kind))


def _background() -> Image.Image:
    image = Image.new("P", (WIDTH, HEIGHT), WHITE)
    image.putpalette(_PALETTE)
    canvas = ImageDraw.Draw(image)
    for c, y in enumerate(CONVEYOR_Y):
        canvas.rectangle((QUEUE_LEFT, y - 6, PICK_X, y + 6), fill=QUEUE)
        canvas.line((CONVEYOR_LEFT, y, PICK_X, y), fill=GREY, width=1)
        canvas.text((CONVEYOR_LEFT - 2, y - 20), f"PC {c}", fill=DARK, font=_SMALL)
    for location in range(N_LOCATIONS):
        x = _conveyor_x(entry_x(location))
        canvas.line((x, CONVEYOR_Y[0] - 10, x, CONVEYOR_Y[-1] + 10), fill=LIGHT)
        canvas.text((x - 6, CONVEYOR_Y[-1] + 14), f"L{location + 1}", fill=GREY, font=_SMALL)
    canvas.text((QUEUE_LEFT, CONVEYOR_Y[-1] + 14), f"last {QUEUE_PLACES} places", fill=GREY, font=_SMALL)
    canvas.text((PICK_X - 10, CONVEYOR_Y[0] - 40), "PR1", fill=DARK, font=_SMALL)
    canvas.text((CAROUSEL[0] + 30, CAROUSEL[1] - 28), "carousel", fill=DARK, font=_SMALL)
    canvas.text((PR2_X - 10, CAROUSEL[1] - 28), "PR2", fill=DARK, font=_SMALL)
    canvas.text((BOX_X, CAROUSEL[1] - 28), "FR boxes", fill=DARK, font=_SMALL)
    canvas.text((12, HEIGHT - 18), "item colour = item type;  conveyor counts at the pick point;  boxes: sorted "
                "pieces / pieces of the shipment", fill=GREY, font=_SMALL)
    return image


_BACKGROUND = _background()


def draw(model: FrameModel) -> Image.Image:
    """The frame of `model` (a palette image of WIDTH × HEIGHT)."""
    image = _BACKGROUND.copy()
    canvas = ImageDraw.Draw(image)
    for y, items in zip(CONVEYOR_Y, model.conveyors):
        for x, kind in items:
            _item(canvas, _conveyor_x(x), y, kind)
    for c, y in enumerate(CONVEYOR_Y):
        canvas.text((PICK_X + 4, y - 18), f"{model.items_per_conveyor[c]}", fill=GREY, font=_SMALL)
    pr1_y = CONVEYOR_Y[model.pr1_pos]
    canvas.rectangle((PR1_X - 9, pr1_y - 9, PR1_X + 9, pr1_y + 9), outline=BLUE, width=2)
    for kind in model.pr1_held:
        _item(canvas, PR1_X, pr1_y, kind, 8)
    for slot, kind in enumerate(model.carousel):
        x, y = _slot_xy((slot + model.phase) % N_SLOTS)
        if kind >= 0:
            _item(canvas, x, y, kind, 9)
        else:
            canvas.rectangle((x - 4, y - 4, x + 4, y + 4), outline=LIGHT)
    pr2_y = BOX_Y[model.pr2_pos] + BOX_H / 2
    canvas.rectangle((PR2_X - 9, pr2_y - 9, PR2_X + 9, pr2_y + 9), outline=BLUE, width=2)
    if model.pr2_held >= 0:
        _item(canvas, PR2_X, pr2_y, model.pr2_held, 8)
    for y, box in zip(BOX_Y, model.boxes):
        if box.swapping or box.ship < 0:
            canvas.rectangle((BOX_X, y, BOX_X + BOX_W, y + BOX_H), fill=LIGHT, outline=GREY)
            canvas.text((BOX_X + 4, y + 8), "box swap" if box.swapping else "empty", fill=DARK, font=_SMALL)
            continue
        filled = BOX_W * box.sorted_pieces / box.pieces
        canvas.rectangle((BOX_X, y, BOX_X + filled, y + BOX_H), fill=BLUE)
        canvas.rectangle((BOX_X, y, BOX_X + BOX_W, y + BOX_H), outline=DARK)
        canvas.text((BOX_X + BOX_W + 4, y + 8), f"{box.sorted_pieces}/{box.pieces}", fill=DARK, font=_SMALL)
    canvas.text((12, 10), f"t = {tick_to_s(model.tick):7.1f} s    orders done {model.orders_done}, left "
                          f"{model.orders_left}    items sorted {model.items_sorted}", fill=BLACK, font=_FONT)
    canvas.text((12, 32), "   ".join(f"{name} {policy}" for name, policy in zip(AGENT_NAMES, model.policies)),
                fill=DARK, font=_FONT)
    return image
