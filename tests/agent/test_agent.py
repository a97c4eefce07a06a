"""The Agent facade equals the functions it wraps: init, localise, encode, step."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent import policy
from memonav_jax.agent.agent import Agent
from memonav_jax.agent.observation import EmbeddedObservation
from tests.agent.test_policy import B, FAST_COMPILE, OBS, filled_state, random_obs, small, variables_of


def assert_close(a, b):
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and leaves_a
    for x, y in zip(leaves_a, leaves_b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_init_holds_the_policy_and_loc_variables_of_their_own_initialisers():
    cfg = small("memonav")
    agent, obs, key = Agent(cfg), random_obs(1), jax.random.PRNGKey(4)

    def both(k):
        k_policy, k_loc = jax.random.split(k)
        want = {"policy": policy.init_params(cfg, k_policy, OBS),
                "loc": agent.loc_net.init(k_loc, obs.current.rgb[:1], obs.current.depth[:1])}
        return agent.init(k, obs), want

    got, want = jax.jit(both, compiler_options=FAST_COMPILE)(key)
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, want)
    assert Agent(cfg) == agent and hash(Agent(cfg)) == hash(agent)  # a static jit argument


@functools.lru_cache(maxsize=None)
def agent_variables(cfg):
    """{"policy": random network variables, "loc": F_loc's real initial variables}."""
    obs = random_obs(0)
    loc = jax.jit(Agent(cfg).loc_net.init)(jax.random.PRNGKey(1), obs.current.rgb, obs.current.depth)
    return {"policy": variables_of(cfg), "loc": loc}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["memonav", "goal_match"])
def test_encode_is_f_vis_of_both_panoramas_and_f_loc_of_the_goal(name):
    cfg = small("memonav", goal_match=name == "goal_match")
    agent, variables, obs = Agent(cfg), agent_variables(cfg), random_obs(1)

    def both(v, o):
        encode = lambda pano: policy.encode_panoramas(v["policy"], cfg, pano.rgb, pano.depth)
        goal_loc = agent.loc_net.apply(v["loc"], o.goal.rgb, o.goal.depth) if cfg.goal_match else None
        return agent.encode(v, o), EmbeddedObservation(encode(o.current), encode(o.goal), goal_loc=goal_loc)

    got, want = jax.jit(both, compiler_options=FAST_COMPILE)(variables, obs)
    assert_close(got, want)
    assert (got.goal_loc is None) == (not cfg.goal_match)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["goal_match", "cnnlstm"])
def test_step_equals_agent_step_with_the_f_loc_embeddings(name):
    """Agent.step embeds the view (and, with goal_match, the goal) with F_loc, then runs
    policy.agent_step; with an EmbeddedObservation from Agent.encode and loc it gives the same."""
    cfg = small("memonav", goal_match=True) if name == "goal_match" else small(name)
    agent, variables, obs = Agent(cfg), agent_variables(cfg), random_obs(1)
    state = filled_state(cfg, 2) if cfg.has_map else policy.initial_agent_state(cfg, B)
    start, changed = jnp.array([False, True]), jnp.array([True, False])

    def three(v, o, s, k):
        localise = lambda pano: agent.loc_net.apply(v["loc"], pano.rgb, pano.depth)
        direct_obs = o.replace(goal_loc=localise(o.goal)) if cfg.goal_match else o
        loc = localise(o.current) if cfg.has_map else None
        direct = policy.agent_step(v["policy"], s, direct_obs, loc, start, changed, cfg, k)
        embedded = agent.step(v, s, agent.encode(v, o), start, changed, k, loc=loc)
        return agent.step(v, s, o, start, changed, k), direct, embedded

    got, direct, embedded = jax.jit(three, compiler_options=FAST_COMPILE)(variables, obs, state, jax.random.PRNGKey(2))
    assert_close(got, direct)
    assert_close(embedded, direct)


def test_step_of_embeddings_without_loc_is_refused():
    cfg = small("memonav")
    emb = jnp.zeros((B, cfg.embed_dim), jnp.float32)
    flags = jnp.zeros((B,), bool)
    with pytest.raises(ValueError, match="loc_embedding"):
        Agent(cfg).step({"policy": {}, "loc": {}}, policy.initial_agent_state(cfg, B), EmbeddedObservation(emb, emb),
                        flags, flags, jax.random.PRNGKey(0))
