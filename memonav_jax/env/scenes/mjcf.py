"""A user's own MJCF scene turned into the box `Scene` used everywhere (renderer, physics, episodes).

`load_mjcf_scene(path, num_boxes)` reads the file with MuJoCo, places every geom in the world
(nested bodies and frames included) and converts it:

* ``box``: a box; a yaw-only rotation is kept, a tilted box is replaced by its axis-aligned
  bounding box (warning `MJCFApproximationWarning`, the geom named).
* ``plane``: the floor.  A plane must be horizontal; the highest horizontal plane under the
  scene is the floor height (without a plane the lowest geom bottom is).
* ``sphere``, ``capsule``, ``cylinder``, ``ellipsoid``, ``mesh``: the bounding box of the geom
  (yaw kept when the geom is rotated about z only), with a `MJCFApproximationWarning` naming it.
  Height fields and other types are refused.
* Geoms that collide with nothing (``contype = conaffinity = 0``, pure decoration) are left out.

The ceiling is at the top of the highest geom, at least `scene.WALL_HEIGHT` above the floor.

Placement: the scene is moved so its floor is z = 0 and its footprint (the xy bounding box of
its geoms, planes excluded) starts `MARGIN` metres from the origin; the `Scene`'s extent is the
footprint plus `MARGIN` on every side, so the outside of the user's walls is a ring of free
space that touches the extent's edge.  A footprint wider than ``GRID_SIZE * GRID_CELL - 2 *
MARGIN`` (14.4 m) is refused with its bounds named.  `MJCFScene.offset` is the shift applied.

Navigable region (one notion of passable: `occupancy.blocked_cells` with the physics'
clearance): the free component holding ``start`` (a point in the file's own coordinates) when
given, else the largest free component that does not touch the extent's edge (the inside of the
user's walls).  No such component is an `MJCFSceneError` naming the scene: either no free cell
at all, or only the outside (then give a start point).
"""

from __future__ import annotations

import dataclasses
import hashlib
import warnings
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
from scipy import ndimage

from memonav_jax.env.scenes.occupancy import NAVIGATION_RADIUS, blocked_cells, cell_of
from memonav_jax.env.scenes.scene import (
    DEFAULT_NUM_BOXES,
    FIRST_OBJECT_SLOT,
    GRID_CELL,
    GRID_SIZE,
    WALL_HEIGHT,
    Scene,
    empty_box_arrays,
)
from memonav_jax.env.scenes.simple import set_box, set_floor_and_ceiling

MARGIN = 0.8  # metres of free space around a user's footprint: wider than 2 * NAVIGATION_RADIUS + a cell
TILT_TOLERANCE = 1e-4  # |1 - R_zz| below which a rotation counts as yaw-only
APPROXIMATED = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{name.upper()}")): name
                for name in ("sphere", "capsule", "cylinder", "ellipsoid", "mesh")}


class MJCFSceneError(ValueError):
    """A user's MJCF scene that cannot be turned into a navigable `Scene`; the message says why."""


class MJCFApproximationWarning(UserWarning):
    """A geom of a user's MJCF scene was replaced by its bounding box."""


@dataclasses.dataclass(frozen=True)
class MJCFBox:
    """One box of a converted scene, in the file's own coordinates (metres, radians)."""

    center: np.ndarray  # (3,)
    half: np.ndarray  # (3,)
    yaw: float
    rgb: np.ndarray  # (3,)


@dataclasses.dataclass(frozen=True)
class MJCFScene:
    """A converted scene: the `Scene`, the shift applied to the file's coordinates, the file's hash."""

    scene: Scene
    offset: np.ndarray  # (3,) metres added to the file's coordinates
    sha256: str


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes (what an episode file records to recognise a scene file)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def scene_files(paths: Sequence[str]) -> list[Path]:
    """The .xml files named by `paths` (files, or directories whose *.xml files are taken sorted)."""
    files: list[Path] = []
    for item in paths:
        p = Path(item).expanduser()
        if p.is_dir():
            found = sorted(p.glob("*.xml"))
            if not found:
                raise MJCFSceneError(f"the scene directory {p} holds no .xml file")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise MJCFSceneError(f"MJCF scene path not found: {p} (give .xml files or directories of them)")
    if not files:
        raise MJCFSceneError("no MJCF scene given: set scenes.paths to .xml files or directories")
    return files


def _compile(path: Path) -> mujoco.MjModel:
    if not path.is_file():
        raise FileNotFoundError(f"MJCF scene file not found: {path}")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except (ValueError, mujoco.FatalError) as err:
        raise MJCFSceneError(f"could not parse the MJCF scene {path}: {err}") from err
    return model


def _geom_name(model: mujoco.MjModel, g: int) -> str:
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    return repr(name) if name else f"#{g}"


def _rgb(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return np.clip(np.asarray(rgba[:3], np.float32), 0.0, 1.0)


def _as_box(model: mujoco.MjModel, data: mujoco.MjData, g: int, path: Path) -> MJCFBox:
    """The box standing for geom `g` (warning when it is an approximation)."""
    rot = data.geom_xmat[g].reshape(3, 3)
    kind = int(model.geom_type[g])
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        local_center, half = np.zeros(3), np.asarray(model.geom_size[g], np.float64)
    elif kind in APPROXIMATED:
        local_center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        warnings.warn(f"{path}: {APPROXIMATED[kind]} geom {_geom_name(model, g)} is approximated by its bounding box",
                      MJCFApproximationWarning, stacklevel=3)
    else:
        raise MJCFSceneError(f"{path}: geom {_geom_name(model, g)} has type {mujoco.mjtGeom(kind).name}, which "
                             "cannot be turned into boxes; use boxes (or planes for the floor)")
    center = data.geom_xpos[g] + rot @ local_center
    if abs(1.0 - rot[2, 2]) < TILT_TOLERANCE:
        return MJCFBox(center, half.copy(), float(np.arctan2(rot[1, 0], rot[0, 0])), _rgb(model, g))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        warnings.warn(f"{path}: box geom {_geom_name(model, g)} is tilted; it is replaced by its axis-aligned "
                      "bounding box", MJCFApproximationWarning, stacklevel=3)
    world_half = np.abs(rot) @ half
    return MJCFBox(center, world_half, 0.0, _rgb(model, g))


def _floor_height(model: mujoco.MjModel, data: mujoco.MjData, planes: list[int], path: Path) -> float | None:
    heights = []
    for g in planes:
        normal = data.geom_xmat[g].reshape(3, 3)[:, 2]
        if normal[2] < 1.0 - TILT_TOLERANCE:
            raise MJCFSceneError(f"{path}: plane geom {_geom_name(model, g)} is not horizontal (normal "
                                 f"{np.round(normal, 3).tolist()}); only a horizontal floor plane is supported")
        heights.append(float(data.geom_xpos[g, 2]))
    return max(heights) if heights else None


def read_boxes(path) -> tuple[list[MJCFBox], float]:
    """The obstacle boxes of an MJCF file (file coordinates) and its floor height (metres).

    Raises FileNotFoundError for a missing file, `MJCFSceneError` for one MuJoCo cannot load,
    a tilted plane, an unsupported geom type, or a scene without any geom besides planes.
    """
    path = Path(path).expanduser()
    model = _compile(path)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    planes = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
    boxes = [_as_box(model, data, g, path) for g in range(model.ngeom)
             if collides[g] and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]
    if not boxes:
        raise MJCFSceneError(f"{path}: the scene has no geom besides planes; add walls and obstacles as boxes")
    floor = _floor_height(model, data, planes, path)
    if floor is None:
        floor = min(float(b.center[2] - b.half[2]) for b in boxes)
    return boxes, floor


def _footprint(boxes: list[MJCFBox]) -> tuple[np.ndarray, np.ndarray]:
    """(2,) min and (2,) max corner of the xy bounding box of the boxes' yawed footprints."""
    corners = []
    for b in boxes:
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        reach = np.array([abs(c) * b.half[0] + abs(s) * b.half[1], abs(s) * b.half[0] + abs(c) * b.half[1]])
        corners += [b.center[:2] - reach, b.center[:2] + reach]
    corners = np.array(corners)
    return corners.min(axis=0), corners.max(axis=0)


def _placement(boxes: list[MJCFBox], floor: float, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(3,) offset into the working area and (2,) extent; MJCFSceneError if the scene is too wide."""
    lo, hi = _footprint(boxes)
    size = hi - lo
    room = GRID_SIZE * GRID_CELL - 2 * MARGIN
    if np.any(size > room):
        raise MJCFSceneError(f"{path}: the scene spans x {lo[0]:.2f}..{hi[0]:.2f} m, y {lo[1]:.2f}..{hi[1]:.2f} m "
                             f"({size[0]:.2f} × {size[1]:.2f} m); the working area holds at most {room:.1f} × "
                             f"{room:.1f} m (16 m less a {MARGIN} m margin each side): crop or scale the scene")
    offset = np.array([MARGIN - lo[0], MARGIN - lo[1], -floor])
    return offset, (size + 2 * MARGIN).astype(np.float32)


def _region(blocked: np.ndarray, extent: np.ndarray, start_cell, path: Path) -> np.ndarray:
    """(G, G) bool navigable region: the component of `start_cell`, or the largest enclosed one."""
    labels, count = ndimage.label(~blocked)
    if count == 0:
        raise MJCFSceneError(f"{path}: no free cell: obstacles cover the whole floor for an agent of clearance "
                             f"{NAVIGATION_RADIUS:.3f} m")
    if start_cell is not None:
        i, j = start_cell
        inside = 0 <= i < blocked.shape[0] and 0 <= j < blocked.shape[1]
        if not inside or labels[i, j] == 0:
            raise MJCFSceneError(f"{path}: scenes.start lies in a blocked cell (within {NAVIGATION_RADIUS:.3f} m of "
                                 "an obstacle, or off the scene); pick a point in open floor")
        return labels == labels[i, j]
    edge = _edge_cells(blocked.shape[0], extent)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0
    sizes[np.unique(labels[edge])] = 0
    if sizes.max() == 0:
        raise MJCFSceneError(f"{path}: no enclosed free region (the only free space is outside the scene's walls); "
                             "close the walls or give scenes.start, a point in the file's coordinates")
    return labels == int(np.argmax(sizes))


def _edge_cells(grid_size: int, extent: np.ndarray) -> np.ndarray:
    """(G, G) bool: cells within MARGIN of the extent's edge (the outside ring)."""
    xs = (np.arange(grid_size) + 0.5) * GRID_CELL
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    inner = (gx > MARGIN) & (gy > MARGIN) & (gx < extent[0] - MARGIN) & (gy < extent[1] - MARGIN)
    return ~inner


def load_mjcf_scene(path, num_boxes: int = DEFAULT_NUM_BOXES, scene_id: int = 0,
                    start: Sequence[float] | None = None) -> MJCFScene:
    """A user's MJCF scene as a `Scene` of `num_boxes` slots (see the module doc).

    start: optional (2,) point (file coordinates, metres) inside the region to navigate.
    Returns `MJCFScene` (scene with free (G, G) bool, extent (2,), ...; offset (3,); sha256).
    Raises FileNotFoundError, or `MJCFSceneError` naming the file: unreadable, unsupported geom,
    too wide, more boxes than `num_boxes - 2`, or no navigable region.
    """
    path = Path(path).expanduser()
    boxes, floor = read_boxes(path)
    if len(boxes) > num_boxes - FIRST_OBJECT_SLOT:
        raise MJCFSceneError(f"{path}: the scene has {len(boxes)} obstacle geoms but scenes.num_boxes = {num_boxes} "
                             f"holds {num_boxes - FIRST_OBJECT_SLOT}; set scenes.num_boxes >= "
                             f"{len(boxes) + FIRST_OBJECT_SLOT}")
    offset, extent = _placement(boxes, floor, path)
    arrays = empty_box_arrays(num_boxes)
    tops = [float(b.center[2] + b.half[2] + offset[2]) for b in boxes]
    height = max(WALL_HEIGHT, max(tops))
    set_floor_and_ceiling(arrays, extent, height)
    for slot, b in enumerate(boxes, start=FIRST_OBJECT_SLOT):
        set_box(arrays, slot, b.center + offset, b.half, b.yaw, b.rgb)
    blocked = blocked_cells(arrays["box_center"], arrays["box_half"], arrays["box_yaw"], arrays["box_valid"], extent)
    start_cell = None if start is None else cell_of(np.asarray(start, np.float64)[:2] + offset[:2])
    free = _region(blocked, extent, start_cell, path)
    scene = Scene(**arrays, free=free, extent=extent, height=np.float32(height), scene_id=np.int32(scene_id))
    return MJCFScene(scene, offset.astype(np.float32), file_sha256(path))
