"""One notion of passable: the occupancy grid, the episode sampler and the expert agree with the physics.

* Doorways 0.40–0.60 m wide in 1 cm steps: the grid joins the two sides of the wall iff a
  head-on forward walk crosses the doorway from every start phase (the walk's substeps land at
  different places relative to the jambs).
* An L-corridor with a rotated table and generated houses: the shortest-path expert, acting
  through the physics, reaches the goal of ≥ 99 % of sampled 1-goal episodes.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from memonav_jax.env import episodes, geodesic, mjx_model, motion
from memonav_jax.env.scenes import occupancy, procedural
from memonav_jax.env.scenes.scene import GRID_CELL, stack_scenes
from memonav_jax.env.scenes.simple import box_room

SUCCESS_DISTANCE = 1.0  # metres: the task's success radius (EnvConfig.success_distance)
DOOR_WIDTHS = np.round(np.arange(0.40, 0.605, 0.01), 2)
DOOR_PHASES = np.linspace(0.0, motion.default_config().forward_m, 6, endpoint=False)
DOOR_Y = 1.55  # a row of cell centres, so the grid sees the doorway symmetrically
WALL_X, WALL_HALF = 2.0, 0.05
DOOR_STEPS = 14


def doorway_room(width: float, num_boxes: int = 10):
    """A 4 × 3 m room split by a wall at x = 2 with a doorway of `width` centred on y = DOOR_Y."""
    low, high = DOOR_Y - width / 2, DOOR_Y + width / 2
    wall = [(WALL_X, low / 2, WALL_HALF, low / 2, 2.0, 0.0),
            (WALL_X, (high + 3.0) / 2, WALL_HALF, (3.0 - high) / 2, 2.0, 0.0)]
    return box_room((4.0, 3.0), wall, num_boxes=num_boxes)


def grid_joins(scene, a, b) -> bool:
    """Whether points a and b (metres) lie in one connected unblocked component of the grid."""
    blocked = occupancy.blocked_cells(scene.box_center, scene.box_half, scene.box_yaw, scene.box_valid, scene.extent)
    labels, _ = ndimage.label(~blocked)
    ca, cb = occupancy.cell_of(np.array(a)), occupancy.cell_of(np.array(b))
    return bool(labels[tuple(ca)] != 0 and labels[tuple(ca)] == labels[tuple(cb)])


@jax.jit
def forward_walk(model, poses):
    """(N, 3) poses after DOOR_STEPS forward actions from poses (N, 3) in a batched model."""
    actions = jnp.full(poses.shape[0], motion.FORWARD, jnp.int32)
    keys = jax.random.split(jax.random.key(0), poses.shape[0])

    def step(current, _):
        return motion.move_batch(model, current, actions, keys, motion.default_config()), None

    return jax.lax.scan(step, poses, None, length=DOOR_STEPS)[0]


@pytest.mark.slow
def test_grid_calls_a_doorway_passable_iff_a_forward_walk_crosses_it():
    rooms = [doorway_room(w) for w in DOOR_WIDTHS]
    bank = stack_scenes([room for room in rooms for _ in DOOR_PHASES])
    poses = np.array([[0.6 + phase, DOOR_Y, 0.0] for _ in rooms for phase in DOOR_PHASES], np.float32)
    model = mjx_model.batched_scene_model(mjx_model.put_template(10)[1], bank)
    final_x = np.asarray(forward_walk(model, jnp.asarray(poses)))[:, 0].reshape(len(rooms), len(DOOR_PHASES))
    crossed = (final_x > WALL_X + WALL_HALF + occupancy.AGENT_RADIUS).all(axis=1)
    on_grid = np.array([grid_joins(room, (1.0, DOOR_Y), (3.0, DOOR_Y)) for room in rooms])
    disagree = [(float(w), bool(g), bool(c)) for w, g, c in zip(DOOR_WIDTHS, on_grid, crossed) if g != c]
    assert not disagree, f"(width, grid passable, walk crossed) where they differ: {disagree}"
    assert on_grid.any() and not on_grid.all(), "the widths must straddle the threshold"


# ------------------------------------------------------------------ the expert through the physics

def expert_success(bank, pool, max_steps: int) -> np.ndarray:
    """(P,) bool: the expert, acting through `motion.move`, stops within SUCCESS_DISTANCE of goal 0."""
    template = mjx_model.put_template(int(bank.box_valid.shape[-1]))[1]
    bank = jax.tree_util.tree_map(jnp.asarray, bank)
    return np.asarray(_expert_rollout(template, bank, pool.scene_index, pool.start, pool.fields[:, 0], max_steps))


@functools.partial(jax.jit, static_argnames="max_steps")
def _expert_rollout(template, bank, scene_index, start, fields, max_steps: int):
    scenes = jax.tree_util.tree_map(lambda x: x[scene_index], bank)
    models = mjx_model.batched_scene_model(template, scenes)
    cfg = motion.default_config()

    def one(model, pose, field):
        field = field.astype(jnp.float32)

        def step(carry, _):
            pose, stopped = carry
            action = geodesic.expert_action(field, pose)
            moved = motion.move(model, pose, action, jax.random.key(0), cfg)
            return (jnp.where(stopped, pose, moved), stopped | (action == motion.STOP)), None

        (pose, stopped), _ = jax.lax.scan(step, (pose, jnp.bool_(False)), None, length=max_steps)
        return stopped & (geodesic.distance_at(field, pose[:2]) < SUCCESS_DISTANCE)

    return jax.vmap(one)(models, start, fields)


def l_corridor():
    """A 6 × 6 m room filled but for an L-shaped corridor 1.2 m wide, a table yawed 35° at its bend."""
    fill = (3.6, 3.6, 2.4, 2.4, 2.0, 0.0)  # the block the L bends around: x, y in 1.2..6
    table = (0.75, 0.85, 0.35, 0.2, 0.75, np.radians(35.0))
    return box_room((6.0, 6.0), [fill, table], num_boxes=8, scene_id=0)


@pytest.mark.slow
def test_expert_reaches_sampled_goals_in_an_l_corridor_with_a_rotated_table():
    scene = l_corridor()
    bank = stack_scenes([scene])
    _, pool = episodes.sample_pool(bank, "1goal_medium", 200, seed=3)
    reached = expert_success(bank, pool, max_steps=120)
    assert reached.mean() >= 0.99, f"the expert reached {reached.mean():.1%} of the goals"


@pytest.mark.slow
def test_expert_reaches_sampled_goals_in_generated_houses():
    bank = procedural.generate_bank(procedural.scene_ids("val", 10), num_boxes=64)
    _, pool = episodes.sample_pool(bank, "1goal_random", 500, seed=5)
    reached = expert_success(bank, pool, max_steps=160)
    assert reached.mean() >= 0.99, f"the expert reached {reached.mean():.1%} of {len(reached)} goals"


def test_free_cells_clear_the_collision_sphere_less_the_squeeze():
    sphere = occupancy.AGENT_RADIUS + motion.contact_skin(motion.default_config())
    assert occupancy.NAVIGATION_RADIUS == pytest.approx(sphere - occupancy.WEDGE_SQUEEZE)
    room = doorway_room(0.6)
    free = np.argwhere(room.free)
    xy = (free + 0.5) * GRID_CELL
    clearance = np.array([float(motion.penetration(room, jnp.array([x, y, 0.0]))) for x, y in xy[::37]])
    assert clearance.min() + occupancy.AGENT_RADIUS >= occupancy.NAVIGATION_RADIUS - 1e-5
