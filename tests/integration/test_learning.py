"""Learning, shown: on the trivial 4 m room the imitation recipe (random-phase BC with STOP
up-weighted, then DAgger) finds its goal, and stops near it rather than by a clock."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
import pytest

from memonav_jax import world
from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor
from memonav_jax.env import metrics
from memonav_jax.env.geodesic import STOP
from memonav_jax.evaluate.batch import evaluate_pool
from memonav_jax.train import bc, dagger, direction, pretrain
from memonav_jax.train import job as job_lib
from memonav_jax.train.state import new_train_state
from tests.helpers import tiny_config

BC_UPDATES, DAGGER_UPDATES = 300, 50
TRAIN_EPISODES = 512  # with 64, BC memorises the goals (docs/RESULTS.md)
EVAL_STEPS = 40
# The test runs the recipe shorter, to fit CI: greedy SR 0.88, 0.09 with shuffled goals, P(STOP)
# 0.53 within 1 m and 0.003 beyond 2 m (2-core CPU); 300 pretraining steps, 150 BC and 20 DAgger
# updates give SR 0.47 (docs/RESULTS.md).
TEST_VIS_STEPS, TEST_BC_UPDATES, TEST_DAGGER_UPDATES = 400, 200, 30


# F_vis wide enough to read the goal's direction (base 4 / 16-d does not: docs/RESULTS.md),
# pretrained on it (`vis_pretrain`), then frozen through BC and DAgger (trained on by BC, it loses
# the direction within 50 updates), with the bearing head trained in BC.
DIRECTION_VISION = ("agent.vis_base_width=16", "agent.embed_dim=64", "agent.hidden=64", "agent.ffn=64",
                    "vis_pretrain.steps=750", "agent.bearing_head=true", "bc.bearing_coef=3.0",
                    "bc.vis_lr_scale=0", "dagger.vis_lr_scale=0")
# The recipe's F_vis before it: tiny, trained by BC alone (docs/RESULTS.md's earlier rows).
NARROW_VISION = ("agent.vis_base_width=4", "agent.embed_dim=16", "agent.hidden=16", "agent.ffn=16",
                 "vis_pretrain.steps=0", "agent.bearing_head=false", "bc.bearing_coef=0",
                 "bc.vis_lr_scale=1", "dagger.vis_lr_scale=1")


def recipe_config(*overrides: str):
    """The trivial-room recipe: tiny nets but F_vis (`DIRECTION_VISION`), 4 m room, random-phase BC
    (STOP 3×), then DAgger with β held at 0.25 or more and no critic term (its loss on unscaled
    returns undoes the BC policy).  F_vis has two stages, so an 8×32 panorama leaves a 1×4 map (four
    stages leave 1×1, a near global pool that loses the goal's direction: docs/RESULTS.md)."""
    return tiny_config("agent.vis_blocks=[1,1]", "agent.graph_layers=3", "agent.lstm_layers=2", "bc.num_envs=16", "bc.clip_len=24", "bc.lr=3e-3", "bc.stop_weight=3.0",
                       "dagger.num_envs=16", "dagger.rollout_len=24", "dagger.lr=3e-4", "dagger.beta_updates=50",
                       "dagger.beta_end=0.25", "dagger.value_coef=0.0", "dagger.noise=false", f"env.max_steps={EVAL_STEPS}",
                       "agent.dropout=0.0", *DIRECTION_VISION, *overrides)


def recipe_setup(cfg, train_episodes: int = TRAIN_EPISODES, pretrain_steps: int = 0, log=None):
    """(actor, training pool, 32-episode eval pool, BC train state, F_loc variables) of `cfg`;
    F_vis pretrained on the goal's direction for cfg.vis_pretrain.steps (`train.direction`); F_loc
    random, or trained contrastively for `pretrain_steps` steps on the room."""
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    bank = world.scene_bank(cfg, "train")
    train_params = world.episode_params(env, bank, "1goal_easy", train_episodes, 0)
    eval_params = world.episode_params(env, bank, "1goal_easy", 32, 1)
    variables = job_lib.fresh_policy(cfg, jax.random.PRNGKey(0))
    if cfg.vis_pretrain.steps:
        report = log and (lambda step, m: log(f"vis_pretrain {step}: loss {m['vis_pretrain/loss']:.3f}, "
                                              f"within 45° {m['vis_pretrain/within_45deg']:.2f}"))
        variables, _ = direction.pretrain_direction(actor, cfg.vis_pretrain, train_params, variables,
                                                 jax.random.PRNGKey(9), log=report)
    loc = pretrained_loc(cfg, actor, bank, job_lib.fresh_loc(actor, cfg, jax.random.PRNGKey(1)), pretrain_steps)
    state = new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), jax.random.PRNGKey(2))
    return actor, train_params, eval_params, state, loc


def pretrained_loc(cfg, actor, bank, loc, steps: int):
    """F_loc variables after `steps` contrastive steps (`train.pretrain`) on `bank`'s views."""
    if steps == 0:
        return loc
    optimizer = optax.adam(cfg.pretrain.lr)
    state = pretrain.PretrainState(loc, optimizer.init(loc), jnp.int32(0), jax.random.PRNGKey(8))
    update = jax.jit(lambda s: pretrain.pretrain_update(actor.loc_net, optimizer, cfg.pretrain, cfg.env.panorama,
                                                        bank, s))
    for _ in range(steps):
        state, _ = update(state)
    return state.variables


def train_bc(cfg, actor, params, state, updates: int = BC_UPDATES, log=None, window: int = 100):
    """`updates` BC updates on expert clips of `params`' pool -> (state, metrics averaged over the
    last `window` updates)."""
    # jitted: the same streams (bitwise) as op by op, which compiles each of their hundreds of ops anew
    streams = jax.jit(lambda p, k: bc.initial_streams(actor, cfg.bc, p, k))(params, jax.random.PRNGKey(3))
    bc_step = jax.jit(lambda s, c: bc.bc_update(actor, cfg.bc, params, s, c))
    total = None
    for i in range(updates):
        state, streams, metrics = bc_step(state, streams)
        if i >= updates - window:
            total = metrics if total is None else jax.tree_util.tree_map(jnp.add, total, metrics)
        if log and (i % 100 == 0 or i == updates - 1):
            log(f"bc {i}: accuracy {float(metrics['bc/accuracy']):.3f}")
    return state, jax.tree_util.tree_map(lambda x: x / min(window, updates), total)


def train_dagger(cfg, actor, params, state, updates: int = DAGGER_UPDATES, log=None):
    """`updates` DAgger updates from the BC policy (fresh optimizer) -> (state, last metrics)."""
    state = new_train_state(state.variables, state.loc_variables, dagger.dagger_optimizer(cfg.dagger),
                            jax.random.PRNGKey(4))
    streams = jax.jit(lambda k: dagger.rehearsal_streams(actor, cfg.dagger, params, k))(jax.random.PRNGKey(5))
    carry = dagger.DAggerCarry(rollout=initial_carry(actor, params, jax.random.PRNGKey(5), cfg.dagger.num_envs),
                               streams=streams)
    dagger_step = jax.jit(lambda s, c: dagger.dagger_update(actor, cfg.dagger, params, s, c))
    for i in range(updates):
        state, carry, metrics = dagger_step(state, carry)
        if log and (i % 25 == 0 or i == updates - 1):
            log(f"dagger {i}: accuracy {float(metrics['dagger/accuracy']):.3f}, "
                f"wrong STOPs {float(metrics['dagger/wrong_stops']):.0f}")
    return state, metrics


@functools.partial(jax.jit, static_argnums=(0, 3))
def initial_carry(actor, params, key, num_envs: int):
    """`actor.initial_carry`, jitted: the same arrays (bitwise) as op by op, which compiles each of
    the reset's and first render's hundreds of ops anew."""
    return actor.initial_carry(params, key, num_envs)


@functools.partial(jax.jit, static_argnums=0)
def _learner_rollout(actor, variables, loc_variables, params, carry):
    """The policy's own sampled rollout of EVAL_STEPS steps (wrong STOPs end the episode): one
    program for every policy and pool of the same shapes."""
    return imitation.learner_segment(actor, variables, loc_variables, params, carry, jax.random.PRNGKey(7),
                                     EVAL_STEPS, 0.0, "end")


def stop_probability_by_distance(actor, state, params) -> dict:
    """stop/... diagnostics of the policy's own rollouts (no expert action executed)."""
    carry = initial_carry(actor, params, jax.random.PRNGKey(6), params.num_episodes)
    _, segment, _, _ = _learner_rollout(actor, state.variables, state.loc_variables, params, carry)
    distance = imitation.segment_distance(actor, params, segment.records)
    return metrics.stop_diagnostics(segment.stop_prob, segment.learner_action == STOP, distance,
                                    actor.env.config.success_distance, jnp.ones_like(distance, bool))


def with_shuffled_goals(params):
    """`params` with episode i given episode i+1's goal panoramas (the goal positions unchanged):
    a policy that navigates by its goal image loses success here; one that ignores it does not."""
    roll = lambda images: jnp.roll(images, 1, axis=0)
    return params.replace(goal_rgb=roll(params.goal_rgb), goal_depth=roll(params.goal_depth))


def pooled(diag: dict, buckets: tuple[str, ...]) -> float:
    steps = sum(float(diag[f"stop/steps_{b}"]) for b in buckets)
    return sum(float(diag[f"stop/p_stop_{b}"]) * float(diag[f"stop/steps_{b}"]) for b in buckets) / max(steps, 1.0)


@pytest.mark.slow
def test_the_recipe_finds_the_goal_by_recognising_it():
    cfg = recipe_config(f"vis_pretrain.steps={TEST_VIS_STEPS}")
    actor, train_params, eval_params, state, loc = recipe_setup(cfg)
    state, bc_metrics = train_bc(cfg, actor, train_params, state, updates=TEST_BC_UPDATES)
    assert float(bc_metrics["bc/accuracy"]) > 0.7
    state, _ = train_dagger(cfg, actor, train_params, state, updates=TEST_DAGGER_UPDATES)
    greedy = evaluate_pool(actor, state.variables, loc, eval_params, jax.random.PRNGKey(5), greedy=True)
    success = float(greedy["success"].mean())
    shuffled = evaluate_pool(actor, state.variables, loc, with_shuffled_goals(eval_params), jax.random.PRNGKey(5),
                             greedy=True)
    blind = float(shuffled["success"].mean())  # what walking and stopping gives without the right goal
    diag = stop_probability_by_distance(actor, state, eval_params)
    near, far = pooled(diag, ("lt_0.5m", "0.5_1m")), pooled(diag, ("gt_2m",))
    numbers = {"success": success, "shuffled_goals": blind, "p_stop_near": near, "p_stop_far": far}
    assert success >= 0.5, numbers
    assert success >= blind + 0.15, numbers
    assert near >= 3 * far, numbers
