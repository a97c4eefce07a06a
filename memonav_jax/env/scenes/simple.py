"""Hand-made box scenes: a walled room with optional obstacles (tests, the trivial training scene)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from memonav_jax.env.scenes.occupancy import free_cells
from memonav_jax.env.scenes.scene import (
    CEILING_SLOT,
    DEFAULT_NUM_BOXES,
    FIRST_OBJECT_SLOT,
    FLOOR_SLOT,
    WALL_HEIGHT,
    Scene,
    empty_box_arrays,
)

WALL_HALF_THICKNESS = 0.05

# (centre x, centre y, half x, half y, height, yaw) of one obstacle standing on the floor
Obstacle = tuple[float, float, float, float, float, float]


def set_box(arrays: dict, slot: int, center, half, yaw=0.0, rgb=(0.6, 0.6, 0.6), pattern=0) -> None:
    """Writes one valid box into the box arrays of `empty_box_arrays` (in place)."""
    if slot >= len(arrays["box_valid"]):
        raise ValueError(f"box slot {slot} out of range: the scene has {len(arrays['box_valid'])} slots")
    arrays["box_center"][slot] = center
    arrays["box_half"][slot] = half
    arrays["box_yaw"][slot] = yaw
    arrays["box_rgb"][slot] = rgb
    arrays["box_pattern"][slot] = pattern
    arrays["box_valid"][slot] = True


def set_floor_and_ceiling(arrays: dict, extent, height: float = WALL_HEIGHT,
                          floor_rgb=(0.55, 0.45, 0.35), ceiling_rgb=(0.9, 0.9, 0.88),
                          floor_pattern: int = 2, ceiling_pattern: int = 0) -> None:
    """Fills the floor and ceiling slots: thin boxes covering the footprint with a margin."""
    ex, ey = float(extent[0]), float(extent[1])
    half = (ex / 2 + 0.5, ey / 2 + 0.5, 0.05)
    set_box(arrays, FLOOR_SLOT, (ex / 2, ey / 2, -0.05), half, rgb=floor_rgb, pattern=floor_pattern)
    set_box(arrays, CEILING_SLOT, (ex / 2, ey / 2, height + 0.05), half, rgb=ceiling_rgb, pattern=ceiling_pattern)


def outer_wall_boxes(extent, height: float = WALL_HEIGHT) -> list[tuple]:
    """(center, half) of the four walls enclosing ``[0, ex] × [0, ey]`` (inner faces on the border)."""
    ex, ey, t, hz = float(extent[0]), float(extent[1]), WALL_HALF_THICKNESS, height / 2
    return [
        ((ex / 2, -t, hz), (ex / 2 + 2 * t, t, hz)),
        ((ex / 2, ey + t, hz), (ex / 2 + 2 * t, t, hz)),
        ((-t, ey / 2, hz), (t, ey / 2 + 2 * t, hz)),
        ((ex + t, ey / 2, hz), (t, ey / 2 + 2 * t, hz)),
    ]


def finish_scene(arrays: dict, extent, scene_id: int, height: float = WALL_HEIGHT) -> Scene:
    """Computes the navigable grid and returns the `Scene`."""
    extent = np.asarray(extent, np.float32)
    free = free_cells(arrays["box_center"], arrays["box_half"], arrays["box_yaw"], arrays["box_valid"], extent)
    return Scene(**arrays, free=free, extent=extent, height=np.float32(height), scene_id=np.int32(scene_id))


def box_room(extent: Sequence[float] = (4.0, 4.0), obstacles: Sequence[Obstacle] = (),
             num_boxes: int = DEFAULT_NUM_BOXES, scene_id: int = 0) -> Scene:
    """A single walled room of size ``extent`` (metres) with the given obstacles.

    Wall colours differ per side so headings are distinguishable.
    """
    arrays = empty_box_arrays(num_boxes)
    set_floor_and_ceiling(arrays, extent)
    wall_colours = [(0.8, 0.3, 0.3), (0.3, 0.7, 0.3), (0.3, 0.4, 0.8), (0.8, 0.8, 0.3)]
    slot = FIRST_OBJECT_SLOT
    for (center, half), rgb in zip(outer_wall_boxes(extent), wall_colours):
        set_box(arrays, slot, center, half, rgb=rgb, pattern=1)
        slot += 1
    for cx, cy, hx, hy, h, yaw in obstacles:
        set_box(arrays, slot, (cx, cy, h / 2), (hx, hy, h / 2), yaw=yaw, rgb=(0.4, 0.3, 0.2), pattern=3)
        slot += 1
    return finish_scene(arrays, extent, scene_id)
