"""Panorama rendering: fast caster vs mjx.ray vs MuJoCo C mj_ray, layout, batching, the benchmark tool."""

import importlib.util
import json
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from memonav_jax.env import mjx_model, render
from memonav_jax.env.mjx_import import mjx
from memonav_jax.env.scenes import simple
from memonav_jax.env.scenes.scene import GRID_CELL, scene_at, stack_scenes

NUM_BOXES = 16
POSES_PER_SCENE = 7
SMALL = render.PanoramaConfig(height=16, width=63)
ROOT = pathlib.Path(__file__).resolve().parents[2]
# jitted once per config (cfg is static); every test calls these instead of op-by-op dispatch
render_fast = jax.jit(render.render_panorama, static_argnums=2)
cast_fast = jax.jit(render.hit_fast, static_argnums=2)
render_with_model = jax.jit(lambda scene, pose, model, cfg: render.render_panorama(scene, pose, cfg, model=model),
                            static_argnums=3)

OBSTACLE_SETS = [
    [(1.0, 1.0, 0.3, 0.2, 1.0, 0.0), (3.0, 1.2, 0.25, 0.4, 0.5, 0.6), (2.5, 3.0, 0.4, 0.15, 2.0, -0.9)],
    [(2.5, 1.5, 0.6, 0.1, 2.6, 0.3), (1.2, 3.0, 0.2, 0.2, 0.3, 0.8), (4.0, 2.6, 0.5, 0.3, 0.75, 0.0),
     (1.0, 1.0, 0.15, 0.35, 1.4, 1.2)],
    [(2.0, 2.0, 0.3, 0.3, 0.45, 0.785), (0.8, 2.5, 0.1, 0.6, 2.0, 0.0)],
]
EXTENTS = [(4.0, 4.0), (5.0, 3.5), (3.0, 4.5)]


def random_free_poses(scene, count, rng):
    """(count, 3) poses (x, y, yaw) at random navigable cells of `scene`."""
    cells = np.argwhere(np.asarray(scene.free))
    picks = cells[rng.choice(len(cells), count, replace=False)]
    xy = (picks + rng.uniform(0.3, 0.7, size=picks.shape)) * GRID_CELL
    return np.concatenate([xy, rng.uniform(-np.pi, np.pi, size=(count, 1))], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def template():
    return mjx_model.put_template(NUM_BOXES)


@pytest.fixture(scope="module")
def world():
    """Three scenes, their bank, and ~20 envs (scene index, pose) spread over them."""
    rng = np.random.default_rng(0)
    scenes = [simple.box_room(e, o, num_boxes=NUM_BOXES, scene_id=k)
              for k, (e, o) in enumerate(zip(EXTENTS, OBSTACLE_SETS))]
    poses = np.concatenate([random_free_poses(s, POSES_PER_SCENE, rng) for s in scenes])
    index = np.repeat(np.arange(len(scenes)), POSES_PER_SCENE)
    return scenes, jax.tree_util.tree_map(jnp.asarray, stack_scenes(scenes)), jnp.asarray(index), jnp.asarray(poses)


def batched_fast(cfg):
    return jax.jit(jax.vmap(lambda bank, i, p: render.hit_fast(scene_at(bank, i), p, cfg), in_axes=(None, 0, 0)))


@pytest.fixture(scope="module")
def fast_hits(world):
    _, bank, index, poses = world
    return batched_fast(SMALL)(bank, index, poses)


@pytest.fixture(scope="module")
def mjx_hits(world, template):
    _, bank, index, poses = world
    models = mjx_model.batched_scene_model(template[1], bank)
    env_models = jax.tree_util.tree_map(lambda x: x[index], models)
    return jax.jit(jax.vmap(lambda m, p: render.hit_mjx(m, p, SMALL)))(env_models, poses)


@pytest.mark.slow
def test_fast_matches_mjx_ray(fast_hits, mjx_hits):
    (df, gf), (dm, gm) = fast_hits, mjx_hits
    agree = (gf == gm) & (np.abs(np.minimum(df, 1e3) - np.minimum(dm, 1e3)) < 0.01)
    assert float(np.mean(agree)) >= 0.995
    assert int(np.sum(gf < 0)) == 0, "closed rooms: every ray must hit something"


def test_fast_variants_agree(world, fast_hits):
    _, bank, index, poses = world
    reference_dist, reference_geom = fast_hits
    for variant in render.FAST_VARIANTS:
        cfg = render.PanoramaConfig(height=SMALL.height, width=SMALL.width, fast_variant=variant)
        dist, geom = batched_fast(cfg)(bank, index, poses)
        assert float(np.mean(geom == reference_geom)) > 0.999, variant
        np.testing.assert_allclose(dist, reference_dist, rtol=1e-4, err_msg=variant)


def test_sample_of_rays_matches_mujoco_c(world, template, fast_hits):
    scenes, _, index, poses = world
    m_cpu = template[0]
    agent = mjx_model.agent_body_id(m_cpu)
    dirs = render.ray_directions(SMALL)
    rng = np.random.default_rng(1)
    geomid = np.zeros(1, np.int32)
    checked = agreed = 0
    for env in range(0, len(index), 3):
        m = mjx_model.cpu_scene_model(m_cpu, scenes[int(index[env])])
        d = mujoco.MjData(m)
        x, y, yaw = np.asarray(poses[env], np.float64)
        d.qpos[:3] = (x, y, yaw)
        mujoco.mj_kinematics(m, d)
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        for i, j in zip(rng.integers(0, SMALL.height, 12), rng.integers(0, SMALL.width, 12)):
            vec = rot @ dirs[i, j].astype(np.float64)
            dist = mujoco.mj_ray(m, d, np.array([x, y, SMALL.camera_height]), vec, None, 1, agent, geomid)
            checked += 1
            same_geom = geomid[0] == int(fast_hits[1][env, i, j])
            agreed += int(same_geom and abs(dist - float(fast_hits[0][env, i, j])) < 0.01)
    assert agreed >= checked - 1, f"{agreed}/{checked} rays agree with mujoco.mj_ray"


def test_template_agent_body_constant(template):
    assert render.TEMPLATE_AGENT_BODY == mjx_model.agent_body_id(template[0])


def test_ray_directions_are_unit_and_laid_out():
    cfg = render.PanoramaConfig(height=8, width=252)
    dirs = render.ray_directions(cfg)
    assert dirs.shape == (8, 252, 3) and dirs.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    ahead = np.argmax(dirs[4, :, 0])
    assert 113 <= ahead <= 117
    assert dirs[0, 0, 2] > 0 > dirs[-1, 0, 2], "row 0 looks up, the last row down"
    assert dirs[4, 0, 1] > 0 > dirs[4, 0, 0], "column 0 looks to the rear-left"


def test_wall_ahead_is_in_the_centre_columns():
    scene = simple.box_room((4.0, 4.0), num_boxes=8)
    cfg = render.PanoramaConfig(height=15, width=63)  # odd height: row 7 is level
    assert render.row_elevations(cfg)[7] == 0.0
    dist, geom = cast_fast(scene, jnp.array([1.0, 2.0, 0.0]), cfg)
    ahead = np.argmax(render.ray_directions(cfg)[7, :, 0])
    east_wall, west_wall = 5, 4  # outer_wall_boxes order: south, north, west, east
    assert int(geom[7, ahead]) == east_wall and int(geom[6, ahead]) == east_wall
    assert int(geom[7, (ahead + 63 // 2) % 63]) == west_wall
    assert abs(float(dist[7, ahead]) - 3.0 / np.cos(render.column_azimuths(cfg)[ahead])) < 1e-4
    horizontal = float(dist[6, ahead] * np.cos(render.row_elevations(cfg)[6]))
    assert abs(horizontal - 3.0 / np.cos(render.column_azimuths(cfg)[ahead])) < 1e-4


def test_turning_by_whole_columns_rolls_the_image(world):
    scenes, _, _, _ = world
    cfg = render.PanoramaConfig(height=16, width=63)
    step = 2 * np.pi / cfg.width
    dist0, geom0 = cast_fast(scenes[1], jnp.array([2.2, 2.6, 0.4]), cfg)
    for k in (1, 5, -7):
        dist, geom = cast_fast(scenes[1], jnp.array([2.2, 2.6, 0.4 + k * step]), cfg)
        assert float(np.mean(np.roll(geom0, k, axis=1) == geom)) > 0.99
        close = np.abs(np.roll(dist0, k, axis=1) - dist) < 1e-3
        assert float(np.mean(close)) > 0.99


def test_depth_range_dtype_and_no_hit(world):
    scenes, _, _, poses = world
    rgb, depth = render_fast(scenes[0], poses[0], SMALL)
    assert rgb.shape == (16, 63, 3) and rgb.dtype == jnp.uint8
    assert depth.shape == (16, 63, 1) and depth.dtype == jnp.float32
    assert 0.0 < float(depth.min()) and float(depth.max()) <= 1.0
    near_clip = render.PanoramaConfig(height=16, width=63, max_depth=0.5)
    _, clipped = render_fast(scenes[0], poses[0], near_clip)
    assert float(clipped.max()) == 1.0 and float(clipped.min()) < 1.0
    floor_only = scenes[0].replace(box_valid=np.arange(NUM_BOXES) == 0)
    rgb, depth = render_fast(floor_only, jnp.array([2.0, 2.0, 0.3]), SMALL)  # room centre
    sky = render.row_elevations(SMALL) > 0
    assert np.all(depth[sky] == 1.0) and np.all(rgb[sky] == 0)
    assert np.all(depth[-1] < 1.0) and np.all(rgb[-1].max(axis=-1) > 0), "the floor below"


def test_colours_differ_by_face_and_pattern():
    scene = simple.box_room((4.0, 4.0), num_boxes=8)
    cfg = render.PanoramaConfig(height=16, width=252)
    pose = jnp.array([2.0, 2.0, 0.0])
    white_plain = scene.replace(box_rgb=np.ones((8, 3), np.float32), box_pattern=np.zeros(8, np.int32))
    rgb, _ = render_fast(white_plain, pose, cfg)
    _, geom = cast_fast(scene, pose, cfg)
    row, walls = np.asarray(rgb[8, :, 0]), np.asarray(geom[8])
    levels = {int(w): set(row[walls == w].tolist()) for w in range(2, 6)}
    assert all(len(v) == 1 for v in levels.values()), "a plain wall has one brightness"
    assert len({v.pop() for v in levels.values()}) == 4, "walls facing four ways differ"
    striped, _ = render_fast(scene.replace(box_rgb=np.ones((8, 3), np.float32)), pose, cfg)
    assert len(set(np.asarray(striped[8, walls == 5, 0]).tolist())) == 2, "stripes give two levels"


def test_vmapped_batch_equals_per_env_calls(world):
    scenes, bank, index, poses = world
    envs = [0, 8, 15]
    batch = jax.jit(jax.vmap(lambda i, p: render.render_panorama(scene_at(bank, i), p, SMALL)))
    rgb_b, depth_b = batch(index[jnp.array(envs)], poses[jnp.array(envs)])
    for k, env in enumerate(envs):
        rgb, depth = render_fast(scenes[int(index[env])], poses[env], SMALL)
        np.testing.assert_array_equal(rgb_b[k], rgb)
        np.testing.assert_allclose(depth_b[k], depth, rtol=1e-6)


@pytest.mark.slow
def test_mjx_backend_shades_like_fast(world, template, fast_hits, mjx_hits):
    scenes, _, index, poses = world
    env = 3
    scene = scenes[int(index[env])]
    model = mjx_model.scene_model(template[1], scene)
    cfg = render.PanoramaConfig(height=SMALL.height, width=SMALL.width, backend="mjx")
    rgb_m, depth_m = render_with_model(scene, poses[env], model, cfg)
    rgb_f, depth_f = render_fast(scene, poses[env], SMALL)
    same_hit = np.asarray(fast_hits[1][env] == mjx_hits[1][env])
    np.testing.assert_allclose(depth_m, depth_f, atol=1e-3)
    assert float(np.mean(np.all(rgb_m == rgb_f, axis=-1)[same_hit])) > 0.98


@pytest.mark.slow
def test_render_mjx_model_on_a_user_mjcf():
    xml = """<mujoco><asset><material name="m"/></asset><worldbody>
      <geom type="plane" size="5 5 0.1" rgba="0.2 0.8 0.2 1" material="m"/>
      <body pos="2 0 0.88"><joint type="slide" axis="0 0 1"/>
        <geom type="sphere" size="0.5" rgba="1 0 0 1" material="m"/></body>
    </worldbody></mujoco>"""
    model = mjx.put_model(mujoco.MjModel.from_xml_string(xml), impl="jax")
    data = mjx.kinematics(model, mjx.make_data(model))
    cfg = render.PanoramaConfig(height=9, width=36)
    rgb, depth = jax.jit(render.render_mjx_model, static_argnums=3)(model, data, jnp.zeros(3), cfg)
    ahead = int(np.argmax(render.ray_directions(cfg)[4, :, 0]))
    dirs = render.ray_directions(cfg)[4, ahead].astype(np.float64)
    centre = np.array([2.0, 0.0, 0.0])  # sphere centre relative to the camera
    b = dirs @ centre
    expected = b - np.sqrt(b * b - centre @ centre + 0.25)
    assert abs(float(depth[4, ahead, 0]) * cfg.max_depth - expected) < 1e-4
    assert tuple(np.asarray(rgb[4, ahead])) == (255, 0, 0)
    assert tuple(np.asarray(rgb[-1, 0])) == (51, 204, 51), "the floor plane below"
    assert np.all(np.asarray(depth[0]) == 1.0) and np.all(np.asarray(rgb[0]) == 0), "nothing above the horizon"
    with pytest.raises(ValueError, match="geom_rgb"):
        render.render_mjx_model(model, data, jnp.zeros(3), cfg, geom_rgb=np.zeros((3, 3)))


def test_config_validation_and_dispatch(world):
    for bad in (dict(height=0), dict(vfov_deg=180.0), dict(max_depth=0.0), dict(backend="gl"),
                dict(fast_variant="x")):
        with pytest.raises(ValueError):
            render.PanoramaConfig(**bad)
    scenes, _, _, poses = world
    with pytest.raises(ValueError, match="needs model"):
        render.render_panorama(scenes[0], poses[0], render.PanoramaConfig(height=4, width=8, backend="mjx"))
    assert render.default_config() == render.PanoramaConfig()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("memonav_jax.env.scenes") is None,
                    reason="memonav_jax.env.scenes (procedural houses) is not written yet")
def test_fast_matches_mjx_on_generated_houses(template):
    from memonav_jax.env import scenes as houses

    rng = np.random.default_rng(2)
    generated = [houses.generate_scene(sid, NUM_BOXES) for sid in (3, 11)]
    bank = jax.tree_util.tree_map(jnp.asarray, stack_scenes(generated))
    index = jnp.repeat(jnp.arange(2), 4)
    poses = jnp.asarray(np.concatenate([random_free_poses(s, 4, rng) for s in generated]))
    dist_f, geom_f = batched_fast(SMALL)(bank, index, poses)
    models = jax.tree_util.tree_map(lambda x: x[index], mjx_model.batched_scene_model(template[1], bank))
    dist_m, geom_m = jax.jit(jax.vmap(lambda m, p: render.hit_mjx(m, p, SMALL)))(models, poses)
    agree = (geom_f == geom_m) & (np.abs(np.minimum(dist_f, 1e3) - np.minimum(dist_m, 1e3)) < 0.01)
    assert float(np.mean(agree)) >= 0.995


def load_bench():
    from tools import bench_env

    return bench_env


@pytest.mark.slow
def test_bench_env_smoke(capsys, monkeypatch):
    bench = load_bench()
    assert callable(bench.make_move(3))
    # the physics compile costs ~1 min on 2 CPU cores; motion has its own tests, so step kinematically here
    kinematic = lambda substeps: lambda model, pose, action, key: pose + 0.01 * action  # noqa: E731
    monkeypatch.setattr(bench, "make_move", kinematic)
    bench.main(["--batch", "4", "--height", "4", "--width", "16", "--steps", "1", "--boxes", "8", "--repeats", "1",
                "--backends", "naive_baseline,fast,mjx"])  # full_env compiles the real physics: see test_navenv
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [line["backend"] for line in lines] == ["naive_baseline", "fast", "mjx"]
    for line in lines:
        assert {"backend", "batch", "height", "width", "boxes", "env_steps_per_s", "ratio"} <= set(line)
        assert line["env_steps_per_s"] > 0 and line["batch"] == 4 and line["boxes"] == 8
    assert lines[0]["ratio"] == 1.0
    assert lines[1]["ratio"] == pytest.approx(lines[1]["env_steps_per_s"] / lines[0]["env_steps_per_s"])


def test_bench_env_help(capsys):
    with pytest.raises(SystemExit):
        load_bench().main(["--help"])
    assert "--batch" in capsys.readouterr().out
