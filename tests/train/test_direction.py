"""F_vis pretraining on the goal's direction (train/direction.py).

The tests are bound by XLA compiling their programs on the CPU: the direction update and the
held-out scores are jitted here exactly as `direction.pretrain_direction` jits them inside the
job test (the same config, actor and pools: BC's first pool and the val pool), so the persistent
compilation cache compiles each once for the module.
"""

from __future__ import annotations

import dataclasses
import json
from functools import partial
from types import SimpleNamespace

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.env import geodesic
from memonav_jax.env.scenes.scene import GRID_CELL
from memonav_jax.train import direction, losses
from memonav_jax.train import job as job_lib
from tests.helpers import assert_finite_tree, tiny_config

# the job test's config; the other tests use its env, agent and vis_pretrain settings
JOB = ("run.stages=[bc]", "bc.updates=2", "run.checkpoint_every=1", "eval.every=0", "vis_pretrain.steps=2",
       "vis_pretrain.batch=4", "vis_pretrain.head_width=8")


def test_poses_fall_on_cells_where_the_goal_is_reachable():
    fields = np.full((2, 1, 6, 5), np.inf, np.float32)
    fields[0, 0, 1, 3] = fields[0, 0, 4, 0] = 1.0  # episode 0: two reachable cells
    fields[1, 0, 2, 2] = 2.0  # episode 1: one
    params = SimpleNamespace(pool=SimpleNamespace(fields=jnp.asarray(fields)))
    episode = jnp.array([0, 1] * 50)
    pose = np.asarray(direction.reachable_poses(params, episode, jax.random.PRNGKey(0)))
    cells = np.floor(pose[:, :2] / GRID_CELL).astype(int)
    assert {tuple(c) for c in cells[0::2]} == {(1, 3), (4, 0)}
    assert {tuple(c) for c in cells[1::2]} == {(2, 2)}
    assert np.all(np.abs(pose[:, 2]) <= np.pi)


def test_near_poses_fall_on_cells_nearer_than_the_bound_where_there_are_any():
    fields = np.full((2, 1, 6, 5), np.inf, np.float32)
    fields[0, 0, 1, 3], fields[0, 0, 4, 0] = 0.5, 3.0  # episode 0: one cell within 1 m
    fields[1, 0, 2, 2] = 2.0  # episode 1: none, so any reachable cell
    params = SimpleNamespace(pool=SimpleNamespace(fields=jnp.asarray(fields)))
    pose = np.asarray(direction.reachable_poses(params, jnp.array([0, 1] * 50), jax.random.PRNGKey(0), within=1.0))
    cells = np.floor(pose[:, :2] / GRID_CELL).astype(int)
    assert {tuple(c) for c in cells[0::2]} == {(1, 3)} and {tuple(c) for c in cells[1::2]} == {(2, 2)}


@pytest.mark.parametrize("near_coef", [0.0, 0.5])
def test_the_loss_adds_the_near_cross_entropy_only_when_asked(near_coef):
    cfg = direction.VisPretrainConfig(near_coef=near_coef, near_share=0.5)
    pred = jnp.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.6, 0.8, 0.5]], jnp.float32)
    views = direction.Views(obs=None, offset=jnp.array([0.0, 0.0, 0.9]), distance=jnp.array([0.5, 0.2, 3.0]))
    bearing = float(losses.bearing_loss(pred[:, :2], views.offset))
    near, logit = np.array([1.0, 1.0, 0.0]), np.array([2.0, -1.0, 0.5])
    bce = np.mean(np.log1p(np.exp(-logit)) * near + np.log1p(np.exp(logit)) * (1 - near))
    want = bearing + near_coef * bce
    np.testing.assert_allclose(direction.pretraining_loss(cfg, pred, views, 1.0), want, rtol=1e-6)
    got = direction.scores(cfg, pred, views, 1.0, "p/")
    assert float(got["p/within_45deg"]) == pytest.approx(2 / 3)  # the second is 90° off, the third 1.6°
    assert ("p/near_accuracy" in got) == (near_coef > 0)
    if near_coef:
        assert float(got["p/near_accuracy"]) == pytest.approx(1 / 3)  # right: the first only
    with pytest.raises(ValueError, match="near_share must lie in"):
        direction.VisPretrainConfig(near_share=1.5)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The job's actor, BC's first pool (what the job pretrains on), the val pool (its held-out
    episodes), fresh policy variables, and the direction programs jitted as the job jits them."""
    cfg = tiny_config(*JOB)
    job = job_lib.Job(cfg, tmp_path_factory.mktemp("pools"), tensorboard=False, quiet=True)
    try:
        actor, params, val = job.actor, job.first_pool("bc"), job.val_params()
    finally:
        job.logger.close()
    vcfg = cfg.vis_pretrain
    programs = SimpleNamespace(
        update=partial(jax.jit(lambda p, s: direction.direction_update(actor, vcfg, p, s)), params),
        held_out=partial(jax.jit(lambda p, s: direction.held_out_scores(actor, vcfg, s, p, jax.random.PRNGKey(0))),
                         val),
        views=jax.jit(lambda k: direction.sample_views(actor, val, k, vcfg.batch)))
    return cfg, actor, params, val, job_lib.fresh_policy(cfg, jax.random.PRNGKey(0)), programs


@pytest.mark.slow
def test_the_labels_are_the_paths_direction_at_the_sampled_views(setup):
    cfg, actor, _, val, _, programs = setup
    key, batch = jax.random.PRNGKey(3), cfg.vis_pretrain.batch
    views = programs.views(key)
    obs, offset = views.obs, views.offset
    assert obs.current.rgb.shape == (batch, 8, 32, 3) and obs.goal.rgb.shape == (batch, 8, 32, 3)
    k_episode, k_pose = jax.random.split(key)
    episode = jax.random.randint(k_episode, (batch,), 0, val.pool.goals.shape[0])
    pose = jax.jit(direction.reachable_poses)(val, episode, k_pose)
    expert = geodesic.expert_for(actor.env.config.success_distance)
    offset_at = jax.jit(lambda e, p: geodesic.best_heading_offset(val.pool.fields[e, 0], p, expert))
    want = [offset_at(e, p) for e, p in zip(episode, pose)]  # one view at a time
    np.testing.assert_allclose(offset, want, atol=1e-6)
    np.testing.assert_array_equal(obs.goal.rgb, val.goal_rgb[episode, 0])
    distance_at = jax.jit(lambda e, p: geodesic.distance_at(val.pool.fields[e, 0], p[:2]))
    np.testing.assert_allclose(views.distance, [distance_at(e, p) for e, p in zip(episode, pose)], rtol=1e-6)


@pytest.mark.slow
def test_near_share_puts_that_share_of_the_views_within_the_success_radius(setup):
    cfg, actor, _, val, _, _ = setup
    views = jax.jit(lambda k: direction.sample_views(actor, val, k, 8, near_share=0.5))(jax.random.PRNGKey(4))
    radius = actor.env.config.success_distance + GRID_CELL  # a cell's centre below the radius, the pose within it
    assert np.all(np.asarray(views.distance[:4]) < radius)
    assert np.all(np.isfinite(np.asarray(views.distance)))


@pytest.mark.slow
def test_an_update_changes_f_vis_and_its_input_statistics_only(setup):
    cfg, actor, _, _, variables, programs = setup
    state = direction.new_state(actor, cfg.vis_pretrain, variables, jax.random.PRNGKey(1))
    new, metrics = programs.update(state)
    assert_finite_tree(new.variables)
    assert 0.0 <= float(metrics["vis_pretrain/loss"]) <= 4.0 and int(new.step) == 1
    for collection in ("params", "batch_stats"):
        before, after = variables[collection], new.variables[collection]
        changed = {name for name in before
                   if not all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(before[name]),
                                                                    jax.tree_util.tree_leaves(after[name])))}
        assert changed == {"visual_encoder"}, collection


@pytest.mark.slow
def test_with_the_near_target_the_held_out_scores_add_its_accuracy_with_the_true_and_another_goal(setup):
    cfg, actor, _, val, variables, _ = setup
    vcfg = dataclasses.replace(cfg.vis_pretrain, near_coef=1.0, near_share=0.5)
    state = direction.new_state(actor, vcfg, variables, jax.random.PRNGKey(1))
    scores = jax.jit(lambda s: direction.held_out_scores(actor, vcfg, s, val, jax.random.PRNGKey(0)))(state)
    views = jax.jit(lambda k: direction.sample_views(actor, val, k, vcfg.batch, vcfg.near_share))(jax.random.PRNGKey(0))
    near = np.asarray(views.distance) < actor.env.config.success_distance
    for obs, suffix in ((views.obs, ""), (direction.with_other_goals(views.obs), "_other_goal")):
        logit = np.asarray(jax.jit(lambda s, o: direction.predict(actor, vcfg, s.variables, s.head, o))(state, obs))[:, 2]
        np.testing.assert_allclose(scores[f"vis_pretrain/val_near_accuracy{suffix}"], np.mean((logit > 0) == near))
    assert {"vis_pretrain/val_within_45deg_other_goal", "vis_pretrain/val_near_accuracy_other_goal"} <= set(scores)


def test_the_policy_head_is_the_pretrained_heads_cos_sin():
    width, d = 8, 6
    head = direction.DirectionHead(width, 3).init(jax.random.PRNGKey(0), jnp.zeros((1, 2 * d)))
    variables = {"params": {"visual_encoder": {"w": jnp.ones(3)}}, "batch_stats": {}}
    kept = direction.with_policy_head(variables, head)
    assert kept["params"]["visual_encoder"] is variables["params"]["visual_encoder"] and "direction_head" not in variables["params"]
    x = jax.random.normal(jax.random.PRNGKey(1), (5, 2 * d))
    np.testing.assert_allclose(direction.DirectionHead(width).apply({"params": kept["params"]["direction_head"]}, x),
                               direction.DirectionHead(width, 3).apply(head, x)[:, :2], rtol=1e-6)


def test_with_direction_near_the_policy_keeps_the_heads_near_logit_too():
    width, d = 8, 6
    head = direction.DirectionHead(width, 3).init(jax.random.PRNGKey(0), jnp.zeros((1, 2 * d)))
    kept = direction.with_policy_head({"params": {}}, head, keep_near=True)["params"]["direction_head"]
    chex.assert_trees_all_equal(kept, head["params"])
    x = jax.random.normal(jax.random.PRNGKey(1), (5, 2 * d))
    out = direction.DirectionHead(width, 3).apply({"params": kept}, x)
    np.testing.assert_allclose(out, direction.DirectionHead(width, 3).apply(head, x), rtol=1e-6)


def test_direction_near_needs_direction_input_and_the_near_target():
    near = ("vis_pretrain.near_coef=1.0", "vis_pretrain.near_share=0.5")
    with pytest.raises(ValueError, match="agent.direction_input=true too"):
        tiny_config("agent.direction_near=true", *JOB[4:], *near)
    with pytest.raises(ValueError, match="vis_pretrain.near_coef > 0"):
        tiny_config("agent.direction_input=true", "agent.direction_near=true", *JOB[4:], "agent.direction_width=8")
    cfg = tiny_config("agent.direction_input=true", "agent.direction_near=true", *JOB[4:], *near,
                      "agent.direction_width=8")
    assert cfg.agent.direction_near and cfg.vis_pretrain.near_coef == 1.0


def test_direction_input_needs_the_pretraining_that_fits_its_head():
    with pytest.raises(ValueError, match="vis_pretrain.steps > 0"):
        tiny_config("agent.direction_input=true", "vis_pretrain.steps=0")
    with pytest.raises(ValueError, match="vis_pretrain.head_width"):
        tiny_config("agent.direction_input=true", "vis_pretrain.steps=2", "vis_pretrain.head_width=16")
    assert tiny_config("agent.direction_input=true", *JOB[4:], "agent.direction_width=8").agent.direction_input


@pytest.mark.slow  # compiles a BC update (the direction update and scores are cached by the tests above)
def test_the_job_pretrains_f_vis_once_before_bc_and_not_on_resume(tmp_path, monkeypatch):
    """... and with agent.direction_input the policy keeps the pretrained head, which BC leaves as it is."""
    calls, heads, real = [], [], direction.pretrain_direction

    def spy(actor, vcfg, env_params, variables, key, log=None, held_out=None):
        calls.append(vcfg.steps)
        out, head = real(actor, vcfg, env_params, variables, key, log, held_out)
        heads.append(head)
        changed = jax.tree_util.tree_map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))),
                                         out["params"]["visual_encoder"], variables["params"]["visual_encoder"])
        assert any(jax.tree_util.tree_leaves(changed))
        return out, head

    monkeypatch.setattr(job_lib.direction, "pretrain_direction", spy)
    cfg = tiny_config(*JOB, "agent.direction_input=true", "agent.direction_width=8")
    assert job_lib.run(cfg, tmp_path, tensorboard=False, stop_after=1) is None
    assert calls == [2]
    first = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[0])  # BC's first record
    assert first["step"] == 1 and 0.0 <= first["vis_pretrain/within_45deg"] <= 1.0
    assert first["vis_pretrain/loss"] >= 0.0 and first["vis_pretrain/wall_s"] > 0.0
    assert first["vis_pretrain/val_loss"] >= 0.0 and 0.0 <= first["vis_pretrain/val_within_45deg"] <= 1.0
    variables, _ = job_lib.run(cfg, tmp_path, resume=True, tensorboard=False)  # BC resumes from update 1
    assert calls == [2]
    assert_finite_tree(variables)
    kept = direction.with_policy_head({"params": {}}, heads[0])["params"]["direction_head"]
    chex.assert_trees_all_equal(variables["params"]["direction_head"], kept)


@pytest.mark.slow
def test_held_out_scores_are_the_heads_scores_on_the_views_of_the_given_episodes(setup):
    cfg, actor, _, _, variables, programs = setup
    state = direction.new_state(actor, cfg.vis_pretrain, variables, jax.random.PRNGKey(1))
    scores = programs.held_out(state)  # on the val pool's views of key 0
    views = programs.views(jax.random.PRNGKey(0))
    obs, offset = views.obs, views.offset
    pred = jax.jit(lambda s, o: direction.predict(actor, cfg.vis_pretrain, s.variables, s.head, o))(state, obs)
    error = np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(pred[:, 1], pred[:, 0]) - offset)))))
    np.testing.assert_allclose(scores["vis_pretrain/val_within_45deg"], np.mean(error < 45.0))
    np.testing.assert_allclose(scores["vis_pretrain/val_loss"], float(losses.bearing_loss(pred, offset)), rtol=1e-6)
    other = direction.with_other_goals(obs)
    np.testing.assert_array_equal(other.goal.rgb[1:], obs.goal.rgb[:-1])
    np.testing.assert_array_equal(other.current.rgb, obs.current.rgb)
    blind = jax.jit(lambda s, o: direction.predict(actor, cfg.vis_pretrain, s.variables, s.head, o))(state, other)
    np.testing.assert_allclose(scores["vis_pretrain/val_within_45deg_other_goal"],
                               float(direction.within_45deg(blind, offset)))
