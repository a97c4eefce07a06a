"""Discrete actions through MJX physics (`memonav_jax.env.motion`).

Compiling vmapped physics dominates the cost on CPU, so one jitted scan of N_ENVS × N_STEPS
is compiled once and shared by the random-room invariants and by a batch of scripted scenarios
(head-on wall, 45° slide, low box, wedges, free space, turns, STOP).  Two more compiles cross-
check the nearest-box culling against all boxes, one covers the noisy actions.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.env import mjx_model, motion
from memonav_jax.env.scenes.occupancy import AGENT_RADIUS
from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, GRID_CELL, stack_scenes
from memonav_jax.env.scenes.simple import box_room

NUM_BOXES = 12  # floor, ceiling, 4 walls, up to 6 obstacles
N_ENVS, N_STEPS = 100, 100
CFG = motion.default_config()
SKIN = motion.contact_skin(CFG)
TOUCHING = SKIN + 0.005  # capsule-to-box distance below which the agent is held by a contact
ALLOWED_PENETRATION = 0.02
DEVICE = jax.devices()[0]


def on_device(tree):
    """Commits arrays to the device so repeated calls hit one compiled executable."""
    return jax.device_put(tree, DEVICE)


def rollout_fn(model, poses, actions, keys, cfg):
    """(T, N, 3) poses after each of T actions (T, N) from poses (N, 3); keys (T, N)."""

    def step(current, inputs):
        action, key = inputs
        new = motion.move_batch(model, current, action, key, cfg)
        return new, new

    return jax.lax.scan(step, poses, (actions, keys))[1]


rollout = jax.jit(rollout_fn, static_argnums=4)
batched_penetration = jax.jit(jax.vmap(jax.vmap(motion.penetration, in_axes=(None, 0)), in_axes=(0, 1), out_axes=1))


@pytest.fixture(scope="module")
def template():
    return mjx_model.put_template(NUM_BOXES)[1]


def run(template, scenes, poses, actions, seed=0, cfg=CFG):
    """Rolls out `actions` (T, N) from `poses` (N, 3) in `scenes` (N of them): (T+1, N, 3) poses."""
    bank = stack_scenes(scenes)
    model = mjx_model.batched_scene_model(template, bank)
    keys = jax.random.split(jax.random.key(seed), actions.shape).reshape(actions.shape)
    start = jnp.asarray(poses, jnp.float32)
    traj = rollout(*on_device((model, start, jnp.asarray(actions, jnp.int32), keys)), cfg)
    return bank, np.concatenate([np.asarray(start)[None], np.asarray(traj)])


# ---------------------------------------------------------------- random rooms: invariants

def random_room(rng, scene_id):
    extent = rng.uniform(3.0, 6.0, size=2)
    obstacles = []
    for _ in range(rng.integers(2, NUM_BOXES - FIRST_OBJECT_SLOT - 4 + 1)):
        thin = rng.random() < 0.3
        hx = 0.02 if thin else rng.uniform(0.1, 0.6)
        obstacles.append((rng.uniform(0.5, extent[0] - 0.5), rng.uniform(0.5, extent[1] - 0.5), hx,
                          rng.uniform(0.05, 0.8), rng.choice([0.05, 0.3, 0.8, 2.0]), rng.uniform(-np.pi, np.pi)))
    return box_room(extent, obstacles, num_boxes=NUM_BOXES, scene_id=scene_id)


def random_start(rng, scene):
    cells = np.argwhere(np.asarray(scene.free))
    i, j = cells[rng.integers(len(cells))]
    return [(i + 0.5) * GRID_CELL, (j + 0.5) * GRID_CELL, rng.uniform(-np.pi, np.pi)]


@pytest.fixture(scope="module")
def random_rollout(template):
    rng = np.random.default_rng(7)
    scenes = [random_room(rng, k) for k in range(N_ENVS)]
    poses = np.array([random_start(rng, s) for s in scenes], np.float32)
    actions = rng.choice(motion.NUM_ACTIONS, size=(N_STEPS, N_ENVS), p=[0.05, 0.65, 0.15, 0.15])
    bank, traj = run(template, scenes, poses, actions, seed=1)
    depth = np.asarray(batched_penetration(bank, jnp.asarray(traj)))
    return bank, traj, actions, depth, (scenes, poses)


@pytest.mark.slow
def test_random_actions_never_penetrate_or_leave_the_house(random_rollout):
    bank, traj, _, depth, _ = random_rollout
    assert np.isfinite(traj).all()
    assert depth.shape == (N_STEPS + 1, N_ENVS)
    assert depth.min() > -ALLOWED_PENETRATION, f"deepest penetration {depth.min():.4f} m"
    extent = np.asarray(bank.extent)[None]
    assert (traj[..., :2] >= 0).all() and (traj[..., :2] <= extent).all()
    assert (depth < TOUCHING).mean() > 0.05, "too few contacts: the test would not exercise the walls"


@pytest.mark.slow
def test_random_actions_move_as_commanded(random_rollout):
    _, traj, actions, depth, _ = random_rollout
    step = np.linalg.norm(np.diff(traj[..., :2], axis=0), axis=-1)
    turn = np.angle(np.exp(1j * np.diff(traj[..., 2], axis=0)))
    forward = actions == motion.FORWARD
    assert (step[~forward] == 0).all()
    assert (step[forward] <= CFG.forward_m + 1e-4).all()
    clear = forward & (depth[:-1] > SKIN + CFG.forward_m)  # nothing within reach of the skin
    assert clear.sum() > 200
    np.testing.assert_allclose(step[clear], CFG.forward_m, atol=1e-3)
    expected_turn = np.deg2rad(CFG.turn_deg) * ((actions == motion.TURN_LEFT) * 1.0 - (actions == motion.TURN_RIGHT))
    np.testing.assert_allclose(turn, expected_turn, atol=1e-5)
    assert (np.abs(traj[..., 2]) <= np.pi + 1e-6).all()


@pytest.mark.slow
def test_nearest_boxes_physics_equals_all_boxes(template, random_rollout):
    """One forward move from N_ENVS recorded states in contact, culled (default) vs all boxes."""
    assert CFG.nearest_boxes is not None and CFG.nearest_boxes < NUM_BOXES - FIRST_OBJECT_SLOT
    bank, traj, actions, depth, _ = random_rollout
    steps, envs = np.nonzero(depth[:-1] < TOUCHING)
    pick = np.random.default_rng(2).choice(len(steps), N_ENVS, replace=False)
    steps, envs = steps[pick], envs[pick]
    model = mjx_model.batched_scene_model(template, jax.tree_util.tree_map(lambda a: a[envs], bank))
    inputs = on_device((model, jnp.asarray(traj[steps, envs]), jnp.full((N_ENVS,), motion.FORWARD, jnp.int32),
                        jax.random.split(jax.random.key(0), N_ENVS)))
    move = jax.jit(motion.move_batch, static_argnums=4)
    culled = np.asarray(move(*inputs, CFG))
    every_box = np.asarray(move(*inputs, dataclasses.replace(CFG, nearest_boxes=None)))
    np.testing.assert_allclose(culled, every_box, atol=1e-4)  # float32 solves of stiff contacts
    assert np.abs(culled - traj[steps, envs]).max() > 0.01, "the sampled moves went nowhere"


# ---------------------------------------------------------------- scripted scenarios

ROOM = (4.0, 4.0)
HEAD_ON, SLIDE, STOPPING, LEFT, RIGHT, LOW_BOX = range(6)
WEDGE_DEG = (3.0, 8.0, 20.0, 45.0)
WEDGES = slice(6, 6 + len(WEDGE_DEG))
FREE_SPACE = slice(WEDGES.stop, N_ENVS)  # one forward step from the centre of an empty room, then turns
LOW_BOX_ROOM = [(2.0, 2.0, 0.4, 0.4, 0.05, 0.3)]  # a 5 cm high yawed box (corner case of MJX's collider)
WEDGE_START_CLEARANCE = 0.3  # metres from the start (on the bisector) to either side of a wedge


def wedge_room(angle_deg):
    """A room whose bottom wall and a long thin box yawed by `angle_deg` meet at (0.5, 0): a wedge
    opening towards +x; returns the scene and a start pose on its bisector, heading to the apex."""
    theta = np.deg2rad(angle_deg)
    reach = WEDGE_START_CLEARANCE / np.sin(theta / 2)  # apex to start
    half = np.array([(reach + 1.0) / 2, 0.05])
    direction, normal = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    center = np.array([0.5, -0.01]) + half[0] * direction + half[1] * normal
    extent = (max(4.0, 1.0 + 2 * half[0] * np.cos(theta)), 4.0)
    scene = box_room(extent, [(center[0], center[1], half[0], half[1], 2.0, theta)], num_boxes=NUM_BOXES)
    start = np.array([0.5, 0.0]) + reach * np.array([np.cos(theta / 2), np.sin(theta / 2)])
    return scene, [start[0], start[1], theta / 2 - np.pi]


@pytest.fixture(scope="module")
def scripted_rollout(template):
    rng = np.random.default_rng(3)
    scenes = [box_room(ROOM, LOW_BOX_ROOM if k == LOW_BOX else (), num_boxes=NUM_BOXES) for k in range(N_ENVS)]
    poses = np.zeros((N_ENVS, 3), np.float32)
    for env, angle in zip(range(WEDGES.start, WEDGES.stop), WEDGE_DEG):
        scenes[env], poses[env] = wedge_room(angle)
    actions = np.full((N_STEPS, N_ENVS), motion.FORWARD)
    poses[HEAD_ON] = [2.0, 1.03, -np.pi / 2]
    poses[SLIDE] = [0.6, 1.0, -np.pi / 4]
    poses[STOPPING] = [1.0, 3.0, 0.3]
    actions[:, STOPPING] = motion.STOP
    poses[LEFT] = [2.0, 2.0, 3.0]
    actions[:, LEFT] = motion.TURN_LEFT
    poses[RIGHT] = [2.0, 2.0, -3.0]
    actions[:, RIGHT] = motion.TURN_RIGHT
    poses[LOW_BOX] = [1.05, 1.3, np.pi / 4]
    free = N_ENVS - FREE_SPACE.start
    poses[FREE_SPACE] = np.stack([np.full(free, 2.0), np.full(free, 2.0), rng.uniform(-np.pi, np.pi, free)], axis=-1)
    actions[1:, FREE_SPACE] = motion.TURN_LEFT
    return run(template, scenes, poses, actions)


@pytest.mark.slow
def test_head_on_wall_stops_the_agent(scripted_rollout):
    bank, traj = scripted_rollout
    y = traj[:, HEAD_ON, 1]
    np.testing.assert_allclose(np.diff(y[:4]), -0.25, atol=1e-3)  # 0.85 m of free space first
    touching = y - AGENT_RADIUS < TOUCHING
    assert touching[4:].all(), f"the agent did not reach the wall: y = {y[:6]}"
    assert np.abs(np.diff(y[4:])).max() < 0.02
    assert np.abs(np.diff(traj[4:, HEAD_ON, 0])).max() < 1e-3
    assert y.min() - AGENT_RADIUS > -ALLOWED_PENETRATION


@pytest.mark.slow
def test_walking_into_a_wall_at_45_degrees_slides_along_it(scripted_rollout):
    _, traj = scripted_rollout
    x, y = traj[:, SLIDE, 0], traj[:, SLIDE, 1]
    along_wall = (y[:-1] - AGENT_RADIUS < TOUCHING) & (x[1:] < ROOM[0] - AGENT_RADIUS - 0.2)
    assert along_wall.sum() >= 5, "the scenario never slid along the wall"
    slide = np.diff(x)[along_wall]
    assert (slide > 0.8 * CFG.forward_m * np.cos(np.pi / 4)).all(), slide
    assert (y - AGENT_RADIUS > -ALLOWED_PENETRATION).all()
    assert (ROOM[0] - x - AGENT_RADIUS > -ALLOWED_PENETRATION).all()


@pytest.mark.slow
def test_low_box_corner_is_not_walked_through(scripted_rollout):
    bank, traj = scripted_rollout
    low_box_scene = jax.tree_util.tree_map(lambda a: a[LOW_BOX], bank)
    depth = np.asarray(jax.vmap(motion.penetration, in_axes=(None, 0))(low_box_scene, jnp.asarray(traj[:, LOW_BOX])))
    assert depth.min() > -ALLOWED_PENETRATION
    assert (depth < TOUCHING).any(), "the scenario never touched the low box"


@pytest.mark.slow
def test_pushing_into_a_wedge_does_not_creep_in(scripted_rollout):
    bank, traj = scripted_rollout
    depth = np.asarray(batched_penetration(bank, jnp.asarray(traj)))[:, WEDGES]
    assert (depth[0] > 0).all()
    assert depth.min() > -ALLOWED_PENETRATION, depth.min(axis=0)
    assert (depth[-1] < TOUCHING).all(), "the agents never reached the wedge's narrow end"
    progress = traj[0, WEDGES, 0] - traj[-1, WEDGES, 0]
    assert (progress > 0.05).all()


@pytest.mark.slow
def test_free_space_forward_is_exact(scripted_rollout):
    _, traj = scripted_rollout
    start, after = traj[0, FREE_SPACE], traj[1, FREE_SPACE]
    expected = start[:, :2] + CFG.forward_m * np.stack([np.cos(start[:, 2]), np.sin(start[:, 2])], -1)
    np.testing.assert_allclose(after[:, :2], expected, atol=1e-3)
    np.testing.assert_array_equal(after[:, 2], start[:, 2])


@pytest.mark.slow
def test_turns_are_exact_and_wrapped(scripted_rollout):
    _, traj = scripted_rollout
    k = np.arange(N_STEPS + 1)
    step = np.deg2rad(CFG.turn_deg)
    for env, sign in ((LEFT, 1.0), (RIGHT, -1.0)):
        expected = np.angle(np.exp(1j * (traj[0, env, 2] + sign * step * k)))
        np.testing.assert_allclose(np.angle(np.exp(1j * (traj[:, env, 2] - expected))), 0.0, atol=1e-4)
        np.testing.assert_array_equal(traj[:, env, :2], np.broadcast_to(traj[0, env, :2], (N_STEPS + 1, 2)))
    assert (traj[..., 2] > -np.pi).all() and (traj[..., 2] <= np.pi).all()


@pytest.mark.slow
def test_stop_keeps_the_pose(scripted_rollout):
    _, traj = scripted_rollout
    np.testing.assert_array_equal(traj[:, STOPPING], np.broadcast_to(traj[0, STOPPING], (N_STEPS + 1, 3)))


# ---------------------------------------------------------------- noise

@pytest.mark.slow
def test_noisy_actions_match_the_configured_statistics(template):
    cfg = dataclasses.replace(CFG, noise=True)
    n = 600
    actions = np.repeat([motion.FORWARD, motion.TURN_LEFT, motion.TURN_RIGHT], n)
    start = jnp.tile(jnp.array([3.0, 3.0, 0.7], jnp.float32), (3 * n, 1))
    model = mjx_model.scene_model(template, box_room((6.0, 6.0), num_boxes=NUM_BOXES))
    keys = jax.random.split(jax.random.key(11), 3 * n)
    move = jax.jit(motion.move_batch, static_argnums=4)
    after = np.asarray(move(*on_device((model, start, jnp.asarray(actions, jnp.int32), keys)), cfg))
    rel = after[:, :2] - np.asarray(start[:, :2])
    yaw = np.asarray(start[0, 2])
    ahead = rel[:, 0] * np.cos(yaw) + rel[:, 1] * np.sin(yaw)
    left = -rel[:, 0] * np.sin(yaw) + rel[:, 1] * np.cos(yaw)
    turn = np.rad2deg(after[:, 2] - yaw)
    fwd, lft, rgt = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
    checks = [
        (ahead[fwd], cfg.noise_forward_mean_m, cfg.noise_forward_std_m),
        (left[fwd], cfg.noise_lateral_mean_m, cfg.noise_lateral_std_m),
        (turn[lft], cfg.noise_left_mean_deg, cfg.noise_left_std_deg),
        (-turn[rgt], cfg.noise_right_mean_deg, cfg.noise_right_std_deg),
    ]
    for samples, mean, std in checks:
        assert samples.mean() == pytest.approx(mean, abs=4 * std / np.sqrt(n))
        assert samples.std() == pytest.approx(std, rel=0.15)
    assert (np.abs(rel[n:]) == 0).all() and (np.abs(turn[fwd]) == 0).all()


def test_action_delta_without_noise_and_invalid_actions():
    delta = jax.vmap(motion.action_delta, in_axes=(0, None, None))(
        jnp.array([0, 1, 2, 3, -1, 4]), jax.random.key(0), CFG)
    turn = np.deg2rad(CFG.turn_deg)
    expected = [[0, 0, 0], [CFG.forward_m, 0, 0], [0, 0, turn], [0, 0, -turn], [0, 0, 0], [0, 0, 0]]
    np.testing.assert_allclose(np.asarray(delta), expected, atol=1e-7)


def test_wrap_angle_range():
    angles = jnp.array([np.pi, -np.pi, 3 * np.pi, 0.0, -0.1, 7.0, -7.0])
    wrapped = np.asarray(motion.wrap_angle(angles))
    assert (wrapped > -np.pi).all() and (wrapped <= np.pi + 1e-6).all()
    np.testing.assert_allclose(np.cos(wrapped), np.cos(np.asarray(angles)), atol=1e-5)
    np.testing.assert_allclose(wrapped[[0, 1, 3, 4]], [np.pi, np.pi, 0.0, -0.1], atol=1e-6)


# ---------------------------------------------------------------- penetration helper

def reference_penetration(scene, xy):
    """Brute force: distance to each blocking footprint polygon's edges, signed by containment."""
    best = np.inf
    for k in range(FIRST_OBJECT_SLOT, scene.num_boxes):
        bottom = scene.box_center[k, 2] - scene.box_half[k, 2]
        top = scene.box_center[k, 2] + scene.box_half[k, 2]
        if not scene.box_valid[k] or top <= 0 or bottom >= 0.88:
            continue
        c, s = np.cos(scene.box_yaw[k]), np.sin(scene.box_yaw[k])
        hx, hy = scene.box_half[k, :2]
        corners = [scene.box_center[k, :2] + np.array([c * u - s * v, s * u + c * v])
                   for u, v in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
        edges = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
        dist = min(np.linalg.norm(xy - (a + np.clip(np.dot(xy - a, b - a) / np.dot(b - a, b - a), 0, 1) * (b - a)))
                   for a, b in edges)
        inside = all((b - a)[0] * (xy - a)[1] - (b - a)[1] * (xy - a)[0] >= 0 for a, b in edges)
        best = min(best, -dist if inside else dist)
    return best - AGENT_RADIUS


def test_penetration_matches_brute_force():
    rng = np.random.default_rng(5)
    scene = random_room(rng, 0)
    lo, hi = -0.5, np.asarray(scene.extent) + 0.5
    points = np.column_stack([rng.uniform(lo, hi[0], 300), rng.uniform(lo, hi[1], 300),
                              rng.uniform(-np.pi, np.pi, 300)]).astype(np.float32)
    got = np.asarray(jax.vmap(motion.penetration, in_axes=(None, 0))(scene, jnp.asarray(points)))
    want = np.array([reference_penetration(scene, p[:2].astype(np.float64)) for p in points])
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert (want < 0).any() and (want > 0).any()


def test_penetration_agrees_with_the_occupancy_grid():
    rng = np.random.default_rng(6)
    scene = random_room(rng, 0)
    cells = np.argwhere(np.asarray(scene.free))
    centres = np.column_stack([(cells + 0.5) * GRID_CELL, np.zeros(len(cells))]).astype(np.float32)
    depth = np.asarray(jax.vmap(motion.penetration, in_axes=(None, 0))(scene, jnp.asarray(centres)))
    assert depth.min() >= -1e-5


# ---------------------------------------------------------------- validation

@pytest.mark.parametrize("changes, message", [
    (dict(substeps=0), "substeps"),
    (dict(turn_deg=0.0), "turn_deg"),
    (dict(forward_m=-0.1), "forward_m"),
    (dict(contact_impedance=1.0), "contact_impedance"),
    (dict(noise_left_std_deg=-1.0), "noise_left_std_deg"),
    (dict(contact_restoring=1.5), "contact_restoring"),
    (dict(contact_leak=1.0), "contact_leak"),
    (dict(nearest_boxes=0), "nearest_boxes"),
])
def test_config_validation(changes, message):
    with pytest.raises(ValueError, match=message):
        motion.MotionConfig(**changes)


def test_move_rejects_batched_pose(template):
    model = mjx_model.scene_model(template, box_room(ROOM, num_boxes=NUM_BOXES))
    with pytest.raises(ValueError, match="move_batch"):
        motion.move(model, jnp.zeros((2, 3)), jnp.int32(1), jax.random.key(0))


def test_a_non_finite_physics_result_leaves_the_agent_in_place(template, monkeypatch):
    model = mjx_model.scene_model(template, box_room(ROOM, num_boxes=NUM_BOXES))
    monkeypatch.setattr(motion, "translate", lambda *args: jnp.full((2,), jnp.nan))
    pose = jnp.array([1.0, 1.5, 0.3], jnp.float32)
    moved = motion.move(model, pose, jnp.int32(motion.FORWARD), jax.random.key(0), CFG)
    np.testing.assert_allclose(np.asarray(moved), np.asarray(pose), atol=1e-6)
