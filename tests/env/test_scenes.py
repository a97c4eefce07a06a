"""Procedural houses, splits, the scene-bank cache, user MJCF scenes and the show_scene tool."""

from __future__ import annotations

import itertools
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from memonav_jax.env import episodes, scenes
from memonav_jax.env.episodes import dataset
from memonav_jax.env.scenes import layout, mjcf, occupancy, procedural, simple, source
from memonav_jax.env.scenes.scene import (
    CEILING_SLOT,
    FIRST_OBJECT_SLOT,
    FLOOR_SLOT,
    GRID_CELL,
    GRID_SIZE,
    NUM_PATTERNS,
    PARKED_HALF,
    PARKED_Z,
    WALL_HEIGHT,
    cell_centers,
)
from tests.helpers import assert_trees_equal

ROOT = Path(__file__).resolve().parents[2]
HOUSE_IDS = tuple(range(30))


@pytest.fixture(scope="module")
def houses():
    return [scenes.generate_house(i) for i in HOUSE_IDS]


# ----------------------------------------------------------------------------- generation


def _fields_equal(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)


def test_same_id_same_house_and_ids_differ(houses):
    again = scenes.generate_scene(HOUSE_IDS[4])
    assert _fields_equal(again, houses[4][0])
    assert not np.array_equal(houses[4][0].box_center, houses[5][0].box_center)
    assert int(again.scene_id) == HOUSE_IDS[4]


def test_room_count_and_footprint_in_range(houses):
    counts = [len(plan.rooms) for _, plan in houses]
    assert min(counts) >= 3 and max(counts) <= 8
    assert len(set(counts)) >= 4  # the range is really used
    sides = np.array([scene.extent for scene, _ in houses])
    assert sides.min() >= 6.0 - 1e-5 and sides.max() <= 14.0 + 1e-5
    assert sides.max() >= 10.0


def test_houses_fit_the_grid_with_margin(houses):
    for scene, _ in houses:
        valid = np.flatnonzero(scene.box_valid)[FIRST_OBJECT_SLOT:]
        corners = np.concatenate([_corners(scene, k) for k in valid])
        assert corners.min() >= -0.11 and corners.max() <= GRID_SIZE * GRID_CELL - 0.3


def _corners(scene, k) -> np.ndarray:
    c, s = np.cos(scene.box_yaw[k]), np.sin(scene.box_yaw[k])
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * scene.box_half[k, :2]
    return scene.box_center[k, :2] + local @ np.array([[c, s], [-s, c]])


def test_rooms_tile_the_footprint(houses):
    for scene, plan in houses:
        areas = sum((r[2] - r[0]) * (r[3] - r[1]) for r in plan.rooms)
        assert areas == pytest.approx(float(scene.extent[0] * scene.extent[1]), rel=1e-5)
        for a, b in itertools.combinations(plan.rooms, 2):
            overlap_x = min(a[2], b[2]) - max(a[0], b[0])
            overlap_y = min(a[3], b[3]) - max(a[1], b[1])
            assert overlap_x <= 1e-6 or overlap_y <= 1e-6
        for r in plan.rooms:
            assert min(r[2] - r[0], r[3] - r[1]) >= layout.LayoutConfig().min_room_side - 1e-6


def test_free_region_is_one_component_reaching_every_room(houses):
    cfg = scenes.HouseConfig()
    for scene, plan in houses:
        _, components = ndimage.label(scene.free)
        assert components == 1
        assert scenes.free_fraction(scene) >= cfg.min_free_fraction
        for room in plan.rooms:
            assert scenes.room_free_fraction(scene.free, room) >= cfg.min_room_free_fraction


def test_every_doorway_is_wide_and_open(houses):
    for scene, plan in houses:
        assert len(plan.walls) == len(plan.rooms) - 1
        for w in plan.walls:
            assert w.door_hi - w.door_lo >= 0.9 - 1e-6
            mid = (w.door_lo + w.door_hi) / 2
            for side in (-0.05, 0.05):  # the cell centres on both sides of the wall's centre line
                point = [0.0, 0.0]
                point[w.axis], point[1 - w.axis] = w.coord + side, mid
                i, j = occupancy.cell_of(np.array(point))
                assert scene.free[i, j], f"doorway of scene {int(scene.scene_id)} at {point} is blocked"


def test_no_wall_ends_in_a_doorway(houses):
    clearance = layout.LayoutConfig().door_clearance
    for _, plan in houses:
        for w, v in itertools.permutations(plan.walls, 2):
            if v.axis == w.axis or not w.lo <= v.coord <= w.hi:
                continue
            if min(abs(v.lo - w.coord), abs(v.hi - w.coord)) < 1e-6:  # v ends on w's line
                assert not w.door_lo - clearance < v.coord < w.door_hi + clearance


def test_slots_are_valid_or_parked(houses):
    for scene, _ in houses:
        invalid = ~scene.box_valid
        assert np.all(scene.box_center[invalid, 2] == PARKED_Z)
        assert np.all(scene.box_half[invalid] == PARKED_HALF)
        valid = scene.box_valid
        assert valid[FLOOR_SLOT] and valid[CEILING_SLOT]
        assert np.all(scene.box_half[valid] > 0)
        assert np.all((scene.box_rgb >= 0) & (scene.box_rgb <= 1))
        assert np.all((scene.box_pattern >= 0) & (scene.box_pattern < NUM_PATTERNS))
        assert np.all(np.isfinite(scene.box_center)) and np.all(np.isfinite(scene.box_yaw))
        assert valid[: valid.sum()].all()  # valid slots first, then only parked ones


def test_furniture_heights_and_some_yawed_boxes(houses):
    yawed = 0
    for scene, _ in houses:
        k = np.flatnonzero(scene.box_valid)[FIRST_OBJECT_SLOT:]
        bottom = scene.box_center[k, 2] - scene.box_half[k, 2]
        top = scene.box_center[k, 2] + scene.box_half[k, 2]
        wall = (np.abs(bottom) < 1e-5) & (np.abs(top - WALL_HEIGHT) < 1e-5)
        blocking = ~wall & (bottom < occupancy.AGENT_HEIGHT)  # furniture: the rest hangs above the agent
        assert np.all((top[blocking] >= 0.4 - 1e-5) & (top[blocking] <= 2.0 + 1e-5))
        assert np.all(bottom[blocking] < 0.8)
        quarter = np.mod(scene.box_yaw[k], np.pi / 2)
        yawed += int(np.sum(np.minimum(quarter, np.pi / 2 - quarter) > 0.05))
    assert yawed >= 10


def test_rooms_get_distinct_wall_colours():
    rgb, pattern = scenes.room_colours(np.random.default_rng(0), 8)
    assert rgb.shape == (8, 3) and pattern.shape == (8,)
    gaps = [np.abs(a - b).max() for a, b in itertools.combinations(rgb, 2)]
    assert min(gaps) > 0.03


def test_average_valid_boxes_at_64_slots(houses):
    counts = [int(scene.box_valid.sum()) for scene, _ in houses]
    assert all(scene.num_boxes == 64 for scene, _ in houses)
    assert np.mean(counts) >= 60
    assert max(counts) <= 64


@pytest.mark.parametrize("num_boxes", [scenes.MIN_NUM_BOXES, 24, 40])
def test_small_budgets_keep_whole_walls(houses, num_boxes):
    largest = sorted(HOUSE_IDS, key=lambda i: -len(houses[i][1].rooms))[:2]
    assert len(houses[largest[-1]][1].rooms) >= 7
    for scene_id in largest:
        scene, plan = scenes.generate_house(scene_id, num_boxes)
        assert scene.num_boxes == num_boxes and scene.box_valid.sum() <= num_boxes
        assert len(plan.rooms) <= scenes.max_rooms_for(num_boxes)
        assert ndimage.label(scene.free)[1] == 1
        assert all(scenes.room_free_fraction(scene.free, r) > 0.25 for r in plan.rooms)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="num_boxes"):
        scenes.generate_scene(0, scenes.MIN_NUM_BOXES - 1)
    with pytest.raises(ValueError, match="scene_id"):
        scenes.generate_scene(-1)
    with pytest.raises(ValueError, match="split"):
        scenes.scene_ids("training", 3)
    with pytest.raises(ValueError, match="count"):
        scenes.scene_ids("train", 0)


def test_windowed_occupancy_matches_full_grid(houses):
    def reference(scene):
        xs = cell_centers()
        gx, gy = np.meshgrid(xs, xs, indexing="ij")
        r, e = occupancy.NAVIGATION_RADIUS, scene.extent
        blocked = (gx < r) | (gy < r) | (gx > e[0] - r) | (gy > e[1] - r)
        for k in np.flatnonzero(scene.box_valid)[FIRST_OBJECT_SLOT:]:
            if scene.box_center[k, 2] - scene.box_half[k, 2] >= occupancy.AGENT_HEIGHT:
                continue
            c, s = np.cos(scene.box_yaw[k]), np.sin(scene.box_yaw[k])
            dx, dy = gx - scene.box_center[k, 0], gy - scene.box_center[k, 1]
            ox = np.maximum(np.abs(c * dx + s * dy) - scene.box_half[k, 0], 0)
            oy = np.maximum(np.abs(-s * dx + c * dy) - scene.box_half[k, 1], 0)
            blocked |= ox**2 + oy**2 < r * r
        return blocked

    for scene, _ in houses[:5]:
        fast = occupancy.blocked_cells(scene.box_center, scene.box_half, scene.box_yaw, scene.box_valid, scene.extent)
        assert np.array_equal(fast, reference(scene))


# ----------------------------------------------------------------------------- splits


def test_splits_are_disjoint_and_cover_ids():
    ids = {split: scenes.scene_ids(split, 250) for split in scenes.SPLITS}
    for a, b in itertools.combinations(scenes.SPLITS, 2):
        assert not set(ids[a]) & set(ids[b])
    for split, values in ids.items():
        assert all(scenes.split_of(int(i)) == split for i in values)
        assert np.all(np.diff(values) > 0)
    names = [scenes.split_of(i) for i in range(1000)]
    assert [names.count(s) for s in scenes.SPLITS] == [800, 100, 100]
    assert list(scenes.scene_ids("train", 82)[-3:]) == [79, 100, 101]


# ----------------------------------------------------------------------------- bank cache

CACHE_COUNT, CACHE_BOXES = 3, 24


@pytest.fixture(scope="module")
def val_bank():
    return scenes.generate_bank(scenes.scene_ids("val", CACHE_COUNT), CACHE_BOXES)


def test_cache_round_trip(tmp_path, monkeypatch, val_bank):
    bank = scenes.load_bank("val", CACHE_COUNT, CACHE_BOXES, cache_dir=tmp_path)
    assert _fields_equal(bank, val_bank) and bank.free.shape == (CACHE_COUNT, GRID_SIZE, GRID_SIZE)
    assert scenes.bank_cache_path("val", CACHE_COUNT, CACHE_BOXES, tmp_path).is_file()

    def no_generation(*args, **kwargs):
        raise AssertionError("a cached bank must not be regenerated")

    monkeypatch.setattr(scenes, "generate_bank", no_generation)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _fields_equal(scenes.load_bank("val", CACHE_COUNT, CACHE_BOXES, cache_dir=tmp_path), val_bank)


def _write_wrong_shapes(path: Path, bank) -> None:
    fields = {k: np.asarray(getattr(bank, k)) for k in bank.__dataclass_fields__}
    fields["free"] = fields["free"][:, :10]
    np.savez(path, **fields)


@pytest.mark.parametrize("corrupt", ["garbage", "truncated", "wrong_shapes"])
def test_corrupt_cache_is_regenerated(tmp_path, val_bank, corrupt):
    path = scenes.bank_cache_path("val", CACHE_COUNT, CACHE_BOXES, tmp_path)
    scenes.load_bank("val", CACHE_COUNT, CACHE_BOXES, cache_dir=tmp_path)
    if corrupt == "garbage":
        path.write_bytes(b"not an npz file")
    elif corrupt == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    else:
        _write_wrong_shapes(path, val_bank)
    with pytest.warns(UserWarning, match="regenerating"):
        bank = scenes.load_bank("val", CACHE_COUNT, CACHE_BOXES, cache_dir=tmp_path)
    assert _fields_equal(bank, val_bank)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rewritten file loads cleanly
        assert _fields_equal(scenes.load_bank("val", CACHE_COUNT, CACHE_BOXES, cache_dir=tmp_path), val_bank)


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MEMONAV_CACHE", str(tmp_path))
    assert scenes.default_cache_dir() == tmp_path / "scenes"
    name = scenes.bank_cache_path("test", 5, 64).name
    assert "test" in name and "n5" in name and "b64" in name and f"v{scenes.GENERATOR_VERSION}" in name
    monkeypatch.delenv("MEMONAV_CACHE")
    assert scenes.default_cache_dir() == Path("~/.cache/memonav_jax/scenes").expanduser()


# ----------------------------------------------------------------------------- MJCF scenes

ROOM_OBSTACLE = (2.5, 1.5, 0.3, 0.5, 0.8, np.radians(30.0))
FAR_AWAY = np.array([50.0, -20.0, 1.0])  # where the MJCF twin of the room stands in its file


def _room_mjcf(shift=FAR_AWAY, extra: str = "", floor: bool = True) -> str:
    """A 4 m × 4 m walled room with one yawed box, standing at `shift`: the MJCF twin of
    `box_room((4, 4), [ROOM_OBSTACLE])`, plus the geoms of `extra`."""
    sx, sy, sz = shift
    walls = "".join(
        f'<geom type="box" pos="{c[0] + sx} {c[1] + sy} {c[2] + sz}" size="{h[0]} {h[1]} {h[2]}"/>'
        for c, h in simple.outer_wall_boxes((4.0, 4.0))
    )
    x, y, hx, hy, h, yaw = ROOM_OBSTACLE
    obstacle = (f'<geom name="table" type="box" pos="{x + sx} {y + sy} {h / 2 + sz}" size="{hx} {hy} {h / 2}" '
                f'euler="0 0 {np.degrees(yaw)}" rgba="0.2 0.4 0.6 1"/>')
    plane = f'<geom name="floor" type="plane" size="6 6 0.1" pos="{sx + 2} {sy + 2} {sz}"/>' if floor else ""
    return f"<mujoco><worldbody>{plane}{walls}{obstacle}{extra}</worldbody></mujoco>"


def _write(tmp_path, text: str, name: str = "scene.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def mjcf_room(tmp_path_factory):
    return mjcf.load_mjcf_scene(_write(tmp_path_factory.mktemp("mjcf"), _room_mjcf()), num_boxes=16)


def test_mjcf_room_is_moved_into_the_area_and_matches_the_box_scene(mjcf_room):
    scene, offset = mjcf_room.scene, mjcf_room.offset
    np.testing.assert_allclose(offset, [mjcf.MARGIN + 0.1 - 50.0, mjcf.MARGIN + 0.1 + 20.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(scene.extent, 4.2 + 2 * mjcf.MARGIN, atol=1e-5)
    reference = simple.box_room((4.0, 4.0), [ROOM_OBSTACLE]).free
    shift = round((mjcf.MARGIN + 0.1) / GRID_CELL)
    assert scene.free.sum() == reference.sum() > 600  # the inside of the room, not the ring around it
    assert np.array_equal(scene.free[shift:shift + 40, shift:shift + 40], reference[:40, :40])
    table = FIRST_OBJECT_SLOT + 4
    assert scene.box_yaw[table] == pytest.approx(ROOM_OBSTACLE[5], abs=1e-5)
    np.testing.assert_allclose(scene.box_rgb[table], [0.2, 0.4, 0.6], atol=1e-6)
    assert scene.box_center[table, 2] == pytest.approx(0.4, abs=1e-5)  # the floor plane is now z = 0


def test_mjcf_other_geoms_become_boxes_with_a_warning(tmp_path):
    extra = ('<geom name="pot" type="cylinder" pos="51 -19 1.3" size="0.2 0.3"/>'
             '<geom name="slab" type="box" pos="52.5 -17 1.5" size="0.3 0.3 0.1" euler="40 0 0"/>'
             '<geom name="ghost" type="sphere" pos="51 -17 1.5" size="0.3" contype="0" conaffinity="0"/>')
    with pytest.warns(mjcf.MJCFApproximationWarning) as record:
        scene = mjcf.load_mjcf_scene(_write(tmp_path, _room_mjcf(extra=extra)), num_boxes=16).scene
    messages = " ".join(str(w.message) for w in record)
    assert "cylinder geom 'pot'" in messages and "box geom 'slab' is tilted" in messages and "ghost" not in messages
    assert int(scene.box_valid.sum()) == FIRST_OBJECT_SLOT + 5 + 2  # walls, table, pot, slab; not the ghost
    pot = FIRST_OBJECT_SLOT + 5
    np.testing.assert_allclose(scene.box_half[pot], [0.2, 0.2, 0.3], atol=1e-5)


@pytest.mark.parametrize("text, message", [
    (_room_mjcf(shift=(0, 0, 0), extra='<geom type="box" pos="17 2 0.5" size="0.2 0.2 0.5"/>'), "spans x -0.10..17.20"),
    (_room_mjcf(extra='<geom type="plane" size="1 1 0.1" pos="51 -19 1" euler="30 0 0"/>'), "not horizontal"),
    (_room_mjcf(extra='<geom type="box" pos="52 -18 1.5" size="1.9 1.9 0.5"/>'), "no enclosed free region"),
    (("<mujoco><worldbody><geom type='plane' size='5 5 0.1'/><geom type='box' pos='1 1 0.5' size='0.3 0.3 0.5'/>"
      "</worldbody></mujoco>"), "give scenes.start"),
    ("<mujoco><worldbody><geom type='plane' size='5 5 0.1'/></worldbody></mujoco>", "no geom besides planes"),
    ("<mujoco><worldbody><geom type='box'/></world", "could not parse"),
])
def test_mjcf_scenes_refused_with_the_reason(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(mjcf.MJCFSceneError, match=message) as err:
        mjcf.load_mjcf_scene(path, num_boxes=16)
    assert str(path) in str(err.value)


def test_mjcf_box_budget_and_missing_paths(tmp_path):
    path = _write(tmp_path, _room_mjcf())
    with pytest.raises(mjcf.MJCFSceneError, match="scenes.num_boxes >= 7"):
        mjcf.load_mjcf_scene(path, num_boxes=6)
    with pytest.raises(FileNotFoundError):
        mjcf.load_mjcf_scene(tmp_path / "missing.xml")
    with pytest.raises(mjcf.MJCFSceneError, match="not found"):
        mjcf.scene_files([str(tmp_path / "nowhere")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(mjcf.MJCFSceneError, match="no .xml file"):
        mjcf.scene_files([str(empty)])
    assert mjcf.scene_files([str(tmp_path)]) == [path]


def test_mjcf_start_point_picks_its_region(tmp_path):
    open_scene = ("<mujoco><worldbody><geom type='plane' size='5 5 0.1'/>"
                  "<geom type='box' pos='1 1 0.5' size='0.3 0.3 0.5'/></worldbody></mujoco>")
    path = _write(tmp_path, open_scene)
    loaded = mjcf.load_mjcf_scene(path, num_boxes=8, start=(1.0, 0.3))  # beside the box, in the ring around it
    cell = occupancy.cell_of(np.array([1.0, 0.3]) + loaded.offset[:2])
    assert loaded.scene.free[cell[0], cell[1]] and loaded.scene.free.sum() > 100
    room = _write(tmp_path, _room_mjcf(), "room.xml")
    outside = mjcf.load_mjcf_scene(room, num_boxes=16, start=(FAR_AWAY[0] - 0.45, FAR_AWAY[1] + 2.0))
    inside = mjcf.load_mjcf_scene(room, num_boxes=16)
    assert not np.any(outside.scene.free & inside.scene.free)
    with pytest.raises(mjcf.MJCFSceneError, match="scenes.start lies in a blocked cell"):
        mjcf.load_mjcf_scene(room, num_boxes=16, start=(FAR_AWAY[0] + 2.5, FAR_AWAY[1] + 1.5))


def test_scene_source_records_rebuild_their_scenes(tmp_path):
    room = _write(tmp_path, _room_mjcf(), "room.xml")
    built, record = source.mjcf_scenes([str(room)], num_boxes=16)
    lookup = source.scene_lookup(json.loads(json.dumps(record)))
    assert_trees_equal(lookup(0), built[0])
    assert lookup(1) is None
    room.write_text(_room_mjcf(shift=(0, 0, 0)))
    with pytest.raises(source.SceneSourceError, match="changed since the episodes were made"):
        source.scene_lookup(record)(0)
    stale = {**source.procedural_record(64), "generator_version": procedural.GENERATOR_VERSION - 1}
    with pytest.raises(source.SceneSourceError, match="generator version"):
        source.scene_lookup(stale, where="old.json")
    assert source.scene_lookup(source.room_record(4.0, 8))(0).num_boxes == 8
    with pytest.raises(source.SceneSourceError, match="not one of"):
        source.scene_lookup({"source": "lidar", "num_boxes": 8})


def test_episode_file_records_and_reloads_its_mjcf_scenes(tmp_path):
    room = _write(tmp_path, _room_mjcf(), "room.xml")
    bank, record = source.mjcf_scenes([str(tmp_path)], num_boxes=16)
    data = episodes.make_dataset(bank, "1goal_easy", 6, seed=1, num_boxes=16, scene_source=record)
    path = str(tmp_path / "eps.json")
    episodes.save_dataset(data, path)
    loaded = episodes.load_dataset(path)
    assert [e.episode_id for e in loaded] == [r["episode_id"] for r in data["episodes"]]
    assert dataset.dataset_num_boxes(path) == 16
    room.write_text(room.read_text().replace('name="table"', 'name="desk"'))
    with pytest.raises(episodes.EpisodeError, match="changed since"):
        episodes.load_dataset(path)
    headless = {k: v for k, v in data.items() if k != "scenes"}
    episodes.save_dataset(headless, path)
    with pytest.raises(episodes.EpisodeError, match="no 'scenes' header"):
        episodes.load_dataset(path)


# ----------------------------------------------------------------------------- tools/show_scene.py


@pytest.fixture(scope="module")
def show_scene():
    from tools import show_scene

    return show_scene


def test_show_scene_writes_a_png(show_scene, houses, tmp_path, monkeypatch):
    scene = houses[0][0]
    pose = show_scene.default_pose(scene, seed=1)
    assert scene.free[occupancy.cell_of(pose[:2])[0], occupancy.cell_of(pose[:2])[1]]
    calls = []

    def fake_render(s, p):
        calls.append(np.asarray(p))
        return np.zeros((8, 32, 3), np.uint8), np.ones((8, 32), np.float32)

    monkeypatch.setattr(show_scene, "render_at", fake_render)
    out = tmp_path / "scene.png"
    assert show_scene.main(["--scene-id", "0", "--split", "val", "--pose", "1.5", "2.0", "0.5", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_allclose(calls[0], [1.5, 2.0, 0.5])
    assert show_scene.global_scene_id(0, "val") == 80 and show_scene.global_scene_id(7, None) == 7
