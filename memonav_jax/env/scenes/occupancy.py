"""Occupancy of a box scene for the agent's centre, and its navigable connected region.

One notion of passable: the grid, and with it the episode sampler and the shortest-path expert,
use the clearance the physics really needs.  `motion.move` collides a sphere of the agent's
radius plus `CONTACT_SKIN` (the skin that makes contacts appear before the true disc touches,
since MJX's box colliders ignore margins), and two obstacles both inside the skin wedge it; the
physics was kept and the grid follows it, because shrinking the skin would let the agent walk
into walls.  A cell is blocked when a disc of `NAVIGATION_RADIUS` at its centre overlaps the
footprint of any valid box that rises into the agent's height band (floor and ceiling
excluded).  `NAVIGATION_RADIUS` is the skin sphere's radius less `WEDGE_SQUEEZE`, the overlap
with both sides of a gap that the soft contacts still slide through from every approach: a
head-on walk crosses a gap iff it is at least ``2 * NAVIGATION_RADIUS`` (0.538 m) wide
(tests/env/test_passable.py checks this at 1 cm steps), so the grid calls a gap free exactly
when the physics crosses it.

The navigable region is the largest 4-connected component of unblocked cells inside the
footprint; every other cell is marked not free, so every free cell is reachable from every other.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, GRID_CELL, GRID_SIZE, cell_centers

AGENT_RADIUS = 0.18
AGENT_HEIGHT = 0.88
CONTACT_SKIN = 0.0949  # metres the physics inflates the agent's collision sphere by (motion.py)
WEDGE_SQUEEZE = 0.006  # overlap with both sides of a gap that the physics still slides through
NAVIGATION_RADIUS = AGENT_RADIUS + CONTACT_SKIN - WEDGE_SQUEEZE  # clearance of a free cell centre


def blocked_cells(
    box_center: np.ndarray,
    box_half: np.ndarray,
    box_yaw: np.ndarray,
    box_valid: np.ndarray,
    extent: np.ndarray,
    radius: float = NAVIGATION_RADIUS,
    agent_height: float = AGENT_HEIGHT,
    grid_size: int = GRID_SIZE,
) -> np.ndarray:
    """(G, G) bool: cells whose centre is closer than `radius` to an obstacle or outside the house.

    Box arrays are those of `Scene` ((B, 3), (B, 3), (B,), (B,)); slots before
    FIRST_OBJECT_SLOT (floor, ceiling) never block.
    """
    xs = cell_centers(grid_size)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    blocked = (gx < radius) | (gy < radius) | (gx > extent[0] - radius) | (gy > extent[1] - radius)
    for k in range(FIRST_OBJECT_SLOT, len(box_valid)):
        if not box_valid[k]:
            continue
        bottom = box_center[k, 2] - box_half[k, 2]
        top = box_center[k, 2] + box_half[k, 2]
        if top <= 0.0 or bottom >= agent_height:
            continue
        window = _box_window(box_center[k], box_half[k], box_yaw[k], radius, grid_size)
        if window is None:
            continue
        c, s = np.cos(box_yaw[k]), np.sin(box_yaw[k])
        dx, dy = gx[window] - box_center[k, 0], gy[window] - box_center[k, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # cell centre in the box frame
        ox = np.maximum(np.abs(lx) - box_half[k, 0], 0.0)
        oy = np.maximum(np.abs(ly) - box_half[k, 1], 0.0)
        blocked[window] |= ox * ox + oy * oy < radius * radius
    return blocked


def _box_window(center, half, yaw, radius: float, grid_size: int):
    """(slice, slice) of the cells a box can block: its rotated footprint's AABB grown by `radius`
    and one cell (None when that lies off the grid).  Cells outside are farther than `radius`."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    reach = np.array([c * half[0] + s * half[1], s * half[0] + c * half[1]]) + radius + GRID_CELL
    lo = np.maximum(np.floor((center[:2] - reach) / GRID_CELL).astype(int), 0)
    hi = np.minimum(np.ceil((center[:2] + reach) / GRID_CELL).astype(int), grid_size)
    if np.any(lo >= hi):
        return None
    return slice(lo[0], hi[0]), slice(lo[1], hi[1])


def navigable_region(blocked: np.ndarray) -> np.ndarray:
    """(G, G) bool: the largest 4-connected component of ``~blocked`` (all False if none)."""
    labels, count = ndimage.label(~blocked)
    if count == 0:
        return np.zeros_like(blocked)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def free_cells(box_center, box_half, box_yaw, box_valid, extent, grid_size: int = GRID_SIZE) -> np.ndarray:
    """(G, G) bool navigable cells of a box scene: unblocked and in the main connected region."""
    return navigable_region(blocked_cells(box_center, box_half, box_yaw, box_valid, extent, grid_size=grid_size))


def cell_of(xy: np.ndarray) -> np.ndarray:
    """Integer cell indices (..., 2) of metric positions (..., 2)."""
    return np.floor(np.asarray(xy) / GRID_CELL).astype(np.int32)
