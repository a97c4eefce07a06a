"""Contract tests of the environment: retracing, determinism, rules, and a long random-policy run."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.env import episodes, motion, navenv, render, scenes
from memonav_jax.env.scenes.scene import scene_at, stack_scenes

PANO = render.PanoramaConfig(height=8, width=32)


@pytest.fixture(scope="module")
def world():
    env = navenv.NavEnv(navenv.EnvConfig(panorama=PANO), 64)
    bank = jax.tree_util.tree_map(jnp.asarray, stack_scenes([scenes.generate_scene(i, 64) for i in (90, 95)]))
    _, pool = episodes.sample_pool(bank, "2goal", 16, 0)
    return env, navenv.build_params(env, bank, pool)


@pytest.fixture(scope="module")
def batched(world):
    env, params = world
    reset = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))
    return reset, step


@pytest.fixture(scope="module")
def single(world):
    """One env's reset_to and step, jitted (op by op, each of their hundreds of ops compiles anew)."""
    env, _ = world
    return jax.jit(env.reset_to), jax.jit(env.step, static_argnames=("auto_reset", "render"))


@pytest.mark.slow
def test_step_is_traced_once(world, batched):
    env, params = world

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(p, s, a):
        return jax.vmap(env.step, in_axes=(None, 0, 0))(p, s, a)

    state = batched[0](params, jax.random.split(jax.random.PRNGKey(0), 4))
    for t in range(3):
        state = step(params, state, jnp.full((4,), 1 + t % 3, jnp.int32))
    chex.clear_trace_counter()


@pytest.mark.slow
def test_same_seed_same_trajectory(world, batched):
    env, params = world
    reset, step = batched

    def run(seed):
        key = jax.random.PRNGKey(seed)
        state = reset(params, jax.random.split(key, 4))
        for t in range(6):
            state = step(params, state, jax.random.randint(jax.random.fold_in(key, t), (4,), 0, 4))
        return jax.device_get((state.episode, state.obs))

    a, b, c = run(3), run(3), run(4)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0].pose, c[0].pose)


def test_observation_format(world, batched):
    _, params = world
    state = batched[0](params, jax.random.split(jax.random.PRNGKey(0), 2))
    obs = state.obs
    assert obs["rgb"].shape == (2, 8, 32, 3) and obs["rgb"].dtype == jnp.uint8
    assert obs["depth"].shape == (2, 8, 32, 1) and obs["goal_depth"].dtype == jnp.float32
    assert float(obs["depth"].min()) >= 0.0 and float(obs["depth"].max()) <= 1.0
    assert bool(state.info["episode_start"].all())


@functools.partial(jax.jit, static_argnums=0)
def stop_at(env, params, state, xy):
    """The env state moved to `xy` (teleport), then STOP."""
    moved = state.replace(episode=state.episode.replace(pose=state.episode.pose.at[:2].set(xy),
                                                        distance=env.distance(params, state.episode.episode,
                                                                              state.episode.goal_index, xy)))
    return env.step(params, moved, jnp.int32(navenv.STOP), auto_reset=False)


@pytest.mark.slow
def test_stop_at_each_goal_reaches_them_in_order(world, single):
    env, params = world
    state = single[0](params, jnp.int32(0), jax.random.PRNGKey(0))
    goals = params.pool.goals[0]
    first = stop_at(env, params, state, goals[0, :2])
    assert bool(first.info["goal_changed"]) and not bool(first.done)
    assert int(first.episode.goal_index) == 1
    assert float(first.reward) > 1.0  # 10 × leg SPL of a teleported (zero-length) leg
    second = stop_at(env, params, first, goals[1, :2])
    assert bool(second.done)
    assert float(second.info["episode/success"]) == 1.0 and float(second.info["episode/progress"]) == 1.0


@pytest.mark.slow
def test_stop_far_from_the_goal_ends_the_episode_as_a_failure(world, single):
    _, params = world
    reset_to, step = single
    state = reset_to(params, jnp.int32(1), jax.random.PRNGKey(0))
    out = step(params, state, jnp.int32(navenv.STOP), auto_reset=False)
    assert bool(out.done) and float(out.info["episode/success"]) == 0.0
    assert float(out.info["episode/progress"]) == 0.0


@pytest.mark.slow
def test_step_limit_ends_the_episode(world):
    env, params = world
    short = navenv.NavEnv(navenv.EnvConfig(panorama=PANO, max_steps=3), 64)
    step = jax.jit(short.step, static_argnames="auto_reset")  # one compile for the three steps
    state = jax.jit(short.reset_to)(params, jnp.int32(2), jax.random.PRNGKey(0))
    for _ in range(3):
        state = step(params, state, jnp.int32(navenv.LEFT), auto_reset=False)
    assert bool(state.done) and int(state.info["episode/steps"]) == 3


@pytest.mark.slow
def test_random_policy_100k_steps_stay_valid(world, batched):
    """≥ 100,000 random env-steps with auto-reset: no NaN, no penetration, finite distances."""
    env, params = world
    num_envs, chunk, chunks = 50, 250, 8

    def body(carry, key):
        state, worst = carry
        action = jax.random.randint(key, (num_envs,), 1, 4)  # no STOP: long episodes, many collisions
        state = jax.vmap(env.step, in_axes=(None, 0, 0))(params, state, action)
        scene = lambda e: scene_at(params.bank, params.pool.scene_index[e])  # noqa: E731
        pen = jax.vmap(lambda e, p: motion.penetration(scene(e), p))(state.episode.episode, state.episode.pose)
        finite = jnp.isfinite(state.info["distance"]).all() & jnp.isfinite(state.obs["depth"]).all()
        return (state, (jnp.minimum(worst[0], pen.min()), worst[1] & finite)), None

    run = jax.jit(lambda c, k: jax.lax.scan(body, c, jax.random.split(k, chunk))[0])
    state = batched[0](params, jax.random.split(jax.random.PRNGKey(1), num_envs))
    carry = (state, (jnp.float32(1.0), jnp.bool_(True)))
    for i in range(chunks):
        carry = run(carry, jax.random.PRNGKey(100 + i))
    worst_penetration, all_finite = carry[1]
    assert num_envs * chunk * chunks >= 100_000
    assert bool(all_finite)
    assert float(worst_penetration) > -0.02


def with_blocked_field(params, episode, goal_index):
    """`params` whose pool field for (episode, goal_index) is inf everywhere (a pocket the grid
    calls blocked, as physics can reach near furniture)."""
    fields = params.pool.fields.at[episode, goal_index].set(jnp.inf)
    return params.replace(pool=params.pool.replace(fields=fields))


def test_a_move_into_a_blocked_pocket_keeps_the_distance_and_pays_no_progress(world, single):
    env, params = world
    reset_to, step = single
    state = reset_to(params, jnp.int32(3), jax.random.PRNGKey(0))
    before = float(state.episode.distance)
    assert np.isfinite(before)
    out = step(with_blocked_field(params, 3, 0), state, jnp.int32(navenv.FORWARD), auto_reset=False, render=False)
    assert float(out.episode.distance) == pytest.approx(before)
    assert float(out.reward) == pytest.approx(env.config.slack_reward)
    assert int(out.episode.stuck) == 1


def test_the_distance_in_a_blocked_pocket_is_the_straight_line_to_the_goal(world):
    env, params = world
    xy = params.pool.start[4, :2] + jnp.array([0.3, -0.2])
    got = env.distance(with_blocked_field(params, 4, 1), jnp.int32(4), jnp.int32(1), xy)
    expected = jnp.linalg.norm(xy - params.pool.goals[4, 1, :2])
    assert np.isfinite(float(got)) and float(got) == pytest.approx(float(expected), rel=1e-6)


def test_the_env_expert_takes_its_forward_slack_from_the_config():
    env = navenv.NavEnv(navenv.EnvConfig(panorama=PANO, expert_forward_slack=0.1), 64)
    assert env.expert_config().forward_slack == 0.1 and env.expert_config().stop_radius == 0.8
    assert navenv.NavEnv(navenv.EnvConfig(panorama=PANO), 64).expert_config().forward_slack == 0.01
    with pytest.raises(ValueError, match="expert_forward_slack must lie in"):
        navenv.EnvConfig(expert_forward_slack=0.25)


def test_the_env_expert_takes_its_stop_margin_from_the_config():
    deep = navenv.NavEnv(navenv.EnvConfig(panorama=PANO, expert_stop_margin=0.5), 64)
    assert deep.expert_config().stop_radius == pytest.approx(0.5)
    assert navenv.NavEnv(navenv.EnvConfig(panorama=PANO), 64).expert_config().stop_radius == pytest.approx(0.8)
    assert navenv.NavEnv(navenv.EnvConfig(panorama=PANO, success_distance=1.5), 64).expert_config().stop_radius == \
        pytest.approx(1.3)
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="expert_stop_margin must lie in"):
            navenv.EnvConfig(expert_stop_margin=bad)
