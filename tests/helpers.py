"""Shared test helpers: the tiniest training config, and a "does not smoke" check."""

from __future__ import annotations

import jax
import numpy as np

from memonav_jax.config import load_config

TINY = [
    "env.panorama.height=8", "env.panorama.width=32", "env.max_steps=40",
    "scenes.source=room", "scenes.num_boxes=8", "scenes.room_size=4.0",
    "pool.kind=1goal_easy", "pool.size=16", "pool.refresh_every=100",
    "agent.embed_dim=16", "agent.hidden=16", "agent.capacity=8", "agent.vis_base_width=4",
    "agent.loc_base_width=4", "agent.ffn=16", "agent.heads=2", "agent.action_embed=4",
    "agent.max_degree=3", "agent.vis_blocks=[1]", "agent.graph_layers=1", "agent.lstm_layers=1",
    "pretrain.steps=2", "pretrain.batch=8", "pretrain.eval_every=2", "pretrain.eval_queries=8",
    "bc.updates=2", "bc.num_envs=4", "bc.clip_len=6",
    "dagger.updates=2", "dagger.num_envs=4", "dagger.rollout_len=5", "dagger.beta_updates=2",
    "ppo.updates=2", "ppo.num_envs=4", "ppo.rollout_len=5", "ppo.minibatches=2",
    "eval.every=1000", "eval.episodes=4", "eval.kind=1goal_easy",
    "run.log_every=1", "run.checkpoint_every=1",
]


def tiny_config(*overrides: str):
    """The smallest config that exercises every stage (8×32 panoramas, one 4 m room, one F_vis stage,
    one GATv2 and one LSTM layer: the tests are bound by XLA compiling their programs, and the
    agent's tests stack the paper's layer counts)."""
    return load_config("configs/quick.yaml", TINY + list(overrides))


def assert_finite_tree(tree) -> None:
    """Does not smoke: every leaf is finite."""
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64))), "non-finite value"


def assert_trees_equal(a, b) -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
