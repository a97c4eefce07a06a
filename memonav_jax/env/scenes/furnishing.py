"""Furniture and wall decor for the rooms of a floor plan.

A furniture piece (table, desk, chair, sofa, bed, shelf, cabinet, plant) stands on the floor and
is a few boxes in its own frame: length along local x, depth along local y, back at local -y.
It is placed either with its back against a wall (yaw a multiple of 90°) or free-standing
(some with a random yaw).  Placement keeps the floor navigable: a piece's footprint box keeps
`gap` metres (more than the agent's diameter) from every other piece in its room and from the
walls it does not touch, and never enters a doorway's clear zone.

Decor hangs above the agent's height, so it never blocks the way: one ceiling lamp per room
and paintings on the walls (away from doorways and from furniture that reaches that high).
"""

from __future__ import annotations

import colorsys
import dataclasses
from typing import Callable, NamedTuple

import numpy as np

from memonav_jax.env.scenes.layout import Box, FloorPlan, Rect, room_interior
from memonav_jax.env.scenes.scene import NUM_PATTERNS, WALL_HEIGHT
from memonav_jax.env.scenes.simple import WALL_HALF_THICKNESS

_BACK_GAP = 0.01  # metres between a wall and the back of a piece standing against it


@dataclasses.dataclass(frozen=True)
class FurnishConfig:
    """Furniture and decor settings (lengths in metres).

    gap: clearance between pieces, and between a piece and a wall it does not touch.
    door_depth: depth of the clear zone on both sides of each doorway.
    door_margin: the clear zone extends this far beyond each doorway edge.
    fill: furniture footprint per room as a fraction of its floor area (a target, not a bound).
    tries_per_room: placement attempts per room.
    corner_probability: chance a wall piece is pushed into a corner.
    yaw_probability: chance a free-standing piece gets a random yaw.
    painting_tries: attempts per painting slot.
    """

    gap: float = 0.65
    door_depth: float = 0.9
    door_margin: float = 0.2
    fill: float = 0.22
    tries_per_room: int = 30
    corner_probability: float = 0.35
    yaw_probability: float = 0.4
    painting_tries: int = 25


class Piece(NamedTuple):
    """A furniture piece in its own frame: parts ((center (3,), half (3,)), ...), footprint half sizes, height."""

    parts: tuple
    half_x: float
    half_y: float
    height: float


class Placed(NamedTuple):
    """A placed piece: world footprint AABB (x0, y0, x1, y1), top height, its boxes."""

    aabb: tuple
    height: float
    boxes: list


def default_config() -> FurnishConfig:
    return FurnishConfig()


# ----------------------------------------------------------------------------- the catalogue


def _block(x, y, hx, hy, z0, z1):
    return ((x, y, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2))


def table(rng) -> Piece:
    """A top on four legs (5 boxes), 0.7–0.8 m high."""
    hx, hy, h = rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.5), rng.uniform(0.7, 0.8)
    top = _block(0, 0, hx, hy, h - 0.04, h)
    legs = [_block(sx * (hx - 0.05), sy * (hy - 0.05), 0.03, 0.03, 0.0, h - 0.04) for sx in (-1, 1) for sy in (-1, 1)]
    return Piece((top, *legs), hx, hy, h)


def chair(rng) -> Piece:
    """A seat block and a back rest (2 boxes), back up to 0.85–1.0 m."""
    hx = rng.uniform(0.2, 0.25)
    back_top = rng.uniform(0.85, 1.0)
    return Piece((_block(0, 0.03, hx, hx - 0.03, 0.0, 0.45), _block(0, -hx + 0.03, hx, 0.03, 0.0, back_top)),
                 hx, hx, back_top)


def sofa(rng) -> Piece:
    """Seat, back and two arms (4 boxes), 0.75–0.9 m high."""
    hx, hy, back_top = rng.uniform(0.8, 1.1), rng.uniform(0.4, 0.45), rng.uniform(0.75, 0.9)
    seat = _block(0, 0.08, hx - 0.12, hy - 0.08, 0.0, 0.42)
    back = _block(0, -hy + 0.08, hx, 0.08, 0.0, back_top)
    arms = [_block(sx * (hx - 0.06), 0.08, 0.06, hy - 0.08, 0.0, 0.6) for sx in (-1, 1)]
    return Piece((seat, back, *arms), hx, hy, back_top)


def bed(rng) -> Piece:
    """A mattress base and a headboard at the back (2 boxes); length along local y."""
    hx, hy = rng.uniform(0.45, 0.8), rng.uniform(0.95, 1.05)
    head_top = rng.uniform(0.9, 1.1)
    return Piece((_block(0, 0.04, hx, hy - 0.04, 0.0, 0.5), _block(0, -hy + 0.04, hx, 0.04, 0.0, head_top)),
                 hx, hy, head_top)


def shelf(rng) -> Piece:
    """A tall bookshelf (1 box), 1.6–2.0 m."""
    hx, hy, h = rng.uniform(0.3, 0.8), rng.uniform(0.15, 0.22), rng.uniform(1.6, 2.0)
    return Piece((_block(0, 0, hx, hy, 0.0, h),), hx, hy, h)


def cabinet(rng) -> Piece:
    """A low cabinet (1 box), 0.8–1.2 m."""
    hx, hy, h = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.3), rng.uniform(0.8, 1.2)
    return Piece((_block(0, 0, hx, hy, 0.0, h),), hx, hy, h)


def plant(rng) -> Piece:
    """A pot and a crown (2 boxes), 0.9–1.6 m."""
    r, h = rng.uniform(0.15, 0.25), rng.uniform(0.9, 1.6)
    return Piece((_block(0, 0, r * 0.7, r * 0.7, 0.0, 0.4), _block(0, 0, r, r, 0.4, h)), r, r, h)


# (builder, placement "wall" or "free", weight)
CATALOGUE: tuple[tuple[Callable, str, float], ...] = (
    (table, "free", 3.0), (table, "wall", 1.0), (chair, "free", 2.0), (sofa, "wall", 2.0),
    (bed, "wall", 1.0), (shelf, "wall", 2.5), (cabinet, "wall", 2.0), (plant, "free", 1.0),
    (plant, "wall", 1.0),
)


_CATALOGUE_CDF = np.cumsum([w for _, _, w in CATALOGUE])[:-1] / sum(w for _, _, w in CATALOGUE)


def furniture_colour(rng) -> tuple:
    """An rgb in [0, 1]: muted woods and fabrics."""
    return colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.2, 0.7), rng.uniform(0.3, 0.8))


# ----------------------------------------------------------------------------- placement


def _rotated_half(piece: Piece, yaw: float) -> tuple[float, float]:
    """Half sizes of the world AABB of the piece's footprint at `yaw`."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return c * piece.half_x + s * piece.half_y, s * piece.half_x + c * piece.half_y


def _aabb(x, y, half) -> tuple:
    return (x - half[0], y - half[1], x + half[0], y + half[1])


def aabb_gap(a: tuple, b: tuple) -> float:
    """Separation of two AABBs along the axis where they are farthest apart (< 0: they overlap)."""
    return max(b[0] - a[2], a[0] - b[2], b[1] - a[3], a[1] - b[3])


def door_zones(plan: FloorPlan, cfg: FurnishConfig) -> list[tuple]:
    """AABBs of the clear zones of every doorway (both sides of the wall)."""
    zones = []
    for w in plan.walls:
        depth = WALL_HALF_THICKNESS + cfg.door_depth
        along = (w.door_lo - cfg.door_margin, w.door_hi + cfg.door_margin)
        across = (w.coord - depth, w.coord + depth)
        zones.append((across[0], along[0], across[1], along[1]) if w.axis == 0 else
                     (along[0], across[0], along[1], across[1]))
    return zones


def _wall_pose(rng, piece: Piece, interior: Rect, cfg: FurnishConfig):
    """(x, y, yaw) with the piece's back against a random wall of `interior`, or None."""
    side = int(rng.integers(4))
    axis = side // 2  # 0: a wall y = const (runs along x); 1: a wall x = const
    lo, hi = (interior[0], interior[2]) if axis == 0 else (interior[1], interior[3])
    if hi - lo < 2 * piece.half_x:
        return None
    if rng.random() < cfg.corner_probability:
        along = lo + piece.half_x if rng.random() < 0.5 else hi - piece.half_x
    elif hi - lo >= 2 * (piece.half_x + cfg.gap):
        along = rng.uniform(lo + cfg.gap + piece.half_x, hi - cfg.gap - piece.half_x)
    else:
        return None
    depth = _BACK_GAP + piece.half_y
    if axis == 0:
        on_low = side == 0
        y = interior[1] + depth if on_low else interior[3] - depth
        return along, y, 0.0 if on_low else np.pi
    on_low = side == 2
    x = interior[0] + depth if on_low else interior[2] - depth
    return x, along, -np.pi / 2 if on_low else np.pi / 2


def _free_pose(rng, piece: Piece, interior: Rect, cfg: FurnishConfig):
    """(x, y, yaw) free-standing, `gap` away from every wall, or None if the room is too small."""
    yaw = rng.uniform(-np.pi, np.pi) if rng.random() < cfg.yaw_probability else rng.integers(2) * np.pi / 2
    hx, hy = _rotated_half(piece, yaw)
    x0, y0 = interior[0] + cfg.gap + hx, interior[1] + cfg.gap + hy
    x1, y1 = interior[2] - cfg.gap - hx, interior[3] - cfg.gap - hy
    if x0 > x1 or y0 > y1:
        return None
    return rng.uniform(x0, x1), rng.uniform(y0, y1), yaw


def piece_boxes(piece: Piece, x: float, y: float, yaw: float, rgb: tuple, pattern: int) -> list[Box]:
    """The piece's parts as world boxes at pose (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    boxes = []
    for (px, py, pz), half in piece.parts:
        center = (x + c * px - s * py, y + s * px + c * py, pz)
        boxes.append(Box(center, half, float(yaw), rgb, pattern))
    return boxes


def _try_place(rng, piece: Piece, mode: str, interior: Rect, placed: list, zones: list, cfg: FurnishConfig):
    """A `Placed` for one random pose of `piece`, or None if that pose breaks a clearance rule."""
    pose = (_wall_pose if mode == "wall" else _free_pose)(rng, piece, interior, cfg)
    if pose is None:
        return None
    x, y, yaw = pose
    aabb = _aabb(x, y, _rotated_half(piece, yaw))
    if any(aabb_gap(aabb, z) < 0.0 for z in zones) or any(aabb_gap(aabb, p.aabb) < cfg.gap for p in placed):
        return None
    boxes = piece_boxes(piece, x, y, yaw, furniture_colour(rng), int(rng.integers(NUM_PATTERNS)))
    return Placed(aabb, piece.height, boxes)


def furnish_room(rng, interior: Rect, zones: list, cfg: FurnishConfig = FurnishConfig()) -> list[Placed]:
    """Pieces placed in one room (floor `interior`), until the fill target or the tries run out."""
    area = (interior[2] - interior[0]) * (interior[3] - interior[1])
    placed, used = [], 0.0
    for _ in range(cfg.tries_per_room):
        if used >= cfg.fill * area:
            break
        builder, mode, _ = CATALOGUE[int(np.searchsorted(_CATALOGUE_CDF, rng.random(), side="right"))]
        got = _try_place(rng, builder(rng), mode, interior, placed, zones, cfg)
        if got is not None:
            placed.append(got)
            used += (got.aabb[2] - got.aabb[0]) * (got.aabb[3] - got.aabb[1])
    return placed


def furnish(rng, plan: FloorPlan, cfg: FurnishConfig = FurnishConfig()) -> list[list[Placed]]:
    """Furniture of every room of `plan`: one list of `Placed` per room."""
    zones = door_zones(plan, cfg)
    return [furnish_room(rng, room_interior(room, plan.extent), zones, cfg) for room in plan.rooms]


# ----------------------------------------------------------------------------- decor


def ceiling_lamp(rng, interior: Rect, height: float = WALL_HEIGHT) -> Box:
    """A flat lamp hanging from the ceiling at the room's centre (bottom ≥ 2.4 m)."""
    half = (rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3), rng.uniform(0.03, 0.08))
    center = ((interior[0] + interior[2]) / 2, (interior[1] + interior[3]) / 2, height - half[2])
    return Box(center, half, 0.0, (0.95, 0.92, 0.75), 0)


def _painting_spot(rng, interior: Rect):
    """(axis, face coordinate, inward sign, lo, hi) of a random wall face of a room."""
    side = int(rng.integers(4))
    axis = 1 - side // 2  # wall line axis: 1 for walls y = const, 0 for x = const
    inward = 1.0 if side % 2 == 0 else -1.0
    face = interior[axis + (0 if inward > 0 else 2)]
    other = 1 - axis
    return axis, face, inward, interior[other], interior[other + 2]


def _painting(rng, interior: Rect):
    """(Box, AABB) of a random painting on a wall face of the room (not yet checked), or None."""
    axis, face, inward, lo, hi = _painting_spot(rng, interior)
    width, tall, bottom = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.7), rng.uniform(1.1, 1.5)
    if hi - lo < width + 0.4:
        return None
    along = rng.uniform(lo + 0.2 + width / 2, hi - 0.2 - width / 2)
    across = face + inward * 0.01
    if axis == 0:
        center, half = (across, along, bottom + tall / 2), (0.01, width / 2, tall / 2)
    else:
        center, half = (along, across, bottom + tall / 2), (width / 2, 0.01, tall / 2)
    rgb = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0))
    box = Box(center, half, 0.0, rgb, int(rng.integers(NUM_PATTERNS)))
    return box, _aabb(center[0], center[1], half[:2])


def _painting_fits(aabb, bottom: float, zones: list, furniture: list[Placed], hung: list) -> bool:
    """No doorway zone, no furniture reaching the painting's height, no other painting nearby."""
    return (all(aabb_gap(aabb, z) >= 0.0 for z in zones)
            and all(aabb_gap(aabb, p.aabb) >= 0.05 or p.height < bottom - 0.05 for p in furniture)
            and all(aabb_gap(aabb, h) >= 0.2 for h in hung))


def decorate(rng, plan: FloorPlan, furniture: list[list[Placed]], max_boxes: int,
             cfg: FurnishConfig = FurnishConfig()) -> list[Box]:
    """Up to `max_boxes` decor boxes: a lamp per room, then paintings round-robin over rooms."""
    interiors = [room_interior(room, plan.extent) for room in plan.rooms]
    boxes = [ceiling_lamp(rng, interior) for interior in interiors][:max_boxes]
    zones, hung = door_zones(plan, cfg), [[] for _ in interiors]
    exhausted = [False] * len(interiors)
    while len(boxes) < max_boxes and not all(exhausted):
        for k, interior in enumerate(interiors):
            if len(boxes) >= max_boxes:
                break
            got = _hang_one(rng, interior, zones, furniture[k], hung[k], cfg)
            exhausted[k] = exhausted[k] or got is None
            if got is not None:
                boxes.append(got)
    return boxes


def _hang_one(rng, interior: Rect, zones: list, furniture: list[Placed], hung: list, cfg: FurnishConfig):
    """One painting that fits in the room (appending its AABB to `hung`), or None after the tries."""
    for _ in range(cfg.painting_tries):
        got = _painting(rng, interior)
        if got is None:
            continue
        box, aabb = got
        if _painting_fits(aabb, box.center[2] - box.half[2], zones, furniture, hung):
            hung.append(aabb)
            return box
    return None
