"""Imitation data and DAgger: random-phase clips, expert labels on learner states, β = 1 ≡ BC,
goal-yaw augmentation, the imitation pool kind, the expert's STOP radius, PPO's take-over options."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from memonav_jax import world
from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.env import episodes, geodesic
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.scenes.scene import scene_at
from memonav_jax.train import bc, dagger, losses, ppo
from memonav_jax.train import job as job_lib
from memonav_jax.train.state import new_train_state
from tests.helpers import assert_trees_equal, tiny_config

T = 12


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config("bc.num_envs=4", f"bc.clip_len={T}", f"dagger.rollout_len={T}", "agent.dropout=0.0")
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    bank = world.scene_bank(cfg, "train")
    params = world.episode_params(env, bank, "imitation", 8, 0)
    variables = job_lib.fresh_policy(cfg, jax.random.PRNGKey(0))
    loc = job_lib.fresh_loc(actor, cfg, jax.random.PRNGKey(1))
    return cfg, actor, params, variables, loc


def learner(setup, beta, wrong_stop="expert", key=3):
    _cfg, actor, params, variables, loc = setup
    carry = actor.initial_carry(params, jax.random.PRNGKey(2), 4)
    run = jax.jit(lambda c, k: imitation.learner_segment(actor, variables, loc, params, c, k, T, beta, wrong_stop))
    return carry, run(carry, jax.random.PRNGKey(key))


@pytest.mark.slow
@pytest.mark.ci
def test_labels_are_the_experts_action_at_each_visited_state(setup):
    cfg, _actor, params, _, _ = setup
    _, (_, segment, _, _) = learner(setup, 0.0)
    rec = segment.records
    expert_cfg = geodesic.expert_for(cfg.env.success_distance)
    field = lambda e, g: params.pool.fields[e, g].astype(jnp.float32)
    at_state = jax.vmap(jax.vmap(lambda e, g, p: geodesic.expert_action(field(e, g), p, expert_cfg)))
    np.testing.assert_array_equal(segment.expert_action, at_state(rec.episode, rec.goal_index, rec.pose))
    # β = 0: the learner's own actions are executed, except its wrong STOPs, replaced by the expert's
    wrong = np.asarray(segment.wrong_stop)
    np.testing.assert_array_equal(np.asarray(rec.action)[~wrong], np.asarray(segment.learner_action)[~wrong])
    np.testing.assert_array_equal(np.asarray(rec.action)[wrong], np.asarray(segment.expert_action)[wrong])
    assert not np.any((np.asarray(rec.action) == STOP) & (np.asarray(segment.expert_action) != STOP))


def test_wrong_stop_end_lets_the_learners_stop_end_the_episode():
    learner_action = jnp.array([STOP, STOP, 1, STOP])
    expert_action = jnp.array([1, STOP, 2, 3])
    use_expert = jnp.array([False, False, False, True])
    executed, wrong = imitation.mixed_action(learner_action, expert_action, use_expert, "end")
    np.testing.assert_array_equal(executed, [STOP, STOP, 1, 3])
    np.testing.assert_array_equal(wrong, [True, False, False, False])
    executed, _ = imitation.mixed_action(learner_action, expert_action, use_expert, "expert")
    np.testing.assert_array_equal(executed, [1, STOP, 1, 3])


@pytest.mark.slow
@pytest.mark.ci
def test_beta_one_reproduces_bc_on_the_same_episodes(setup):
    cfg, actor, params, variables, loc = setup
    carry, (_, segment, _, _) = learner(setup, 1.0)
    _, clip, _ = jax.jit(lambda s: imitation.expert_clip(actor, loc, params, s, T))(carry.env_state)
    for name in ("episode", "goal_index", "pose", "action", "episode_start", "done"):
        np.testing.assert_array_equal(getattr(segment.records, name), getattr(clip, name))
    state = new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), jax.random.PRNGKey(4))
    start = policy.initial_agent_state(cfg.agent, 4)
    key = jax.random.PRNGKey(5)
    _, bc_parts = bc.bc_loss(state.params, state, actor, cfg.bc, params, start, clip, key)
    returns = jnp.zeros_like(clip.reward)
    _, dagger_parts = dagger.dagger_loss(state.params, state, actor, cfg.dagger, params, start, segment, returns, key)
    np.testing.assert_allclose(dagger_parts["action_ce"], bc_parts["action_ce"], rtol=1e-5)


@pytest.mark.slow
@pytest.mark.ci
def test_a_frozen_f_vis_gets_no_gradient_and_the_rest_does(setup):
    cfg, actor, params, variables, loc = setup
    carry = actor.initial_carry(params, jax.random.PRNGKey(2), 4)
    _, clip, _ = jax.jit(lambda s: imitation.expert_clip(actor, loc, params, s, T))(carry.env_state)
    state = new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), jax.random.PRNGKey(4))
    start = policy.initial_agent_state(cfg.agent, 4)
    frozen = dataclasses.replace(cfg.bc, vis_lr_scale=0.0)
    loss = lambda p: bc.bc_loss(p, state, actor, frozen, params, start, clip, jax.random.PRNGKey(5))[0]
    grads = jax.jit(jax.grad(loss))(state.params)
    assert float(optax.global_norm(grads.pop("visual_encoder"))) == 0.0
    assert float(optax.global_norm(grads)) > 0.0


def test_beta_schedule_runs_from_start_to_end():
    cfg = tiny_config("dagger.beta_start=0.8", "dagger.beta_end=0.2", "dagger.beta_updates=4").dagger
    np.testing.assert_allclose([dagger.beta_at(cfg, u) for u in (0, 2, 4, 10)], [0.8, 0.5, 0.2, 0.2], rtol=1e-6)


@pytest.mark.slow
@pytest.mark.ci
def test_clips_start_at_random_phases_with_memory_reset(setup):
    _cfg, actor, params, _, loc = setup
    streams = jax.jit(lambda k: imitation.warm_start(actor, params, k, 8, T))(jax.random.PRNGKey(6))
    assert len(set(np.asarray(streams.episode.step).tolist())) > 2  # streams at different phases
    _, records, _ = jax.jit(lambda s: imitation.expert_clip(actor, loc, params, s, T))(streams)
    assert np.all(records.episode_start[0])
    assert np.any(records.step[0] > 0)  # some clips start inside their episode


@pytest.mark.slow
@pytest.mark.ci
def test_goal_yaw_augmentation_rolls_each_goal_panorama(setup):
    _, _, params, _, _ = setup
    rolled = imitation.augment_goal_yaw(params, jax.random.PRNGKey(7))
    width = params.goal_rgb.shape[3]
    shifts = set()
    for p in range(params.goal_rgb.shape[0]):
        original, seen = np.asarray(params.goal_rgb[p, 0]), np.asarray(rolled.goal_rgb[p, 0])
        matches = [s for s in range(width) if np.array_equal(np.roll(original, s, axis=1), seen)]
        assert matches, f"goal panorama {p} is not a column roll of the original"
        shifts.add(matches[0])
        np.testing.assert_array_equal(np.roll(np.asarray(params.goal_depth[p, 0]), matches[0], axis=1),
                                      np.asarray(rolled.goal_depth[p, 0]))
    assert len(shifts) > 1


@pytest.mark.slow
@pytest.mark.ci
def test_bc_trains_on_the_rolled_goal_panoramas(setup):
    cfg, actor, params, variables, loc = setup
    state = new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), jax.random.PRNGKey(8))
    streams = bc.initial_streams(actor, cfg.bc, params, jax.random.PRNGKey(9))
    on = jax.jit(lambda s, c: bc.bc_update(actor, cfg.bc, params, s, c))(state, streams)[2]["bc/action_ce"]
    # by hand: the clip replayed on the goal panoramas rolled with the update's augmentation key
    _, k_aug, k_loss = jax.random.split(state.key, 3)
    _, records, _ = imitation.expert_clip(actor, loc, params, streams, T)
    start = policy.initial_agent_state(cfg.agent, 4)
    st = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, actor.observation(streams)))
    loss = jax.jit(lambda p: bc.bc_loss(st.params, st, actor, cfg.bc, p, start, records, k_loss)[1]["action_ce"])
    by_hand, unrolled = loss(imitation.augment_goal_yaw(params, k_aug)), loss(params)
    np.testing.assert_allclose(on, by_hand, rtol=1e-5)
    assert abs(float(on) - float(unrolled)) > 1e-7  # the policy is not rotation invariant: the roll matters


def test_stop_labels_are_weighted():
    labels = jnp.array([[STOP, 1], [2, STOP]])
    np.testing.assert_array_equal(imitation.class_weights(labels, 4.0), [[4.0, 1.0], [1.0, 4.0]])


@pytest.mark.slow
@pytest.mark.ci
def test_imitation_pool_mixes_one_goal_and_multi_goal_episodes(setup):
    cfg = setup[0]
    scene = scene_at(world.scene_bank(cfg, "train"), 0)
    eps = episodes.sample_episodes(scene, "imitation", 40, np.random.default_rng(0))
    counts = {e.num_goals for e in eps}
    assert 1 in counts and counts & {2, 3, 4}
    assert all(1.5 - 0.01 <= e.geodesic[0] <= 10.0 + 0.01 for e in eps if e.num_goals == 1)
    assert episodes.num_goals_of("imitation") == 4


@pytest.mark.slow
@pytest.mark.ci
def test_the_expert_stops_inside_the_success_radius_with_its_margin():
    expert_cfg = geodesic.expert_for(1.0)
    assert expert_cfg.stop_radius == pytest.approx(1.0 - geodesic.STOP_MARGIN)
    free = np.ones((40, 40), bool)
    field = geodesic.distance_fields_reference(free, np.array([[20, 20]]))[0]
    at = lambda d: int(geodesic.expert_action(field, jnp.array([2.05 + d, 2.05, 0.0]), expert_cfg))
    assert at(0.7) == STOP and at(0.9) != STOP
    with pytest.raises(ValueError, match="margin"):
        geodesic.expert_for(0.1)


@pytest.mark.slow
@pytest.mark.ci
def test_ppo_value_warmup_changes_only_the_critic(setup):
    _cfg, actor, params, variables, loc = setup
    pcfg = tiny_config("ppo.value_warmup_updates=1", "ppo.expert_coef=1.0", "ppo.expert_decay_updates=4").ppo
    state = new_train_state(variables, loc, ppo.ppo_optimizer(pcfg), jax.random.PRNGKey(10))
    carry = actor.initial_carry(params, jax.random.PRNGKey(11), pcfg.num_envs)
    new_state, _, metrics = jax.jit(lambda s, c: ppo.ppo_update(actor, pcfg, params, s, c))(state, carry)
    assert float(metrics["train/value_warmup"]) == 1.0 and float(metrics["train/expert_weight"]) == 1.0
    assert "train/expert_ce" in metrics
    for name in state.params:
        same = all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(state.params[name]),
                                                        jax.tree_util.tree_leaves(new_state.params[name])))
        assert same == (name != "critic"), name


def test_value_clip_zero_is_the_plain_squared_error_and_expert_weight_decays():
    value, old, returns = jnp.array([[3.0]]), jnp.array([[0.0]]), jnp.array([[5.0]])
    zeros = jnp.zeros((1, 1))
    logits, action = jnp.zeros((1, 1, 4)), jnp.zeros((1, 1), jnp.int32)
    plain = losses.ppo_losses(logits, value, action, zeros, old, zeros, returns, 0.2, 0.0)["value"]
    clipped = losses.ppo_losses(logits, value, action, zeros, old, zeros, returns, 0.2, 1.0)["value"]
    assert float(plain) == pytest.approx(0.5 * 4.0) and float(clipped) == pytest.approx(0.5 * 16.0)
    np.testing.assert_allclose([losses.decayed(0.5, 4, u) for u in (0, 2, 4, 8)], [0.5, 0.25, 0.0, 0.0])
    assert float(losses.decayed(0.5, 0, 100)) == 0.5


@pytest.mark.slow
@pytest.mark.ci
def test_dagger_resume_is_exact(tmp_path):
    cfg = tiny_config("run.stages=[dagger]", "dagger.updates=3", "eval.every=0")
    full, _ = job_lib.run(cfg, tmp_path / "full", tensorboard=False)
    assert job_lib.run(cfg, tmp_path / "cut", tensorboard=False, stop_after=2) is None  # stops inside DAgger
    resumed, _ = job_lib.run(cfg, tmp_path / "cut", resume=True, tensorboard=False)
    assert_trees_equal(resumed, full)
