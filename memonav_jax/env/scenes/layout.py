"""Floor plans of procedural houses: a footprint split recursively into rooms, walls with doorways.

Coordinates are metres in the house frame; the footprint is ``[0, ex] × [0, ey]``.  A room is a
rectangle ``(x0, y0, x1, y1)`` between wall centre lines (or the footprint border, where the
outer walls' inner faces lie).  Splitting a room adds one interior wall along the split line,
spanning the room, with one doorway; the two halves are connected through it, so by induction
every room is reachable from every other.  A later split never ends its wall inside (or within
`door_clearance` of) an existing doorway, so doorways stay open.

`wall_boxes` turns a plan into boxes: outer walls cut into one segment per room side (each in its
room's colour) and interior wall pieces on both sides of each doorway, plus a lintel above each
doorway.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from memonav_jax.env.scenes.scene import WALL_HEIGHT
from memonav_jax.env.scenes.simple import WALL_HALF_THICKNESS

DOOR_HEIGHT = 2.1  # metres: underside of a doorway's lintel
_EPS = 1e-6

Rect = tuple[float, float, float, float]  # (x0, y0, x1, y1)


class Box(NamedTuple):
    """One box as `simple_scenes.set_box` takes it: centre (3,), half sizes (3,), yaw, rgb (3,), pattern."""

    center: tuple
    half: tuple
    yaw: float
    rgb: tuple
    pattern: int


@dataclasses.dataclass(frozen=True)
class LayoutConfig:
    """Floor-plan settings (lengths in metres).

    rooms: inclusive range of the room count drawn per house.
    side: range of each footprint side (the 16 m grid needs side ≤ 15.7 for a 0.3 m margin).
    room_area: range of the mean room area (m²) that sizes the footprint.
    aspect: range of the footprint aspect ratio x / y.
    min_room_side: no room side (between wall centre lines) is shorter.
    split_fraction: range of a split's position as a fraction of the room side.
    door_width: range of doorway widths (≥ 0.9 so the 0.18 m-radius agent passes easily).
    door_clearance: distance from a doorway edge to the end of its wall (and to any wall
      that meets its wall).
    split_tries: split positions tried per room and axis before giving up on it.
    """

    rooms: tuple[int, int] = (3, 8)
    side: tuple[float, float] = (6.0, 14.0)
    room_area: tuple[float, float] = (9.0, 25.0)
    aspect: tuple[float, float] = (0.75, 1.33)
    min_room_side: float = 2.2
    split_fraction: tuple[float, float] = (0.3, 0.7)
    door_width: tuple[float, float] = (0.9, 1.2)
    door_clearance: float = 0.4
    split_tries: int = 8

    def __post_init__(self):
        if not 1 <= self.rooms[0] <= self.rooms[1]:
            raise ValueError(f"rooms must be a range (lo, hi) with 1 <= lo <= hi, got {self.rooms}")
        if not 0.0 < self.side[0] <= self.side[1] <= 15.7:
            raise ValueError(f"side must be a range within (0, 15.7] m (the grid is 16 m), got {self.side}")
        if self.door_width[0] < 0.9:
            raise ValueError(f"door_width must start at >= 0.9 m so the agent passes, got {self.door_width}")
        if self.min_room_side < 2 * self.door_clearance + self.door_width[1]:
            raise ValueError("min_room_side must leave room for the widest doorway and its clearances: "
                             f"need >= {2 * self.door_clearance + self.door_width[1]:.2f}, got {self.min_room_side}")


@dataclasses.dataclass(frozen=True)
class Wall:
    """An interior wall on the line ``x = coord`` (axis 0) or ``y = coord`` (axis 1).

    It runs along the other axis over ``[lo, hi]`` with the doorway ``[door_lo, door_hi]``.
    """

    axis: int
    coord: float
    lo: float
    hi: float
    door_lo: float
    door_hi: float


@dataclasses.dataclass(frozen=True)
class FloorPlan:
    """A house footprint `extent` (2,) metres, its rooms (list of `Rect`) and interior walls."""

    extent: np.ndarray
    rooms: list
    walls: list


def default_config() -> LayoutConfig:
    return LayoutConfig()


def sample_footprint(rng: np.random.Generator, num_rooms: int, cfg: LayoutConfig) -> np.ndarray:
    """(2,) float32 footprint (ex, ey) in metres, sized for `num_rooms` rooms, rounded to 0.1 m."""
    area = num_rooms * rng.uniform(*cfg.room_area)
    ex = np.clip(np.sqrt(area * rng.uniform(*cfg.aspect)), *cfg.side)
    ey = np.clip(area / ex, *cfg.side)
    return np.round(np.array([ex, ey]), 1).astype(np.float32)


def plan_house(rng: np.random.Generator, cfg: LayoutConfig = LayoutConfig()) -> FloorPlan:
    """Splits a sampled footprint into rooms; may return fewer rooms than drawn if splits run out."""
    num_rooms = int(rng.integers(cfg.rooms[0], cfg.rooms[1] + 1))
    extent = sample_footprint(rng, num_rooms, cfg)
    rooms: list = [(0.0, 0.0, float(extent[0]), float(extent[1]))]
    walls: list = []
    while len(rooms) < num_rooms and _split_some_room(rng, rooms, walls, cfg):
        pass
    return FloorPlan(extent=extent, rooms=rooms, walls=walls)


def _room_area(room: Rect) -> float:
    return (room[2] - room[0]) * (room[3] - room[1])


def _split_some_room(rng, rooms: list, walls: list, cfg: LayoutConfig) -> bool:
    """Splits one room in place (larger rooms first, with jitter); False when none can be split."""
    order = np.argsort([-_room_area(r) * rng.uniform(0.7, 1.3) for r in rooms])
    for index in order:
        room = rooms[index]
        for axis in _axis_order(rng, room):
            s = _split_position(rng, room, axis, walls, cfg)
            if s is None:
                continue
            walls.append(_make_wall(rng, room, axis, s, cfg))
            low, high = list(room), list(room)
            low[axis + 2], high[axis] = s, s
            rooms[index] = tuple(low)
            rooms.append(tuple(high))
            return True
    return False


def _axis_order(rng, room: Rect) -> list[int]:
    """Axes to split along: the longer side first, or a random order for near-square rooms."""
    wx, wy = room[2] - room[0], room[3] - room[1]
    if max(wx, wy) < 1.25 * min(wx, wy):
        return [0, 1] if rng.random() < 0.5 else [1, 0]
    return [0, 1] if wx >= wy else [1, 0]


def _split_position(rng, room: Rect, axis: int, walls: list, cfg: LayoutConfig) -> float | None:
    """A split coordinate along `axis` leaving both halves ≥ min_room_side and doorways open."""
    lo, hi = room[axis], room[axis + 2]
    if hi - lo < 2 * cfg.min_room_side:
        return None
    for _ in range(cfg.split_tries):
        s = round(lo + rng.uniform(*cfg.split_fraction) * (hi - lo), 1)
        s = min(max(s, lo + cfg.min_room_side), hi - cfg.min_room_side)
        if not _meets_doorway(room, axis, s, walls, cfg.door_clearance):
            return s
    return None


def _meets_doorway(room: Rect, axis: int, s: float, walls: list, clearance: float) -> bool:
    """Whether a new wall ``axis = s`` across `room` would end in or near a doorway."""
    other = 1 - axis
    ends = (room[other], room[other + 2])
    for w in walls:
        if w.axis != other or not any(abs(w.coord - e) < _EPS for e in ends):
            continue
        if w.door_lo - clearance < s < w.door_hi + clearance:
            return True
    return False


def _make_wall(rng, room: Rect, axis: int, s: float, cfg: LayoutConfig) -> Wall:
    """The wall ``axis = s`` spanning `room`, with a doorway away from both ends."""
    other = 1 - axis
    lo, hi = room[other], room[other + 2]
    width = rng.uniform(*cfg.door_width)
    centre = rng.uniform(lo + cfg.door_clearance + width / 2, hi - cfg.door_clearance - width / 2)
    return Wall(axis=axis, coord=s, lo=lo, hi=hi, door_lo=centre - width / 2, door_hi=centre + width / 2)


def room_interior(room: Rect, extent) -> Rect:
    """The floor of `room` inside its walls: interior walls take half their thickness off each side."""
    t = WALL_HALF_THICKNESS
    x0, y0, x1, y1 = room
    return (x0 + (t if x0 > _EPS else 0.0), y0 + (t if y0 > _EPS else 0.0),
            x1 - (t if x1 < extent[0] - _EPS else 0.0), y1 - (t if y1 < extent[1] - _EPS else 0.0))


def room_containing(rooms: list, x: float, y: float) -> int:
    """Index of the room whose rectangle contains (x, y) (the first one on a shared border)."""
    for k, (x0, y0, x1, y1) in enumerate(rooms):
        if x0 - _EPS <= x <= x1 + _EPS and y0 - _EPS <= y <= y1 + _EPS:
            return k
    raise ValueError(f"point ({x:.2f}, {y:.2f}) lies in no room of the plan")


def _axis_box(axis: int, coord: float, lo: float, hi: float, z0: float, z1: float) -> tuple[tuple, tuple]:
    """(center, half) of a wall slab on the line ``axis = coord`` over ``[lo, hi]``, heights z0..z1."""
    t = WALL_HALF_THICKNESS
    along, across = (hi - lo) / 2, t
    mid, zc, zh = (lo + hi) / 2, (z0 + z1) / 2, (z1 - z0) / 2
    if axis == 0:
        return (coord, mid, zc), (across, along, zh)
    return (mid, coord, zc), (along, across, zh)


def outer_wall_segments(plan: FloorPlan, room_rgb: np.ndarray, room_pattern: np.ndarray,
                        height: float = WALL_HEIGHT) -> list[Box]:
    """Outer walls as one segment per room side on the border, outside the footprint, in room colours.

    Segments at the house corners are lengthened by a wall thickness so the corners are closed.
    """
    t, extent, boxes = WALL_HALF_THICKNESS, plan.extent, []
    for k, room in enumerate(plan.rooms):
        colour = (tuple(room_rgb[k]), int(room_pattern[k]))
        for axis in (0, 1):
            other = 1 - axis
            lo = room[other] - (2 * t if room[other] < _EPS else 0.0)
            hi = room[other + 2] + (2 * t if room[other + 2] > extent[other] - _EPS else 0.0)
            if room[axis] < _EPS:
                boxes.append(Box(*_axis_box(axis, -t, lo, hi, 0.0, height), 0.0, *colour))
            if room[axis + 2] > extent[axis] - _EPS:
                boxes.append(Box(*_axis_box(axis, extent[axis] + t, lo, hi, 0.0, height), 0.0, *colour))
    return boxes


def interior_wall_boxes(plan: FloorPlan, room_rgb: np.ndarray, room_pattern: np.ndarray,
                        height: float = WALL_HEIGHT) -> tuple[list[Box], list[Box]]:
    """(wall pieces, lintels): two full-height pieces per interior wall and one lintel per doorway.

    A piece or lintel takes the colour of the room on its lower-coordinate side at its middle.
    """
    pieces, lintels = [], []

    def slab(w: Wall, lo: float, hi: float, z0: float) -> Box:
        probe = [0.0, 0.0]
        probe[w.axis], probe[1 - w.axis] = w.coord - 0.1, (lo + hi) / 2
        k = room_containing(plan.rooms, *probe)
        return Box(*_axis_box(w.axis, w.coord, lo, hi, z0, height), 0.0, tuple(room_rgb[k]), int(room_pattern[k]))

    for w in plan.walls:
        pieces += [slab(w, w.lo, w.door_lo, 0.0), slab(w, w.door_hi, w.hi, 0.0)]
        lintels.append(slab(w, w.door_lo, w.door_hi, DOOR_HEIGHT))
    return pieces, lintels
