"""Learning, shown: behaviour cloning on a trivial scene beats the random policy by a wide margin."""

from __future__ import annotations

import jax
import pytest

from memonav_jax import world
from memonav_jax.acting.actor import Actor
from memonav_jax.evaluate.batch import evaluate_pool
from memonav_jax.train import bc
from memonav_jax.train import job as job_lib
from memonav_jax.train.state import new_train_state
from tests.helpers import tiny_config

pytestmark = pytest.mark.slow

UPDATES = 600


def test_bc_success_rises_well_above_the_random_policy():
    cfg = tiny_config("bc.num_envs=16", "bc.clip_len=24", "bc.lr=3e-3", "env.max_steps=40", "agent.dropout=0.0")
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    bank = world.scene_bank(cfg, "train")
    train_params = world.episode_params(env, bank, "1goal_easy", 32, 0)
    eval_params = world.episode_params(env, bank, "1goal_easy", 32, 1)
    variables = job_lib.fresh_policy(cfg, jax.random.PRNGKey(0))
    loc = job_lib.fresh_loc(actor, cfg, jax.random.PRNGKey(1))
    state = new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), jax.random.PRNGKey(2))
    # the untrained actor's logits are ~0 (orthogonal init, gain 0.01): sampling from it is the random policy
    random_policy = evaluate_pool(actor, state.variables, loc, eval_params, jax.random.PRNGKey(5))["success"].mean()
    update = jax.jit(lambda p, s: bc.bc_update(actor, cfg.bc, p, s))
    for _ in range(UPDATES):
        state, metrics = update(train_params, state)
    assert float(metrics["bc/accuracy"]) > 0.7
    trained = evaluate_pool(actor, state.variables, loc, eval_params, jax.random.PRNGKey(5), greedy=True)
    assert trained["success"].mean() >= random_policy + 0.15, (trained["success"].mean(), random_policy)
