"""Episode sampling rules, JSON datasets (round trip and validation), and device episode pools."""

import dataclasses
import json
import math
import os

import jax
import numpy as np
import pytest

from memonav_jax.env import episodes, geodesic
from memonav_jax.env.episodes import EpisodeConfig, EpisodeError, sampling
from memonav_jax.env.scenes.occupancy import cell_of
from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, stack_scenes
from memonav_jax.env.scenes.simple import box_room

NUM_BOXES = 16


def house(scene_id: int):
    """A 9 × 8 m room split by two walls with doorways, plus furniture."""
    shift = 0.3 * (scene_id % 3)
    obstacles = [(3.5 + shift, 2.5, 0.05, 2.5, 2.6, 0.0), (3.5 + shift, 7.0, 0.05, 1.0, 2.6, 0.0),
                 (7.1, 4.0 + shift, 1.9, 0.05, 2.6, 0.0), (1.5, 6.5, 0.5, 0.3, 0.8, 0.4), (7.5, 2.0, 0.4, 0.4, 1.0, 0.0)]
    return box_room((9.0, 8.0), obstacles=obstacles, num_boxes=NUM_BOXES, scene_id=scene_id)


@pytest.fixture(scope="module")
def scenes():
    return [house(11), house(12), house(13)]


@pytest.fixture(scope="module")
def lookup(scenes):
    return {int(s.scene_id): s for s in scenes}


def leg_geodesics(scene, episode):
    """Reference leg distances of `episode`: Dijkstra from each goal cell, read at the previous point."""
    cells = cell_of(episode.points())
    fields = geodesic.distance_fields_reference(scene.free, cells[1:])
    return np.array([fields[k][cells[k][0], cells[k][1]] for k in range(episode.num_goals)])


def obstacle_distance(scene, xy):
    """Distance (metres) from `xy` to the nearest object box footprint or the house border."""
    best = min(xy[0], xy[1], scene.extent[0] - xy[0], scene.extent[1] - xy[1])
    for k in range(FIRST_OBJECT_SLOT, scene.num_boxes):
        if not scene.box_valid[k]:
            continue
        c, s = math.cos(scene.box_yaw[k]), math.sin(scene.box_yaw[k])
        dx, dy = xy[0] - scene.box_center[k, 0], xy[1] - scene.box_center[k, 1]
        lx, ly = abs(c * dx + s * dy) - scene.box_half[k, 0], abs(-s * dx + c * dy) - scene.box_half[k, 1]
        best = min(best, math.hypot(max(lx, 0.0), max(ly, 0.0)))
    return best


@pytest.fixture(scope="module")
def samples(scenes):
    rng = np.random.default_rng(0)
    return {kind: episodes.sample_episodes(scenes[0], kind, 6, rng) for kind in episodes.KINDS}


def check_common(scene, episode, kind):
    free = np.asarray(scene.free)
    for cell in cell_of(episode.points()):
        assert free[cell[0], cell[1]], f"{episode.episode_id}: a point is not in a free cell"
    np.testing.assert_allclose(episode.geodesic, leg_geodesics(scene, episode), atol=1e-4)
    for goal in episode.goals:
        assert obstacle_distance(scene, goal[:2]) >= 0.4 - 1e-6
    assert episode.num_goals == episodes.num_goals_of(kind)
    assert np.all(np.abs(episode.goals[:, 2]) <= math.pi + 1e-6)


@pytest.mark.parametrize("kind", ["1goal_easy", "1goal_medium", "1goal_hard", "1goal_random"])
def test_one_goal_episodes_fall_in_their_difficulty_range(scenes, samples, kind):
    lo, hi = episodes.ONE_GOAL_RANGES[kind]
    for e in samples[kind]:
        check_common(scenes[0], e, kind)
        assert lo <= e.geodesic[0] <= hi


@pytest.mark.parametrize("kind", ["2goal", "3goal", "4goal"])
def test_multi_goal_episodes_follow_the_five_rules(scenes, samples, kind):
    scene = scenes[0]
    for e in samples[kind]:
        check_common(scene, e, kind)
        assert np.all((e.geodesic >= 1.0) & (e.geodesic <= 10.0)), e.geodesic
        points = e.points()
        final = geodesic.distance_fields_reference(scene.free, cell_of(points[-1:]))[0]
        earlier = cell_of(points[:-2])  # the start and goals before the previous one
        assert min(final[c[0], c[1]] for c in earlier) <= 1.5 + 1e-4
        toward = math.atan2(points[1, 1] - points[0, 1], points[1, 0] - points[0, 0])
        assert abs(math.remainder(e.start[2] - toward, 2 * math.pi)) < 1e-3


def test_intermediate_goal_maximises_mean_distance(scenes):
    """With every valid candidate scored, the pick is the global argmax of the mean distance."""
    cfg = EpisodeConfig(num_candidates=100_000)
    geo = sampling._SceneGeodesics(scenes[0], cfg)
    rng = np.random.default_rng(5)
    cells = [np.array([10, 10]), np.array([60, 15])]  # two free cells in different rooms
    pick = sampling._next_intermediate(geo, cells, cfg, rng)
    d_prev = geo.field(cells[-1])
    valid = geo.goal_ok & (d_prev >= 1.0) & (d_prev <= 10.0)
    mean = np.mean([geo.field(c) for c in cells], axis=0)
    assert valid[pick[0], pick[1]]
    assert mean[pick[0], pick[1]] == pytest.approx(np.max(np.where(valid, mean, -np.inf)))


def test_sampling_is_seeded_and_validated(scenes):
    a = episodes.sample_episodes(scenes[1], "2goal", 3, np.random.default_rng(7))
    b = episodes.sample_episodes(scenes[1], "2goal", 3, np.random.default_rng(7))
    c = episodes.sample_episodes(scenes[1], "2goal", 3, np.random.default_rng(8))
    assert [episodes.episode_to_json(e) for e in a] == [episodes.episode_to_json(e) for e in b]
    assert [episodes.episode_to_json(e) for e in a] != [episodes.episode_to_json(e) for e in c]
    with pytest.raises(ValueError, match="unknown episode kind"):
        episodes.sample_episodes(scenes[0], "5goal", 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="numpy Generator"):
        episodes.sample_episodes(scenes[0], "2goal", 1, 0)
    tiny = box_room((2.0, 2.0), num_boxes=NUM_BOXES, scene_id=99)
    with pytest.raises(ValueError, match="no 1goal_hard episode"):
        episodes.sample_episodes(tiny, "1goal_hard", 1, np.random.default_rng(0), EpisodeConfig(max_tries=5))


# -- datasets -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(scenes):
    return episodes.make_dataset(scenes, "3goal", 7, seed=3, split="val")


def test_make_dataset_header_spread_and_determinism(scenes, dataset):
    assert dataset["format"] == "memonav_jax.episodes" and dataset["version"] == 1
    assert (dataset["split"], dataset["kind"], dataset["num_boxes"]) == ("val", "3goal", NUM_BOXES)
    scene_ids = [r["scene_id"] for r in dataset["episodes"]]
    assert scene_ids == [11, 12, 13, 11, 12, 13, 11]  # even spread, round-robin order
    assert len({r["episode_id"] for r in dataset["episodes"]}) == 7
    again = episodes.make_dataset(stack_scenes(scenes), "3goal", 7, seed=3, split="val")
    assert again["episodes"] == dataset["episodes"]
    one_scene = episodes.make_dataset(scenes[1:2], "3goal", 2, seed=3, split="val")
    assert one_scene["episodes"] == [r for r in dataset["episodes"] if r["scene_id"] == 12]


def test_save_load_round_trip_is_atomic(tmp_path, dataset, lookup):
    path = tmp_path / "new_folder" / "val_3goal.json"
    episodes.save_dataset(dataset, str(path))
    assert os.listdir(path.parent) == ["val_3goal.json"]  # no temporary file left behind
    loaded = episodes.load_dataset(str(path), lookup)
    assert [episodes.episode_to_json(e) for e in loaded] == dataset["episodes"]
    loaded_by_callable = episodes.load_dataset(str(path), lookup.get)
    assert len(loaded_by_callable) == 7


def write(tmp_path, data, name="bad.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


def edited(dataset, index, **changes):
    data = json.loads(json.dumps(dataset))
    data["episodes"][index].update(changes)
    return data


def test_load_rejects_bad_files(tmp_path, dataset, lookup):
    with pytest.raises(EpisodeError, match="not valid JSON"):
        episodes.load_dataset(write(tmp_path, "{not json"), lookup)
    with pytest.raises(EpisodeError, match="format"):
        episodes.load_dataset(write(tmp_path, {**dataset, "format": "habitat"}), lookup)
    with pytest.raises(EpisodeError, match="version 2"):
        episodes.load_dataset(write(tmp_path, {**dataset, "version": 2}), lookup)
    with pytest.raises(EpisodeError, match="unknown kind"):
        episodes.load_dataset(write(tmp_path, {**dataset, "kind": "9goal"}), lookup)
    wrong_count = edited(dataset, 3, goals=dataset["episodes"][3]["goals"][:2], geodesic=dataset["episodes"][3]["geodesic"][:2])
    with pytest.raises(EpisodeError, match=f"{dataset['episodes'][3]['episode_id']}: 2 goals, but kind 3goal has 3"):
        episodes.load_dataset(write(tmp_path, wrong_count), lookup)
    with pytest.raises(EpisodeError, match="cannot read"):
        episodes.load_dataset(str(tmp_path / "missing.json"), lookup)
    bad = edited(dataset, 2, goals=[[1.0, 2.0]])
    with pytest.raises(EpisodeError, match=dataset["episodes"][2]["episode_id"]):
        episodes.load_dataset(write(tmp_path, bad), lookup)


def test_mixed_kind_dataset_round_trips_and_refuses_other_goal_counts(tmp_path, scenes, lookup):
    """An "imitation" file holds 1- to 4-goal episodes; load_dataset accepts exactly those counts."""
    mixed = episodes.make_dataset(scenes, "imitation", 12, seed=5, split="train")
    counts = [len(r["goals"]) for r in mixed["episodes"]]
    assert set(counts) <= {1, 2, 3, 4} and len(set(counts)) >= 2, counts  # a real mix, not one kind
    path = tmp_path / "train_imitation.json"
    episodes.save_dataset(mixed, str(path))
    loaded = episodes.load_dataset(str(path), lookup)
    assert len(loaded) == 12
    assert [e.num_goals for e in loaded] == counts
    assert [episodes.episode_to_json(e) for e in loaded] == mixed["episodes"]
    record = next(r for r in mixed["episodes"] if len(r["goals"]) == 4)
    index = mixed["episodes"].index(record)
    five_goals = edited(mixed, index, goals=record["goals"] + record["goals"][-1:],
                        geodesic=record["geodesic"] + [0.0])
    with pytest.raises(EpisodeError, match=rf"{record['episode_id']}: 5 goals, but kind imitation has 1, 2, 3 or 4 "
                                           r"\(a mix of 1goal_random, 2goal, 3goal, 4goal\)"):
        episodes.load_dataset(write(tmp_path, five_goals), lookup)
    no_goals = edited(mixed, index, goals=[], geodesic=[])
    with pytest.raises(EpisodeError, match=f"{record['episode_id']}: .*goals a non-empty list"):
        episodes.load_dataset(write(tmp_path, no_goals), lookup)


def test_load_rejects_unknown_scenes(tmp_path, dataset, lookup):
    victim = dataset["episodes"][1]["episode_id"]
    path = write(tmp_path, edited(dataset, 1, scene_id=77))
    with pytest.raises(EpisodeError, match=f"{victim}: unknown scene id 77"):
        episodes.load_dataset(path, lookup)
    with pytest.raises(EpisodeError, match=f"{victim}: unknown scene id 77"):
        episodes.load_dataset(path, lookup.get)

    def raising(scene_id):
        return lookup[scene_id]
    with pytest.raises(EpisodeError, match=f"{victim}: unknown scene id 77.*KeyError"):
        episodes.load_dataset(path, raising)


def test_load_rejects_points_in_obstacles(tmp_path, dataset, lookup):
    record = dataset["episodes"][0]
    inside_wall = [4.1, 1.0, 0.0]  # scene 11's first interior wall (x = 3.5 + 0.6)
    with pytest.raises(EpisodeError, match=f"{record['episode_id']}: start .* inside an obstacle"):
        episodes.load_dataset(write(tmp_path, edited(dataset, 0, start=inside_wall)), lookup)
    goals = [list(g) for g in record["goals"]]
    goals[1] = [0.05, 4.0, 0.0]  # within the agent radius of the outer wall
    with pytest.raises(EpisodeError, match=f"{record['episode_id']}: goal 1 .* inside an obstacle"):
        episodes.load_dataset(write(tmp_path, edited(dataset, 0, goals=goals)), lookup)


def test_load_rejects_wrong_geodesics(tmp_path, dataset, lookup):
    record = dataset["episodes"][4]
    legs = list(record["geodesic"])
    legs[2] += 0.31
    with pytest.raises(EpisodeError, match=f"{record['episode_id']}: recorded geodesic .* leg 2"):
        episodes.load_dataset(write(tmp_path, edited(dataset, 4, geodesic=legs)), lookup)
    legs[2] -= 0.31 - 0.25  # within the 0.3 m tolerance
    assert len(episodes.load_dataset(write(tmp_path, edited(dataset, 4, geodesic=legs)), lookup)) == 7


def test_load_rejects_unreachable_goals(tmp_path, dataset, lookup):
    scene = lookup[11]
    split_free = np.asarray(scene.free).copy()
    split_free[:, 45:47] = False  # a scene whose free cells form two regions (y < 4.5 and y > 4.7)
    islands = dataclasses.replace(scene, free=split_free)
    record = dataset["episodes"][0]
    start = [2.0, 2.0, 0.0]
    goals = [[2.0, 6.0, 0.0], [2.5, 6.0, 0.0], [3.0, 6.0, 0.0]]
    data = edited(dataset, 0, start=start, goals=goals, geodesic=[4.0, 0.5, 0.5])
    data["episodes"] = data["episodes"][:1]
    with pytest.raises(EpisodeError, match=f"{record['episode_id']}: goal 0 is unreachable"):
        episodes.load_dataset(write(tmp_path, data), {11: islands})


# -- pools --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mixed_episodes(scenes):
    rng = np.random.default_rng(1)
    return (episodes.sample_episodes(scenes[2], "1goal_easy", 2, rng)
            + episodes.sample_episodes(scenes[0], "3goal", 2, rng))


def test_build_pool_pads_and_matches_reference_fields(scenes, mixed_episodes):
    bank = stack_scenes(scenes)
    index_of = {11: 0, 12: 1, 13: 2}
    pool = episodes.build_pool(mixed_episodes, index_of, bank, max_goals=4, method="host")
    assert pool.fields.shape == (4, 4, 160, 160) and str(pool.fields.dtype) == "float16"
    np.testing.assert_array_equal(pool.scene_index, [2, 2, 0, 0])
    np.testing.assert_array_equal(pool.num_goals, [1, 1, 3, 3])
    e0 = mixed_episodes[0]
    np.testing.assert_allclose(pool.goals[0], np.repeat(e0.goals, 4, axis=0), atol=1e-6)
    np.testing.assert_allclose(pool.leg_geodesic[0], [e0.geodesic[0], 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(pool.leg_geodesic[2, :3], mixed_episodes[2].geodesic, atol=1e-6)
    np.testing.assert_allclose(pool.start, np.stack([e.start for e in mixed_episodes]), atol=1e-6)
    e2 = mixed_episodes[2]
    for k in range(4):
        goal = cell_of(e2.goals[min(k, 2), :2])
        ref = geodesic.distance_fields_reference(scenes[0].free, goal[None])[0]
        got = np.asarray(pool.fields[2, k], np.float32)
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
        np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(pool.fields[0, 3], pool.fields[0, 0])


def test_build_pool_jax_equals_host(scenes, mixed_episodes):
    bank = stack_scenes(scenes)
    index_of = {11: 0, 12: 1, 13: 2}
    host = episodes.build_pool(mixed_episodes, index_of, bank, max_goals=3, method="host")
    device = episodes.build_pool(mixed_episodes, index_of, bank, max_goals=3, method="jax", chunk=5)
    a, b = np.asarray(host.fields, np.float32), np.asarray(device.fields, np.float32)
    np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
    np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(a)], atol=2e-2)


def test_build_pool_validates(scenes, mixed_episodes):
    bank = stack_scenes(scenes)
    with pytest.raises(ValueError, match="raise max_goals"):
        episodes.build_pool(mixed_episodes, {11: 0, 12: 1, 13: 2}, bank, max_goals=2)
    with pytest.raises(ValueError, match="not in scene_index_of"):
        episodes.build_pool(mixed_episodes, {11: 0}, bank, max_goals=4)
    with pytest.raises(ValueError, match="outside the bank"):
        episodes.build_pool(mixed_episodes, {11: 0, 13: 5}, bank, max_goals=4)
    with pytest.raises(ValueError, match="Scene bank"):
        episodes.build_pool(mixed_episodes, {11: 0, 13: 0}, scenes[0], max_goals=4)


def test_sample_pool(scenes):
    bank = stack_scenes(scenes)
    eps, pool = episodes.sample_pool(bank, "2goal", 5, seed=4, max_goals=3)
    assert len(eps) == 5 and pool.goals.shape == (5, 3, 3) and pool.size == 5
    np.testing.assert_array_equal(pool.scene_index, [0, 1, 2, 0, 1])
    np.testing.assert_allclose(pool.leg_geodesic[:, :2], np.stack([e.geodesic for e in eps]), atol=1e-6)
    # the field at the start (looked up at a continuous position) is the recorded first leg
    at_start = jax.vmap(geodesic.distance_at)(pool.fields[:, 0], pool.start[:, :2])
    np.testing.assert_allclose(at_start, [e.geodesic[0] for e in eps], atol=0.05)


# -- the builder tool and the committed sets ----------------------------------------------------
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
COMMITTED = [f"{split}_{kind}" for split in ("test", "val") for kind in ("1goal_hard", "2goal", "3goal", "4goal")]


def house_lookup():
    from memonav_jax.env.scenes.procedural import generate_scene

    cache = {}

    def lookup(scene_id):
        if scene_id not in cache:
            cache[scene_id] = generate_scene(scene_id)
        return cache[scene_id]
    return lookup


def test_make_episodes_tool_writes_a_valid_file(tmp_path):
    from tools import make_episodes as tool

    out = tmp_path / "val_2goal.json"
    assert tool.main(["--split", "val", "--kind", "2goal", "--count", "4", "--num-scenes", "2", "--out", str(out)]) == 0
    loaded = episodes.load_dataset(str(out), house_lookup())
    assert [e.scene_id for e in loaded] == [80, 81, 80, 81]
    with pytest.raises(SystemExit):
        tool.parse_args(["--split", "val"])  # neither --out nor --all


@pytest.mark.slow
@pytest.mark.parametrize("name", COMMITTED)
def test_committed_sets_match_the_current_houses(tmp_path, name):
    """A change to the house generator makes these fail: rerun `tools/make_episodes.py --all`."""
    path = os.path.join(ROOT, "data", "episodes", f"{name}.json")
    if not os.path.exists(path):
        pytest.skip(f"{path} not built yet")
    with open(path) as f:
        data = json.load(f)
    assert len(data["episodes"]) == 1000 and data["split"] == name.split("_")[0]
    data["episodes"] = data["episodes"][:40]  # validate a prefix: it covers all 20 houses twice
    episodes.load_dataset(write(tmp_path, data), house_lookup())
