"""Geodesic fields (JAX vs scipy vs a plain Dijkstra), `distance_at`, and the shortest-path expert."""

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from memonav_jax.env import episodes, geodesic
from memonav_jax.env.geodesic import FORWARD, LEFT, RIGHT, STOP, ExpertConfig
from memonav_jax.env.scenes.scene import GRID_CELL, stack_scenes
from memonav_jax.env.scenes.simple import box_room

distance_fields_jit = jax.jit(geodesic.distance_fields)


def plain_dijkstra(free: np.ndarray, goal) -> np.ndarray:
    """Textbook Dijkstra on the 8-connected grid, no corner cutting; metres, inf blocked."""
    g0, g1 = free.shape
    dist = np.full(free.shape, np.inf)
    if not (0 <= goal[0] < g0 and 0 <= goal[1] < g1) or not free[goal[0], goal[1]]:
        return dist
    dist[goal[0], goal[1]] = 0.0
    heap = [(0.0, goal[0], goal[1])]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di, dj) == (0, 0) or not (0 <= a < g0 and 0 <= b < g1) or not free[a, b]:
                    continue
                if di and dj and not (free[i + di, j] and free[i, j + dj]):
                    continue
                nd = d + GRID_CELL * (math.sqrt(2.0) if di and dj else 1.0)
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    heapq.heappush(heap, (nd, a, b))
    return dist


def assert_fields_equal(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))
    finite = np.isfinite(a)
    np.testing.assert_allclose(a[finite], b[finite], atol=1e-4)


@pytest.fixture(scope="module")
def random_grid():
    rng = np.random.default_rng(3)
    free = rng.random((14, 17)) > 0.3
    goals = np.concatenate([np.argwhere(free)[[0, 40, 90]], [[2, 2], [-1, 3], [14, 0]]]).astype(np.int32)
    free[2, 2] = False  # a blocked goal
    return free, goals


def test_distance_fields_match_plain_dijkstra(random_grid):
    free, goals = random_grid
    fields = distance_fields_jit(free, goals)
    assert fields.shape == (len(goals),) + free.shape and fields.dtype == jnp.float32
    for k, goal in enumerate(goals):
        assert_fields_equal(fields[k], plain_dijkstra(free, goal))
    assert np.all(np.isinf(np.asarray(fields[3:])))  # blocked and off-grid goals


def test_reference_matches_plain_dijkstra(random_grid):
    free, goals = random_grid
    fields = geodesic.distance_fields_reference(free, goals)
    for k, goal in enumerate(goals):
        assert_fields_equal(fields[k], plain_dijkstra(free, goal))


def test_diagonal_steps_never_cut_a_blocked_corner():
    free = np.array([[1, 1], [0, 1]], bool)
    expect = 2 * GRID_CELL  # around via (0, 1), not √2 · cell through the blocked corner
    for fields in (distance_fields_jit(free, np.array([[0, 0]])), geodesic.distance_fields_reference(free, [[0, 0]])):
        assert float(fields[0, 1, 1]) == pytest.approx(expect, abs=1e-6)
    open_grid = np.ones((2, 2), bool)
    assert float(distance_fields_jit(open_grid, np.array([[0, 0]]))[0, 1, 1]) == pytest.approx(math.sqrt(2) * GRID_CELL)
    checker = np.array([[1, 0], [0, 1]], bool)
    assert np.isinf(float(distance_fields_jit(checker, np.array([[0, 0]]))[0, 1, 1]))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 0.5))
def test_distance_fields_property_random_grids(seed, blocked_fraction):
    rng = np.random.default_rng(seed)
    free = rng.random((9, 9)) > blocked_fraction
    goals = rng.integers(0, 9, size=(2, 2)).astype(np.int32)
    assert_fields_equal(distance_fields_jit(free, goals), geodesic.distance_fields_reference(free, goals))


@pytest.fixture(scope="module")
def room():
    # the wall's faces (x = 2.92, 3.08) put points 0.16 m from them among four blocked cell centres
    obstacles = [(3.0, 2.0, 0.08, 2.0, 2.6, 0.0), (5.5, 3.0, 0.5, 0.3, 0.8, 0.7)]
    return box_room((8.0, 6.0), obstacles=obstacles, num_boxes=16, scene_id=5)


def test_full_size_scene_jax_matches_reference_and_vmaps(room):
    cells = np.argwhere(np.asarray(room.free))[[0, 1500, 3000]].astype(np.int32)
    ref = geodesic.distance_fields_reference(room.free, cells)
    assert_fields_equal(distance_fields_jit(room.free, cells), ref)
    bank_free = np.stack([np.asarray(room.free), np.asarray(room.free).T])
    batched = jax.jit(jax.vmap(geodesic.distance_fields))(bank_free, np.stack([cells[:1], cells[:1, ::-1]]))
    assert_fields_equal(batched[0, 0], ref[0])
    assert_fields_equal(batched[1, 0], ref[0].T)
    assert np.nanmax(np.where(np.isfinite(ref), ref, np.nan)) > 5.0  # the wall forces a detour


def test_distance_fields_rejects_bad_shapes():
    with pytest.raises(ValueError, match="goal_cells must have shape"):
        geodesic.distance_fields(np.ones((4, 4), bool), np.array([1, 2]))
    with pytest.raises(ValueError, match="free must be"):
        geodesic.distance_fields(np.ones((2, 4, 4), bool), np.array([[1, 2]]))


# -- distance_at --------------------------------------------------------------------------------
distance_at_jit = jax.jit(geodesic.distance_at)


def test_distance_at_cell_centres_and_bilinear():
    field = np.arange(16, dtype=np.float32).reshape(4, 4)
    for i, j in [(0, 0), (2, 1), (3, 3)]:
        xy = ((np.array([i, j]) + 0.5) * GRID_CELL).astype(np.float32)
        assert float(distance_at_jit(field, xy)) == pytest.approx(field[i, j], abs=1e-5)
    fx, fy = 0.3, 0.8  # between cells (1, 1), (2, 1), (1, 2), (2, 2)
    xy = np.array([(1.5 + fx) * GRID_CELL, (1.5 + fy) * GRID_CELL], np.float32)
    expect = (field[1, 1] * (1 - fx) * (1 - fy) + field[2, 1] * fx * (1 - fy) + field[1, 2] * (1 - fx) * fy
              + field[2, 2] * fx * fy)
    assert float(distance_at_jit(field, xy)) == pytest.approx(expect, abs=1e-4)
    assert float(distance_at_jit(field.astype(np.float16), xy)) == pytest.approx(expect, abs=1e-2)


def test_distance_at_skips_inf_corners_and_falls_back():
    field = np.full((5, 5), np.inf, np.float32)
    field[1, 1], field[2, 1] = 1.0, 2.0
    xy = np.array([(1.5 + 0.25) * GRID_CELL, (1.5 + 0.5) * GRID_CELL], np.float32)
    # corners (1,1) w=.375 and (2,1) w=.125 are finite; (1,2), (2,2) are inf and skipped
    assert float(distance_at_jit(field, xy)) == pytest.approx((1.0 * 0.375 + 2.0 * 0.125) / 0.5, abs=1e-5)
    # all four corners inf, a finite cell within one cell → its value
    field2 = np.full((6, 6), np.inf, np.float32)
    field2[1, 1] = 3.0
    xy2 = np.array([2.4, 2.6], np.float32) * GRID_CELL  # in cell (2, 2); corners (1..2, 2..3) are inf
    assert float(distance_at_jit(field2, xy2)) == pytest.approx(3.0)
    far = np.array([4.6, 4.6], np.float32) * GRID_CELL
    assert np.isinf(float(distance_at_jit(field2, far)))
    assert np.isinf(float(distance_at_jit(field2, np.array([-5.0, 1.0], np.float32))))


@pytest.mark.slow
def test_distance_at_stays_finite_near_walls(room):
    """The agent centre may stop about 0.19 m from an obstacle (free cells keep 0.269 m); 0.16 m here."""
    field = geodesic.distance_fields_reference(room.free, np.argwhere(np.asarray(room.free))[:1])[0]
    gap = 0.16  # agent centre to obstacle surface
    ys = np.linspace(0.3, 5.7, 30)
    outer = np.stack([np.full_like(ys, gap), ys], -1)  # outer wall x = 0
    wall_ys = np.linspace(0.3, 3.9, 15)  # interior wall x ∈ [2.92, 3.08], y ∈ [0, 4]
    inner = np.concatenate([np.stack([np.full_like(wall_ys, 2.92 - gap), wall_ys], -1),
                            np.stack([np.full_like(wall_ys, 3.08 + gap), wall_ys], -1)])
    corners = np.array([[gap, gap], [8.0 - gap, 6.0 - gap], [3.0, 4.0 + gap], [3.08 + gap * 0.7, 4.0 + gap * 0.7]])
    points = np.concatenate([outer, inner, corners]).astype(np.float32)
    values = jax.vmap(geodesic.distance_at, in_axes=(None, 0))(field, points)
    assert np.all(np.isfinite(np.asarray(values))), points[~np.isfinite(np.asarray(values))]


# -- the expert ---------------------------------------------------------------------------------
expert_jit = jax.jit(geodesic.expert_action, static_argnums=2)


@pytest.fixture(scope="module")
def open_field():
    free = np.asarray(box_room((6.0, 6.0), num_boxes=8).free)
    goal = (np.array([4.5, 4.5]) / GRID_CELL).astype(np.int32)
    return geodesic.distance_fields_reference(free, goal[None])[0]


def test_expert_stops_turns_and_goes_forward(open_field):
    cfg = ExpertConfig()
    goal = np.array([4.55, 4.55])
    assert int(expert_jit(open_field, np.array([4.3, 4.4, 2.0], np.float32), cfg)) == STOP
    toward = math.atan2(goal[1] - 1.0, goal[0] - 1.0)
    assert int(expert_jit(open_field, np.array([1.0, 1.0, toward], np.float32), cfg)) == FORWARD
    assert int(expert_jit(open_field, np.array([1.0, 1.0, toward - 0.8], np.float32), cfg)) == LEFT
    assert int(expert_jit(open_field, np.array([1.0, 1.0, toward + 0.8], np.float32), cfg)) == RIGHT


def test_best_heading_offset_points_at_the_goal_in_an_open_room(open_field):
    """The bearing label: from (1, 1) the path leaves straight toward the goal (4.5, 4.5), so the
    offset is that direction minus the yaw (within one heading bin, 5°), and its sign is the side
    the expert turns to."""
    cfg = ExpertConfig()
    toward = math.atan2(4.55 - 1.0, 4.55 - 1.0)
    offset = jax.jit(geodesic.best_heading_offset, static_argnums=2)
    for yaw, action in ((toward, FORWARD), (toward - 0.8, LEFT), (toward + 0.8, RIGHT), (toward + 3.0, RIGHT)):
        got = float(offset(open_field, np.array([1.0, 1.0, yaw], np.float32), cfg))
        want = (toward - yaw + math.pi) % (2 * math.pi) - math.pi
        assert abs(got - want) <= math.radians(5.0) + 1e-6, (yaw, got, want)
        assert int(expert_jit(open_field, np.array([1.0, 1.0, yaw], np.float32), cfg)) == action
        if action != FORWARD:
            assert (got > 0) == (action == LEFT)


def test_expert_turns_converge_without_oscillating(open_field):
    """At a fixed position, applying the expert's turns reaches FORWARD in at most 19 steps,
    whatever the start yaw, with exact 10° turns and with noisy 11.3° ones."""
    cfg = ExpertConfig()
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.5, 5.5, size=(24, 2)).astype(np.float32)
    yaw = rng.uniform(-math.pi, math.pi, size=24).astype(np.float32)
    xy = xy[np.linalg.norm(xy - 4.55, axis=1) > 1.0]
    yaw = yaw[: len(xy)]

    @jax.jit
    def turns_until_forward(xy, yaw, turn):
        def body(carry, _):
            yaw, done, count, switched, last = carry
            a = geodesic.expert_action(open_field, jnp.concatenate([xy, yaw[None]]), cfg)
            turning = (~done) & ((a == LEFT) | (a == RIGHT))
            switched = switched | (turning & (last != 0) & (a != last))
            yaw = yaw + jnp.where(turning, jnp.where(a == LEFT, turn, -turn), 0.0)
            return (yaw, done | (a == FORWARD), count + turning, switched, jnp.where(turning, a, last)), None
        init = (yaw, jnp.bool_(False), jnp.int32(0), jnp.bool_(False), jnp.int32(0))
        (_, done, count, switched, _), _ = jax.lax.scan(body, init, None, length=40)
        return done, count, switched

    for turn in (math.radians(10.0), math.radians(11.3)):
        done, count, switched = jax.vmap(turns_until_forward, in_axes=(0, 0, None))(xy, yaw, turn)
        assert np.all(np.asarray(done)) and np.all(np.asarray(count) <= 19)
        assert not np.any(np.asarray(switched))


def test_a_forward_tolerant_expert_turns_only_when_far_off_and_still_arrives(open_field):
    """forward_slack 0.1 m: 34° off the path the default expert turns and this one walks on; 74° off
    both turn; and it still stops within the success radius from every start in the open room."""
    tolerant = geodesic.expert_for(1.0, forward_slack=0.1)
    toward = math.atan2(4.55 - 1.0, 4.55 - 1.0)
    for off, default_action in ((0.6, RIGHT), (-0.6, LEFT)):
        pose = np.array([1.0, 1.0, toward + off], np.float32)
        assert int(expert_jit(open_field, pose, geodesic.expert_for(1.0))) == default_action
        assert int(expert_jit(open_field, pose, tolerant)) == FORWARD
    assert int(expert_jit(open_field, np.array([1.0, 1.0, toward + 1.3], np.float32), tolerant)) == RIGHT
    free = jnp.asarray(box_room((6.0, 6.0), num_boxes=8).free)
    starts = jnp.asarray([[1.0, 1.0, 0.0], [0.8, 4.0, -1.5], [4.0, 0.8, 3.0], [2.5, 2.0, 1.0]], jnp.float32)
    run = jax.jit(jax.vmap(run_expert_episode, in_axes=(None, None, 0, None)), static_argnums=3)
    stopped, stop_distance = run(jnp.asarray(open_field), free, starts, tolerant)
    assert np.all(np.asarray(stopped)) and np.all(np.asarray(stop_distance) < 1.0)


def test_expert_config_validation():
    with pytest.raises(ValueError, match="num_headings"):
        ExpertConfig(num_headings=12)
    with pytest.raises(ValueError, match="heading_tolerance_deg"):
        ExpertConfig(heading_tolerance_deg=0.0)
    with pytest.raises(ValueError, match="stop_radius"):
        ExpertConfig(stop_radius=-1.0)
    with pytest.raises(ValueError, match="pose must have shape"):
        geodesic.expert_action(np.zeros((4, 4), np.float32), np.zeros(2, np.float32))


def expert_test_scenes():
    """Generated houses when `scenes` is available, else rooms with interior walls and furniture."""
    try:
        from memonav_jax.env.scenes.procedural import generate_scene, scene_ids
    except ImportError:
        return [cluttered_room(seed) for seed in range(4)]
    return [generate_scene(int(i)) for i in scene_ids("test", 4)]


def cluttered_room(seed: int):
    rng = np.random.default_rng(seed)
    obstacles = [(4.0, 2.0, 0.05, 2.0, 2.6, 0.0), (4.0, 7.0, 0.05, 2.0, 2.6, 0.0), (7.0, 4.5, 2.0, 0.05, 2.6, 0.0)]
    for _ in range(10):
        obstacles.append((rng.uniform(0.5, 9.5), rng.uniform(0.5, 8.5), rng.uniform(0.15, 0.5),
                          rng.uniform(0.15, 0.5), rng.uniform(0.4, 1.2), rng.uniform(0, math.pi)))
    return box_room((10.0, 9.0), obstacles=obstacles, scene_id=seed)


def kinematic_move(free, pose, action):
    """Stand-in for physics: 0.25 m forward if every point along the move lies in a free cell."""
    unit = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    points = pose[:2] + jnp.linspace(0.05, 0.25, 5)[:, None] * unit
    cells = jnp.floor(points / GRID_CELL).astype(jnp.int32)
    inside = jnp.all((cells >= 0) & (cells < free.shape[0]), axis=-1)
    clear = jnp.all(inside & free[jnp.clip(cells[:, 0], 0, free.shape[0] - 1), jnp.clip(cells[:, 1], 0, free.shape[1] - 1)])
    turn = jnp.where(action == LEFT, 1.0, -1.0) * jnp.float32(math.radians(10.0))
    forward = jnp.where(clear, pose.at[:2].add(0.25 * unit), pose)
    return jnp.where(action == FORWARD, forward, jnp.where(action == STOP, pose, pose.at[2].add(turn)))


def run_expert_episode(field, free, start, cfg, max_steps=500):
    """(stopped, geodesic distance where it stopped) of the expert from `start`."""
    def body(carry, _):
        pose, stopped, stop_distance = carry
        action = jnp.where(stopped, STOP, geodesic.expert_action(field, pose, cfg))
        stops_now = (action == STOP) & ~stopped
        stop_distance = jnp.where(stops_now, geodesic.distance_at(field, pose[:2]), stop_distance)
        return (kinematic_move(free, pose, action), stopped | stops_now, stop_distance), None

    (_, stopped, stop_distance), _ = jax.lax.scan(body, (start, jnp.bool_(False), jnp.float32(jnp.inf)),
                                                  None, length=max_steps)
    return stopped, stop_distance


@pytest.mark.slow
def test_expert_reaches_hard_goals():
    """Noise off: STOP within 1 m geodesic in ≥ 99 % of 1-goal hard episodes within 500 steps."""
    scenes = expert_test_scenes()
    bank = stack_scenes(scenes)
    data = episodes.make_dataset(scenes, "1goal_hard", 48, seed=0)
    eps = [episodes.episode_from_json(r) for r in data["episodes"]]
    pool = episodes.build_pool(eps, {int(s.scene_id): i for i, s in enumerate(scenes)}, bank, 1)
    assert np.all((np.asarray(pool.leg_geodesic[:, 0]) >= 5.0) & (np.asarray(pool.leg_geodesic[:, 0]) <= 10.0))
    free = jnp.asarray(bank.free)[pool.scene_index]
    run = jax.jit(jax.vmap(run_expert_episode, in_axes=(0, 0, 0, None)), static_argnums=3)
    stopped, stop_distance = run(pool.fields[:, 0], free, pool.start, ExpertConfig())
    success = np.asarray(stopped) & (np.asarray(stop_distance) < 1.0)
    assert success.mean() >= 0.99, f"expert success {success.mean():.3f}; failed episodes {np.flatnonzero(~success)}"
