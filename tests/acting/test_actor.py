"""Rollout ↔ replay: cached goal embeddings are exact, and a replay reproduces its rollout."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import world
from memonav_jax.acting import goal_cache, imitation
from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.agent.observation import Panorama
from tests.helpers import tiny_config


@pytest.fixture(scope="module")
def setup():
    # dropout off: train=True replays are deterministic; a threshold near 1 and p = 0.5: forgetting at
    # test time would mask nodes within a short rollout
    cfg = tiny_config("pool.kind=2goal", "pool.size=6", "agent.dropout=0", "agent.similarity_threshold=0.99999",
                      "agent.forget_fraction=0.5")
    env = world.make_env(cfg)
    bank = world.scene_bank(cfg, "train")
    params = world.episode_params(env, bank, "2goal", 6, seed=3)
    actor = Actor(env, cfg.agent)
    hw = (cfg.env.panorama.height, cfg.env.panorama.width)
    variables = init_params(cfg.agent, jax.random.PRNGKey(0), hw)
    rgb = jnp.zeros((1, *hw, 3), jnp.uint8)
    loc_variables = jax.jit(actor.loc_net.init)(jax.random.PRNGKey(1), rgb, jnp.zeros((1, *hw, 1)))
    return cfg, actor, params, variables, loc_variables


# The tests' own computations are jitted: op by op, each of their hundreds of ops compiles anew.
init_params = jax.jit(policy.init_params, static_argnums=(0, 2))


@functools.partial(jax.jit, static_argnums=(0, 3))
def initial_carry(actor, params, key, num_envs: int):
    return actor.initial_carry(params, key, num_envs)


@functools.partial(jax.jit, static_argnums=0, static_argnames="train")
def replayed_log_prob_and_value(actor, variables, params, start, records, key, loc_variables=None, train=False):
    """The log-probabilities of the recorded actions and the values of `actor.replay`."""
    out = actor.replay(variables, params, start, records, key, train=train, loc_variables=loc_variables)
    log_prob = jnp.take_along_axis(jax.nn.log_softmax(out.logits), records.action[..., None], -1)[..., 0]
    return log_prob, out.value


def _encode(cfg, variables):
    return functools.partial(policy.encode_panoramas, variables, cfg.agent)


@pytest.mark.slow
def test_pool_table_equals_direct_encoding(setup):
    cfg, _, params, variables, _ = setup
    encode = _encode(cfg, variables)
    table = goal_cache.pool_goal_embeddings(encode, params.goal_rgb, params.goal_depth, chunk=5)
    p, k = params.goal_rgb.shape[:2]
    direct = jax.jit(encode)(params.goal_rgb.reshape(p * k, *params.goal_rgb.shape[2:]),
                             params.goal_depth.reshape(p * k, *params.goal_depth.shape[2:]))
    assert table.shape == (p, k, cfg.agent.embed_dim)
    np.testing.assert_allclose(table.reshape(p * k, -1), direct, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("capacity", [3, 64], ids=["several_chunks", "one_chunk"])
def test_segment_embeddings_and_gradients_equal_per_step(setup, capacity):
    cfg, _, params, variables, _ = setup
    episode = jnp.array([[0, 1, 2], [0, 1, 2], [4, 1, 2], [4, 5, 2]], jnp.int32)  # (T=4, B=3)
    goal_index = jnp.array([[0, 0, 1], [1, 0, 1], [0, 0, 1], [0, 1, 1]], jnp.int32)
    assert int(goal_cache.count_distinct((episode * 2 + goal_index).reshape(-1))) == 6

    def per_step(v):
        enc = _encode(cfg, v)
        return jnp.stack([enc(params.goal_rgb[e, g], params.goal_depth[e, g]) for e, g in zip(episode, goal_index)])

    def cached(v):
        return goal_cache.segment_goal_embeddings(_encode(cfg, v), params.goal_rgb, params.goal_depth,
                                                  episode, goal_index, capacity)

    per_step_variables = jax.jit(per_step)(variables)
    np.testing.assert_allclose(jax.jit(cached)(variables), per_step_variables, rtol=1e-5, atol=1e-5)
    weights = jax.random.normal(jax.random.PRNGKey(2), per_step_variables.shape)
    grad = lambda f: jax.jit(jax.grad(lambda p: jnp.sum(f({**variables, "params": p}) * weights)))(variables["params"])
    for a, b in zip(jax.tree_util.tree_leaves(grad(cached)), jax.tree_util.tree_leaves(grad(per_step))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("train_forgetting", [False, True])
def test_the_training_replay_reproduces_the_rollout(setup, train_forgetting):
    """PPO's ratio is 1 before its first step: the rollout acts as the training replay (train=True)
    runs the policy, forgetting off although the config has it on (agent.train_forgetting off, the
    paper's), or forgetting in both (on: the step-by-step replay)."""
    cfg, actor, params, variables, loc_variables = setup
    assert cfg.agent.forgetting and not cfg.agent.train_forgetting
    if train_forgetting:
        actor = Actor(actor.env, dataclasses.replace(cfg.agent, train_forgetting=True))
    num_envs, length = 3, 12
    carry = initial_carry(actor, params, jax.random.PRNGKey(4), num_envs)
    start = carry.agent_state
    segment = jax.jit(actor.policy_segment, static_argnums=(5,))
    end, records, _, _ = segment(variables, loc_variables, params, carry, jax.random.PRNGKey(5), length)
    assert actor.goal_table(variables, params, length + 1, num_envs) is not None  # the rollout used the table
    nodes = end.agent_state.memory.valid.sum(-1)
    assert int(nodes.max()) * cfg.agent.forget_fraction >= 1  # forgetting at test time would mask a node
    assert bool(end.agent_state.memory.forgotten.any()) == train_forgetting
    log_prob, value = replayed_log_prob_and_value(actor, variables, params, start, records, jax.random.PRNGKey(6),
                                                  train=True)
    np.testing.assert_allclose(log_prob, records.log_prob, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(value, records.value, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_dagger_learner_rollouts_do_not_forget_in_training(setup):
    """DAgger's learner acts as its training replay runs the policy: no node forgotten (forgetting
    is on in the config, off in training), and the replay gives the executed actions' log-probs."""
    cfg, actor, params, variables, loc_variables = setup
    carry = initial_carry(actor, params, jax.random.PRNGKey(4), 3)
    segment = jax.jit(lambda c, k: imitation.learner_segment(actor, variables, loc_variables, params, c, k, 12,
                                                             jnp.float32(0.0), "expert"))
    end, labelled, _, _ = segment(carry, jax.random.PRNGKey(5))
    assert int(end.agent_state.memory.valid.sum(-1).max()) * cfg.agent.forget_fraction >= 1
    assert not bool(end.agent_state.memory.forgotten.any())
    log_prob, _ = replayed_log_prob_and_value(actor, variables, params, carry.agent_state, labelled.records,
                                              jax.random.PRNGKey(6), train=True)
    np.testing.assert_allclose(log_prob, labelled.records.log_prob, rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # a second network and rollout to compile: minutes on CPU
def test_goal_match_replay_reproduces_the_rollout(setup):
    """With agent.goal_match the goal's F_loc comes from a table of every pool goal or from F_loc
    beside the current panorama: both give the same decision, and the replay reproduces the rollout."""
    cfg, actor, params, variables, loc_variables = setup
    agent_cfg = dataclasses.replace(cfg.agent, goal_match=True)
    actor = Actor(actor.env, agent_cfg)
    hw = (cfg.env.panorama.height, cfg.env.panorama.width)
    variables = init_params(agent_cfg, jax.random.PRNGKey(0), hw)
    num_envs, length = 3, 8
    carry = initial_carry(actor, params, jax.random.PRNGKey(4), num_envs)
    obs = actor.observation(carry.env_state)
    localised = jax.jit(lambda lv, o: (actor.localise_with_goal(lv, o), actor.localise(lv, o.current),
                                       actor.localise(lv, o.goal)))
    (loc, goal_loc), loc_alone, goal_loc_alone = localised(loc_variables, obs)
    np.testing.assert_allclose(loc, loc_alone, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(goal_loc, goal_loc_alone, rtol=1e-5, atol=1e-5)
    table = jax.jit(actor.goal_table, static_argnums=(2, 3))(variables, params, length + 1, num_envs, loc_variables)
    p, k = params.goal_rgb.shape[:2]
    goal_panoramas = Panorama(rgb=params.goal_rgb.reshape(p * k, *params.goal_rgb.shape[2:]),
                              depth=params.goal_depth.reshape(p * k, *params.goal_depth.shape[2:]))
    np.testing.assert_allclose(table.loc.reshape(p * k, -1), jax.jit(actor.localise)(loc_variables, goal_panoramas),
                               rtol=1e-5, atol=1e-5)
    act = jax.jit(lambda t: actor.act(variables, loc_variables, carry, jax.random.PRNGKey(7), goal_table=t)[4])
    with_table, without_table = act(table), act(None)  # F_loc of each goal from the table, or per step
    assert with_table.logits.shape == (num_envs, 4)
    np.testing.assert_allclose(with_table.logits, without_table.logits, rtol=1e-4, atol=1e-4)
    segment = jax.jit(actor.policy_segment, static_argnums=(5,))
    _, records, _, _ = segment(variables, loc_variables, params, carry, jax.random.PRNGKey(5), length)
    assert actor.pool_goal_locs(loc_variables, params, length, num_envs) is not None  # both used the table
    log_prob, value = replayed_log_prob_and_value(actor, variables, params, carry.agent_state, records,
                                                  jax.random.PRNGKey(6), loc_variables, train=True)
    np.testing.assert_allclose(log_prob, records.log_prob, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(value, records.value, rtol=1e-4, atol=1e-4)
    per_step = Actor(actor.env, agent_cfg)
    per_step.pool_goal_locs = lambda *args: None  # the replay's other path: F_loc on each re-rendered goal
    log_prob_per_step, _ = replayed_log_prob_and_value(per_step, variables, params, carry.agent_state, records,
                                                       jax.random.PRNGKey(6), loc_variables, train=True)
    np.testing.assert_allclose(log_prob_per_step, records.log_prob, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="loc_variables"):
        actor.replay(variables, params, carry.agent_state, records, jax.random.PRNGKey(6), train=False)


@pytest.mark.slow
def test_evaluation_results_do_not_depend_on_the_chunk_size(setup):
    from memonav_jax.evaluate.batch import evaluate_pool

    cfg, actor, params, variables, loc_variables = setup
    key = jax.random.PRNGKey(8)
    whole = evaluate_pool(actor, variables, loc_variables, params, key, chunk=6)
    split = evaluate_pool(actor, variables, loc_variables, params, key, chunk=4)
    assert whole["steps"].min() < cfg.env.max_steps  # some episodes end early, so sampling mattered
    for name in ("success", "spl", "steps", "path_length", "nodes"):
        np.testing.assert_allclose(split[name], whole[name], rtol=1e-5, atol=1e-5, err_msg=name)
    other = evaluate_pool(actor, variables, loc_variables, params, jax.random.PRNGKey(9), chunk=6)
    assert not np.array_equal(other["path_length"], whole["path_length"])  # the seed does matter
