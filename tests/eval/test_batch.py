"""Batch evaluation: metrics from env/metrics.py, and the STOP diagnostics of two policies whose
behaviour is known (always STOP, never STOP), computed by hand from the episodes' start distances."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import world
from memonav_jax.acting.actor import Actor
from memonav_jax.env import metrics
from memonav_jax.env.navenv import STOP
from memonav_jax.evaluate import batch, behaviour
from memonav_jax.train import job
from tests.eval.test_trajectory import with_stop_bias
from tests.helpers import tiny_config

EPISODES = 6
pytestmark = pytest.mark.slow  # two jitted evaluations of 8 steps: about a minute on 2 cores


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config("env.max_steps=8")
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    params = world.episode_params(env, world.scene_bank(cfg, "val"), "1goal_easy", EPISODES, seed=3)
    variables = job.fresh_policy(cfg, jax.random.PRNGKey(0))
    loc = job.fresh_loc(actor, cfg, jax.random.PRNGKey(1))
    run = lambda bias: batch.evaluate_pool(actor, with_stop_bias(variables, bias), loc, params,
                                           jax.random.PRNGKey(2), chunk=4, greedy=True)
    ids = jnp.arange(EPISODES)
    reset_to = jax.jit(jax.vmap(env.reset_to, in_axes=(None, 0, 0)))  # op by op, each of its ops compiles anew
    start = reset_to(params, ids, jax.random.split(jax.random.PRNGKey(0), EPISODES))
    return dict(cfg=cfg, params=params, stopping=run(30.0), walking=run(-30.0),
                start_distance=np.asarray(start.episode.distance, np.float64))


def test_metrics_are_the_metrics_module_on_the_latched_measures(setup):
    res, pool = setup["walking"], jax.device_get(setup["params"].pool)
    scores = metrics.episode_metrics(metrics.EpisodeBatch(
        num_goals=np.asarray(pool.num_goals), goals_reached=res["goals_reached"], path_length=res["path_length"],
        leg_lengths=np.asarray(pool.leg_geodesic), steps=res["steps"]))
    for name, key in batch.RESULT_NAMES.items():
        np.testing.assert_allclose(res[name], scores[key], err_msg=name)


def test_always_stop_diagnostics_by_hand(setup):
    # every episode calls STOP once, at step 0, where it stands: at its start distance d0
    res, d0, radius = setup["stopping"], setup["start_distance"], setup["cfg"].env.success_distance
    assert res["steps"].tolist() == [1] * EPISODES and res["ended_by_stop"].all()
    np.testing.assert_allclose(res["stop_distance"], d0, rtol=1e-6)
    out = batch.stop_summary(res)
    near = d0 < radius
    assert out["stop/calls"] == EPISODES and out["stop/near"] == near.sum()
    assert out["stop/precision"] == pytest.approx(near.mean())
    assert out["stop/recall"] == (1.0 if near.any() else None)
    steps = np.histogram(d0, bins=[0, 0.5, 1, 2, np.inf])[0]
    for bucket, count in zip(metrics.DISTANCE_BUCKETS, steps):
        assert out[f"stop/steps_{bucket}"] == count
        expected = None if count == 0 else 1.0
        assert out[f"stop/freq_{bucket}"] == expected
        assert out[f"stop/p_stop_{bucket}"] == (None if count == 0 else pytest.approx(1.0))
    assert out["stop/stops"] == EPISODES and out["stop/distance_mean"] == pytest.approx(d0.mean(), rel=1e-5)
    for q in metrics.STOP_PERCENTILES:
        assert out[f"stop/distance_p{q}"] == pytest.approx(np.percentile(d0, q), rel=1e-5)
    expected_counts = np.zeros((EPISODES, 4), int)
    expected_counts[:, STOP] = 1
    np.testing.assert_array_equal(res["action_counts"], expected_counts)
    assert res["blocked_forwards"].tolist() == [0] * EPISODES and res["turn_reversals"].tolist() == [0] * EPISODES
    assert behaviour.end_reasons(res["ended_by_stop"], res["steps"], 8).tolist() == ["stop"] * EPISODES


def test_never_stop_diagnostics(setup):
    res = setup["walking"]
    out = batch.stop_summary(res)
    assert out["stop/calls"] == 0 and out["stop/precision"] is None and not res["ended_by_stop"].any()
    assert out["stop/stops"] == 0 and out["stop/distance_p50"] is None
    # every step of every episode falls in one bucket; P(STOP) = e^-30 / (e^-30 + 3) ≈ 0 there
    assert sum(out[f"stop/steps_{b}"] for b in metrics.DISTANCE_BUCKETS) == res["steps"].sum()
    assert all(out[f"stop/p_stop_{b}"] in (None, pytest.approx(0.0, abs=1e-9)) for b in metrics.DISTANCE_BUCKETS)
    assert out["stop/recall"] == (None if out["stop/near"] == 0 else 0.0)
    # every step is counted once; an episode that never stops runs into the 8-step limit
    np.testing.assert_array_equal(res["action_counts"].sum(axis=1), res["steps"])
    assert (res["action_counts"][:, STOP] == 0).all() and (res["blocked_forwards"] <= res["action_counts"][:, 1]).all()
    assert (res["turn_reversals"] <= res["action_counts"][:, 2:].sum(axis=1)).all()
    assert behaviour.end_reasons(res["ended_by_stop"], res["steps"], 8).tolist() == ["step_limit"] * EPISODES
    table = metrics.stop_markdown_table({"walk": out})
    assert table.splitlines()[-1].startswith("| walk | – | ")


def test_the_expert_reaches_every_easy_goal_and_stops_once(setup):
    cfg = tiny_config("env.max_steps=60")
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    res = batch.evaluate_pool(actor, None, None, setup["params"], jax.random.PRNGKey(2), chunk=EPISODES,
                              expert=True)
    assert res["success"].tolist() == [1.0] * EPISODES and res["ended_by_stop"].all()
    assert res["action_counts"][:, STOP].tolist() == [1] * EPISODES
    out = batch.stop_summary(res)
    assert out["stop/precision"] == 1.0 and out["stop/recall"] == 1.0
    assert (res["nodes"] == 0).all()  # no policy ran, so no memory was built
