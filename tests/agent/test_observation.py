"""Typed observations: each kind gives the images path's outputs, and a wrong field is named."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent import policy
from memonav_jax.agent.observation import CachedGoalObservation, EmbeddedObservation, ImageObservation, Panorama
from tests.agent.test_policy import B, FAST_COMPILE, OBS, filled_state, random_obs, random_units, small, variables_of

KINDS = ("images", "cached_goal", "embedded")


@functools.lru_cache(maxsize=None)
def every_kind_step(cfg):
    """Jitted: the agent step of one observation given as each kind (F_vis outside for the others)."""

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(variables, obs: ImageObservation, state, loc, start, changed, key):
        encode = lambda pano: policy.encode_panoramas(variables, cfg, pano.rgb, pano.depth)
        kinds = {"images": obs, "cached_goal": obs.with_goal_embedding(encode(obs.goal)),
                 "embedded": EmbeddedObservation(encode(obs.current), encode(obs.goal), goal_loc=obs.goal_loc)}
        return {name: policy.agent_step(variables, state, o, loc, start, changed, cfg, key) for name, o in kinds.items()}

    return run


@pytest.mark.slow
@pytest.mark.parametrize("name", ["memonav", "cnnlstm", "goal_match"])
def test_each_kind_gives_the_outputs_of_the_images_path(name):
    cfg = small("memonav", goal_match=True) if name == "goal_match" else small(name)
    obs = random_obs(1)
    if cfg.goal_match:
        obs = obs.replace(goal_loc=jnp.asarray(random_units(5, (B, cfg.embed_dim))))
    state = filled_state(cfg, 2) if cfg.has_map else policy.initial_agent_state(cfg, B)
    loc = jnp.asarray(random_units(4, (B, cfg.embed_dim)))
    start, changed = jnp.array([False, True]), jnp.array([True, False])
    got = every_kind_step(cfg)(variables_of(cfg), obs, state, loc, start, changed, jax.random.PRNGKey(3))
    want = jax.tree_util.tree_leaves(got["images"])
    assert float(jnp.abs(got["images"][0].logits).max()) > 0
    for kind in KINDS[1:]:
        for x, y in zip(jax.tree_util.tree_leaves(got[kind]), want):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5, err_msg=kind)


def test_the_network_dispatches_on_the_type():
    """MemoNavNet.encode: embeddings pass through, a cached goal embedding replaces the goal's F_vis."""
    cfg = small("memonav")
    net, variables, obs = policy.MemoNavNet(cfg), variables_of(cfg), random_obs(1)
    encode = jax.jit(lambda o: net.apply(variables, o, method=policy.MemoNavNet.encode))
    e_cur, e_goal = encode(obs)
    marker = jnp.full((B, cfg.embed_dim), 7.0)
    np.testing.assert_array_equal(encode(EmbeddedObservation(marker, -marker))[1], -marker)
    cur, goal = encode(obs.with_goal_embedding(marker))
    np.testing.assert_array_equal(goal, marker)
    np.testing.assert_allclose(cur, e_cur, rtol=1e-5, atol=1e-6)
    assert not np.allclose(e_cur, e_goal)


def _images(batch=B, hw=OBS):
    rgb = jnp.zeros((batch, *hw, 3), jnp.uint8)
    depth = jnp.zeros((batch, *hw, 1), jnp.float32)
    return ImageObservation(current=Panorama(rgb, depth), goal=Panorama(rgb, depth))


def _bad_observations(dim):
    obs, emb = _images(), jnp.zeros((B, dim), jnp.float32)
    cur, goal = obs.current, obs.goal
    return {
        "current rgb dtype": (obs.replace(current=cur.replace(rgb=cur.rgb.astype(jnp.float32))), r"obs\.current\.rgb"),
        "current rgb batch": (obs.replace(current=cur.replace(rgb=cur.rgb[:1])), r"obs\.current\.rgb.*B=2"),
        "current depth": (obs.replace(current=cur.replace(depth=cur.depth[:, :, :-1])), r"obs\.current\.depth"),
        "goal rgb": (obs.replace(goal=goal.replace(rgb=goal.rgb[:, :-1])), r"obs\.goal\.rgb"),
        "goal depth dtype": (obs.replace(goal=goal.replace(depth=goal.depth.astype(jnp.float16))), r"obs\.goal\.depth"),
        "cached goal embedding": (CachedGoalObservation(cur, emb[:, :-1]), r"obs\.goal_embedding"),
        "embedding": (EmbeddedObservation(emb[:1], emb), r"obs\.embedding must be the \(B, D\)"),
        "goal embedding": (EmbeddedObservation(emb, None), r"obs\.goal_embedding.*got nothing"),
    }


@pytest.mark.parametrize("case", list(_bad_observations(16)))
def test_validation_names_the_wrong_field(case):
    cfg = small("memonav")
    obs, message = _bad_observations(cfg.embed_dim)[case]
    flags = jnp.zeros((B,), bool)
    with pytest.raises(ValueError, match=message):
        policy.agent_step({}, policy.initial_agent_state(cfg, B), obs, None, flags, flags, cfg, jax.random.PRNGKey(0))


def test_goal_match_needs_goal_loc_in_every_kind_and_a_dict_is_refused():
    cfg, plain = small("memonav", goal_match=True), small("memonav")
    emb = jnp.zeros((B, cfg.embed_dim), jnp.float32)
    obs = _images()
    for kind in (obs, obs.with_goal_embedding(emb), EmbeddedObservation(emb, emb)):
        with pytest.raises(ValueError, match=r"goal_match=true needs obs\.goal_loc.*got nothing"):
            kind.validate(cfg, B)
        kind.validate(plain, B)  # without goal_match nothing reads goal_loc
        kind.replace(goal_loc=emb).validate(cfg, B)
        with pytest.raises(ValueError, match=r"obs\.goal_loc.*float32 \(2, 15\)"):
            kind.replace(goal_loc=emb[:, 1:]).validate(cfg, B)
    flags = jnp.zeros((B,), bool)
    as_dict = {"rgb": obs.current.rgb, "depth": obs.current.depth, "goal_rgb": obs.goal.rgb, "goal_depth": obs.goal.depth}
    with pytest.raises(TypeError, match="ImageObservation.from_dict"):
        policy.agent_step({}, policy.initial_agent_state(plain, B), as_dict, None, flags, flags, plain,
                          jax.random.PRNGKey(0))
    converted = ImageObservation.from_dict({**as_dict, "step": jnp.zeros((B,), jnp.int32)})
    assert jax.tree_util.tree_structure(converted) == jax.tree_util.tree_structure(obs)
    converted.validate(plain, B)
