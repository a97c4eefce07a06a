"""The scene: fixed-size arrays describing one indoor house made of boxes.

Every static surface is a box (yaw rotation allowed) standing in a house whose footprint spans
``[0, extent_x] × [0, extent_y]`` metres.  Slot 0 is the floor, slot 1 the ceiling; slots 2.. are
walls and furniture.  Unused slots have ``box_valid = False`` and are parked far below the floor
(``PARKED_Z``) with a tiny size, so no ray and no contact can ever reach them.

The occupancy grid ``free`` is for the agent's *centre*: a cell is True when a capsule of the
agent's radius standing at the cell centre touches no obstacle **and** the cell belongs to the
single connected free region used for navigation.  Cell ``(i, j)`` has its centre at
``((i + 0.5) * GRID_CELL, (j + 0.5) * GRID_CELL)``.

A `Scene` holds numpy arrays when built on the host and jax arrays once stacked into a bank; a
bank is the same dataclass with a leading scene axis on every field.
"""

from __future__ import annotations

import numpy as np
from flax import struct

FLOOR_SLOT = 0
CEILING_SLOT = 1
FIRST_OBJECT_SLOT = 2
DEFAULT_NUM_BOXES = 64
GRID_CELL = 0.1  # metres per occupancy cell
GRID_SIZE = 160  # cells per side: houses up to 16 m × 16 m
PARKED_Z = -50.0  # where unused box slots are parked
PARKED_HALF = 0.01
WALL_HEIGHT = 2.6  # floor-to-ceiling height in metres
NUM_PATTERNS = 4  # surface patterns: 0 plain, 1 stripes, 2 checks, 3 dots


@struct.dataclass
class Scene:
    """One house (or, with a leading axis S on every field, a bank of S houses).

    Fields (B = number of box slots, G = GRID_SIZE):
      box_center:  (B, 3) float32, metres.
      box_half:    (B, 3) float32, half sizes along the box's own axes.
      box_yaw:     (B,) float32, rotation about +z in radians.
      box_rgb:     (B, 3) float32 in [0, 1], base colour.
      box_pattern: (B,) int32 in [0, NUM_PATTERNS), surface pattern id.
      box_valid:   (B,) bool.
      free:        (G, G) bool, navigable agent-centre cells (reachable from each other).
      extent:      (2,) float32, footprint size in metres (x, y).
      height:      () float32, ceiling height in metres.
      scene_id:    () int32, global id (split membership is decided by it).
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    box_rgb: np.ndarray
    box_pattern: np.ndarray
    box_valid: np.ndarray
    free: np.ndarray
    extent: np.ndarray
    height: np.ndarray
    scene_id: np.ndarray

    @property
    def num_boxes(self) -> int:
        return int(self.box_valid.shape[-1])


def empty_box_arrays(num_boxes: int) -> dict[str, np.ndarray]:
    """Box arrays with every slot parked and invalid; shapes as in `Scene`."""
    if num_boxes < FIRST_OBJECT_SLOT + 1:
        raise ValueError(f"num_boxes must be at least {FIRST_OBJECT_SLOT + 1}, got {num_boxes}")
    center = np.zeros((num_boxes, 3), np.float32)
    center[:, 2] = PARKED_Z
    return dict(
        box_center=center,
        box_half=np.full((num_boxes, 3), PARKED_HALF, np.float32),
        box_yaw=np.zeros((num_boxes,), np.float32),
        box_rgb=np.full((num_boxes, 3), 0.5, np.float32),
        box_pattern=np.zeros((num_boxes,), np.int32),
        box_valid=np.zeros((num_boxes,), bool),
    )


def stack_scenes(scenes: list[Scene]) -> Scene:
    """Stacks S scenes of equal box count into a bank: every field gains a leading axis S."""
    if not scenes:
        raise ValueError("stack_scenes needs at least one scene")
    counts = {s.num_boxes for s in scenes}
    if len(counts) != 1:
        raise ValueError(f"scenes have different box counts {sorted(counts)}; build them with one num_boxes")
    fields = {k: np.stack([np.asarray(getattr(s, k)) for s in scenes]) for k in Scene.__dataclass_fields__}
    return Scene(**fields)


def scene_at(bank: Scene, index) -> Scene:
    """Scene `index` of a bank (works on numpy banks, jax banks and traced indices)."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[index], bank)


def cell_centers(grid_size: int = GRID_SIZE) -> np.ndarray:
    """(G,) float32 cell-centre coordinates along one axis, metres."""
    return ((np.arange(grid_size) + 0.5) * GRID_CELL).astype(np.float32)
