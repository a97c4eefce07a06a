"""Rendering counts: the expert's scan renders nothing; a step without rendering changes nothing else."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import world
from memonav_jax.acting.actor import Actor
from memonav_jax.env import render
from tests.helpers import assert_trees_equal, tiny_config

ENVS, LENGTH = 3, 5


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config()
    env = world.make_env(cfg)
    params = world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind, 6, seed=3)
    actor = Actor(env, cfg.agent)
    hw = (cfg.env.panorama.height, cfg.env.panorama.width)
    loc_variables = jax.jit(actor.loc_net.init)(jax.random.PRNGKey(1), jnp.zeros((1, *hw, 3), jnp.uint8),
                                                jnp.zeros((1, *hw, 1)))  # op by op, each op compiles anew
    env_state = jax.jit(actor.reset, static_argnums=2)(params, jax.random.PRNGKey(2), ENVS)
    return actor, params, loc_variables, env_state


@pytest.fixture
def render_calls(monkeypatch):
    """A list that gets one entry each time the caster is traced or called."""
    calls = []
    original = render.render_panorama

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(render, "render_panorama", counted)
    return calls


@pytest.mark.slow
def test_expert_scan_compiles_without_the_caster(setup, render_calls):
    actor, params, loc_variables, env_state = setup
    jax.make_jaxpr(lambda p, s: actor.expert_steps(p, s, LENGTH))(params, env_state)
    assert render_calls == []
    jax.make_jaxpr(lambda p, s: actor.expert_segment(loc_variables, p, s, LENGTH))(params, env_state)
    assert len(render_calls) == 2  # the stored steps once (for F_loc), the final observation once


@pytest.mark.slow
def test_step_without_rendering_changes_only_the_observation(setup):
    actor, params, _, env_state = setup
    action = jnp.array([1, 2, 0], jnp.int32)
    rendered = jax.jit(lambda p, s, a: actor.env_step(p, s, a))(params, env_state, action)
    silent = jax.jit(lambda p, s, a: actor.env_step(p, s, a, render=False))(params, env_state, action)
    assert silent.obs == {}
    assert_trees_equal(silent.replace(obs=rendered.obs), rendered)
    observed = jax.jit(actor.observe)(params, silent)
    for name in ("rgb", "depth", "goal_rgb", "goal_depth", "step"):
        np.testing.assert_array_equal(observed.obs[name], rendered.obs[name], err_msg=name)


@pytest.mark.slow
def test_expert_segment_equals_a_rendering_scan(setup):
    actor, params, loc_variables, env_state = setup
    state, records, stats = jax.jit(lambda p, s: actor.expert_segment(loc_variables, p, s, LENGTH))(params, env_state)
    expert = jax.vmap(actor.env.expert_action, in_axes=(None, 0))

    def body(s, _):
        action = expert(params, s)
        nxt = actor.env_step(params, s, action)
        zeros = jnp.zeros(action.shape, jnp.float32)
        loc = actor.localise(loc_variables, actor.observation(s).current)
        return nxt, actor.record(s, loc, action, zeros, zeros, nxt)

    want_state, want = jax.jit(lambda s: jax.lax.scan(body, s, None, length=LENGTH))(env_state)
    assert_trees_equal(records.replace(loc=want.loc), want)
    np.testing.assert_allclose(records.loc, want.loc, rtol=1e-5, atol=1e-6)
    assert_trees_equal(state, want_state)
