"""Procedural houses seeded by scene id, train / val / test splits by id, and cached scene banks.

`generate_scene(scene_id)` draws a floor plan (`layout.py`: 3–8 rooms on a 6–14 m footprint,
interior walls with doorways), walls, lintels, furniture (`furnishing`) and decor into the box
budget, then checks the result: the navigable region (`Scene.free`, one connected component)
must cover `min_free_fraction` of the floor and `min_room_free_fraction` of every room.  A
house that fails is drawn again from a seed derived from (id, attempt).  The same (id,
num_boxes, config) always gives the same house.

Box budget (`num_boxes` slots), filled in this order; what does not fit is dropped from the end:
  1. floor and ceiling (slots 0, 1);
  2. the walls, required: four outer walls and two pieces per interior wall.  The room count
     is capped so these fit; fewer than `MIN_NUM_BOXES` slots is a ValueError;
  3. outer walls cut into one segment per room side, in the rooms' colours (else the four
     outer walls stay whole);
  4. a lintel above each doorway;
  5. furniture, whole pieces, interleaved over rooms;
  6. decor (a lamp per room, paintings) fills what is left.

Splits are disjoint by id: ``id % 100 < 80`` is train, ``< 90`` val, the rest test.

`load_bank(split, count, num_boxes)` stacks the first `count` scenes of a split and caches the
bank as one ``.npz`` under ``$MEMONAV_CACHE/scenes`` (default ``~/.cache/memonav_jax/scenes``);
the file name holds (split, count, num_boxes, GENERATOR_VERSION).  A cache file that does not
load or has the wrong contents is regenerated with a warning.
"""

from __future__ import annotations

import colorsys
import dataclasses
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from memonav_jax.env.scenes import furnishing
from memonav_jax.env.scenes import layout as house_layout
from memonav_jax.env.scenes.layout import Box, FloorPlan, LayoutConfig
from memonav_jax.env.scenes.scene import (
    DEFAULT_NUM_BOXES,
    FIRST_OBJECT_SLOT,
    GRID_CELL,
    GRID_SIZE,
    NUM_PATTERNS,
    Scene,
    cell_centers,
    empty_box_arrays,
    stack_scenes,
)
from memonav_jax.env.scenes.simple import finish_scene, outer_wall_boxes, set_box, set_floor_and_ceiling

GENERATOR_VERSION = 2  # bump whenever generated houses change, so stale caches are not used
SPLITS = ("train", "val", "test")
SPLIT_PERIOD = 100
SPLIT_RANGES = {"train": (0, 80), "val": (80, 90), "test": (90, 100)}  # id % SPLIT_PERIOD in [lo, hi)
MIN_NUM_BOXES = FIRST_OBJECT_SLOT + 4 + 2 * 2  # floor, ceiling, outer walls, a 3-room house's walls
_SEED_SALT = 0x4D454D4F  # separates house seeds from other seeded streams of the project


@dataclasses.dataclass(frozen=True)
class HouseConfig:
    """Settings of the house generator.

    layout / furnish: floor-plan and furniture settings (`layout.py`, `furnishing.py`).
    min_free_fraction: the navigable region must cover this fraction of the footprint.
    min_room_free_fraction: ... and this fraction of every room (so every room is reachable).
    max_attempts: derived seeds tried before giving up.
    """

    layout: LayoutConfig = LayoutConfig()
    furnish: furnishing.FurnishConfig = furnishing.FurnishConfig()
    min_free_fraction: float = 0.4
    min_room_free_fraction: float = 0.25
    max_attempts: int = 30

    def __post_init__(self):
        for name in ("min_free_fraction", "min_room_free_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")


def default_config() -> HouseConfig:
    return HouseConfig()


# ----------------------------------------------------------------------------- one house


def house_rng(scene_id: int, attempt: int = 0) -> np.random.Generator:
    """The generator of attempt `attempt` at house `scene_id`."""
    return np.random.default_rng(np.random.SeedSequence([_SEED_SALT, scene_id, attempt]))


def max_rooms_for(num_boxes: int) -> int:
    """Most rooms whose required walls (4 outer + 2 per interior wall) fit `num_boxes` slots."""
    return (num_boxes - FIRST_OBJECT_SLOT - 4) // 2 + 1


def _check_scene_id(scene_id) -> int:
    if isinstance(scene_id, bool) or int(scene_id) != scene_id or not 0 <= scene_id < 2**31:
        raise ValueError(f"scene_id must be an integer in [0, 2**31), got {scene_id!r}")
    return int(scene_id)


def _check_num_boxes(num_boxes) -> int:
    if isinstance(num_boxes, bool) or int(num_boxes) != num_boxes or num_boxes < MIN_NUM_BOXES:
        raise ValueError(f"num_boxes must be an integer >= {MIN_NUM_BOXES} (floor, ceiling and the walls of a "
                         f"3-room house), got {num_boxes!r}; use 64 for fully furnished houses")
    return int(num_boxes)


def _room_range(layout: LayoutConfig, num_boxes: int) -> LayoutConfig:
    """`layout` with its room count capped so the required walls fit `num_boxes` slots."""
    lo, hi = layout.rooms
    return dataclasses.replace(layout, rooms=(lo, max(lo, min(hi, max_rooms_for(num_boxes)))))


def generate_house(scene_id: int, num_boxes: int = DEFAULT_NUM_BOXES,
                   cfg: HouseConfig = HouseConfig()) -> tuple[Scene, FloorPlan]:
    """The house `scene_id` as a `Scene` (numpy arrays, B = num_boxes slots) and its floor plan."""
    scene_id, num_boxes = _check_scene_id(scene_id), _check_num_boxes(num_boxes)
    layout = _room_range(cfg.layout, num_boxes)
    for attempt in range(cfg.max_attempts):
        rng = house_rng(scene_id, attempt)
        plan = house_layout.plan_house(rng, layout)
        if len(plan.rooms) < layout.rooms[0]:
            continue
        scene = build_house(rng, plan, scene_id, num_boxes, cfg)
        if house_is_valid(scene, plan, cfg):
            return scene, plan
    raise RuntimeError(f"no valid house for scene {scene_id} in {cfg.max_attempts} attempts; "
                       "relax HouseConfig.min_free_fraction or the furniture fill")


def generate_scene(scene_id: int, num_boxes: int = DEFAULT_NUM_BOXES, cfg: HouseConfig = HouseConfig()) -> Scene:
    """The procedural house `scene_id` (deterministic for the id) as a `Scene` with `num_boxes` slots."""
    return generate_house(scene_id, num_boxes, cfg)[0]


def room_colours(rng, count: int) -> tuple[np.ndarray, np.ndarray]:
    """((count, 3) float32 rgb, (count,) int32 pattern ids): distinct wall colours per room."""
    hues = (rng.uniform() + (np.arange(count) + rng.uniform(-0.2, 0.2, count)) / count) % 1.0
    hues = rng.permutation(hues)
    rgb = [colorsys.hsv_to_rgb(h, rng.uniform(0.3, 0.6), rng.uniform(0.65, 0.9)) for h in hues]
    return np.asarray(rgb, np.float32), rng.integers(NUM_PATTERNS, size=count).astype(np.int32)


_FLOOR_PALETTE = ((0.55, 0.42, 0.30), (0.70, 0.70, 0.66), (0.45, 0.40, 0.50), (0.62, 0.52, 0.40))


def _floor_and_ceiling(rng, arrays: dict, extent) -> None:
    """Fills slots 0 and 1 with a floor from `_FLOOR_PALETTE` and an off-white ceiling, random patterns."""
    base = np.asarray(_FLOOR_PALETTE[rng.integers(len(_FLOOR_PALETTE))])
    floor = np.clip(base + rng.uniform(-0.05, 0.05, 3), 0, 1)
    ceiling = np.clip(0.9 + rng.uniform(-0.05, 0.05, 3), 0, 1)
    patterns = rng.integers(NUM_PATTERNS, size=2)
    set_floor_and_ceiling(arrays, extent, floor_rgb=floor, ceiling_rgb=ceiling,
                          floor_pattern=int(patterns[0]), ceiling_pattern=int(patterns[1]))


def _merged_outer_walls(plan: FloorPlan, room_rgb, room_pattern) -> list[Box]:
    """The four whole outer walls, each in the colour of the room at its middle."""
    boxes = []
    for center, half in outer_wall_boxes(plan.extent):
        x = min(max(center[0], 0.0), float(plan.extent[0]))
        y = min(max(center[1], 0.0), float(plan.extent[1]))
        k = house_layout.room_containing(plan.rooms, x, y)
        boxes.append(Box(center, half, 0.0, tuple(room_rgb[k]), int(room_pattern[k])))
    return boxes


def _structure(rng, plan: FloorPlan, slots: int) -> list[Box]:
    """Walls (outer segments per room if they fit, else whole) and then lintels, within `slots`."""
    room_rgb, room_pattern = room_colours(rng, len(plan.rooms))
    pieces, lintels = house_layout.interior_wall_boxes(plan, room_rgb, room_pattern)
    segments = house_layout.outer_wall_segments(plan, room_rgb, room_pattern)
    if len(pieces) + len(segments) > slots:
        segments = _merged_outer_walls(plan, room_rgb, room_pattern)
    walls = segments + pieces
    if len(walls) > slots:
        raise ValueError(f"the walls of a {len(plan.rooms)}-room house need {len(walls)} box slots but only "
                         f"{slots} are left; raise num_boxes")
    return walls + lintels[: slots - len(walls)]


def _fit_furniture(furniture: list[list[furnishing.Placed]], slots: int) -> list[list[furnishing.Placed]]:
    """Whole pieces kept within `slots` boxes, taken round-robin over rooms (per room: placement order)."""
    kept: list[list[furnishing.Placed]] = [[] for _ in furniture]
    order = sorted((i, k) for k, room in enumerate(furniture) for i in range(len(room)))
    for i, k in order:
        piece = furniture[k][i]
        if len(piece.boxes) <= slots:
            kept[k].append(piece)
            slots -= len(piece.boxes)
    return kept


def build_house(rng, plan: FloorPlan, scene_id: int, num_boxes: int, cfg: HouseConfig = HouseConfig()) -> Scene:
    """The `Scene` of a floor plan: structure, furniture and decor in the budget (not yet validated)."""
    arrays = empty_box_arrays(num_boxes)
    _floor_and_ceiling(rng, arrays, plan.extent)
    slots = num_boxes - FIRST_OBJECT_SLOT
    structure = _structure(rng, plan, slots)
    furniture = _fit_furniture(furnishing.furnish(rng, plan, cfg.furnish), slots - len(structure))
    furniture_boxes = [b for room in furniture for piece in room for b in piece.boxes]
    room_left = slots - len(structure) - len(furniture_boxes)
    decor = furnishing.decorate(rng, plan, furniture, room_left, cfg.furnish)
    for slot, box in enumerate(structure + furniture_boxes + decor, start=FIRST_OBJECT_SLOT):
        set_box(arrays, slot, box.center, box.half, box.yaw, box.rgb, box.pattern)
    return finish_scene(arrays, plan.extent, scene_id)


def room_free_fraction(free: np.ndarray, room) -> float:
    """Fraction of the cells of `room` (x0, y0, x1, y1) metres whose centres are in `free` (G, G)."""
    xs = cell_centers(free.shape[0])
    in_x = (xs > room[0]) & (xs < room[2])
    in_y = (xs > room[1]) & (xs < room[3])
    return float(free[np.ix_(in_x, in_y)].mean())


def free_fraction(scene: Scene) -> float:
    """Navigable area over footprint area."""
    return float(np.sum(scene.free)) * GRID_CELL**2 / float(scene.extent[0] * scene.extent[1])


def house_is_valid(scene: Scene, plan: FloorPlan, cfg: HouseConfig = HouseConfig()) -> bool:
    """Whether the navigable region covers enough of the floor and of every room."""
    if free_fraction(scene) < cfg.min_free_fraction:
        return False
    return all(room_free_fraction(scene.free, room) >= cfg.min_room_free_fraction for room in plan.rooms)


# ----------------------------------------------------------------------------- splits


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")


def split_of(scene_id: int) -> str:
    """"train" | "val" | "test": the split of a scene id (by ``scene_id % 100``, see module doc)."""
    rest = _check_scene_id(scene_id) % SPLIT_PERIOD
    return next(name for name, (lo, hi) in SPLIT_RANGES.items() if lo <= rest < hi)


def scene_ids(split: str, count: int) -> np.ndarray:
    """(count,) int64: the first `count` scene ids of `split`, increasing."""
    _check_split(split)
    if int(count) != count or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    lo, hi = SPLIT_RANGES[split]
    k = np.arange(int(count), dtype=np.int64)
    return (k // (hi - lo)) * SPLIT_PERIOD + lo + k % (hi - lo)


# ----------------------------------------------------------------------------- banks and cache


def generate_bank(ids, num_boxes: int = DEFAULT_NUM_BOXES) -> Scene:
    """Bank (leading axis S = len(ids), numpy arrays) of the houses `ids`."""
    return stack_scenes([generate_scene(int(i), num_boxes) for i in ids])


def default_cache_dir() -> Path:
    """``$MEMONAV_CACHE/scenes``, or ``~/.cache/memonav_jax/scenes`` when the variable is unset."""
    root = os.environ.get("MEMONAV_CACHE") or os.path.join("~", ".cache", "memonav_jax")
    return Path(root).expanduser() / "scenes"


def bank_cache_path(split: str, count: int, num_boxes: int, cache_dir=None) -> Path:
    """The cache file of one bank."""
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return folder / f"{split}_n{int(count)}_b{int(num_boxes)}_v{GENERATOR_VERSION}.npz"


def _expected_shapes(count: int, num_boxes: int) -> dict[str, tuple[tuple, np.dtype]]:
    s, b, g = count, num_boxes, GRID_SIZE
    return dict(
        box_center=((s, b, 3), np.float32), box_half=((s, b, 3), np.float32), box_yaw=((s, b), np.float32),
        box_rgb=((s, b, 3), np.float32), box_pattern=((s, b), np.int32), box_valid=((s, b), np.bool_),
        free=((s, g, g), np.bool_), extent=((s, 2), np.float32), height=((s,), np.float32),
        scene_id=((s,), np.int32),
    )


def _read_bank(path: Path, ids: np.ndarray, num_boxes: int) -> Scene:
    """The bank stored at `path`; ValueError if its fields, shapes, dtypes or ids are not as expected."""
    with np.load(path, allow_pickle=False) as data:
        fields = {k: data[k] for k in data.files}
    expected = _expected_shapes(len(ids), num_boxes)
    if set(fields) != set(expected):
        raise ValueError(f"fields {sorted(fields)} differ from {sorted(expected)}")
    for name, (shape, dtype) in expected.items():
        if fields[name].shape != shape or fields[name].dtype != dtype:
            raise ValueError(f"{name} is {fields[name].dtype}{fields[name].shape}, expected {np.dtype(dtype)}{shape}")
    if not np.array_equal(fields["scene_id"], ids):
        raise ValueError("scene ids differ from the split's ids")
    return Scene(**fields)


def _write_bank(path: Path, bank: Scene) -> None:
    """Writes atomically (a temporary file renamed into place), so readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **{k: np.asarray(getattr(bank, k)) for k in Scene.__dataclass_fields__})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_bank(split: str, count: int, num_boxes: int = DEFAULT_NUM_BOXES, cache_dir=None) -> Scene:
    """Bank of the first `count` houses of `split` (leading axis S = count, numpy arrays), cached on disk.

    cache_dir: folder of the cache files (default `default_cache_dir()`).  A cache file that
    fails to load or holds the wrong contents is regenerated with a warning; a cache that
    cannot be written only warns.
    """
    ids, num_boxes = scene_ids(split, count), _check_num_boxes(num_boxes)
    path = bank_cache_path(split, count, num_boxes, cache_dir)
    if path.exists():
        try:
            return _read_bank(path, ids, num_boxes)
        except Exception as err:  # any unreadable or wrong file is rebuilt, never fatal
            warnings.warn(f"scene cache {path} is unusable ({type(err).__name__}: {err}); regenerating it")
    bank = generate_bank(ids, num_boxes)
    try:
        _write_bank(path, bank)
    except OSError as err:
        warnings.warn(f"could not write the scene cache {path} ({err}); continuing without it")
    return bank
