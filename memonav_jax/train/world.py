"""Builds what a job trains and evaluates on: scene banks, the env and episode pools."""

from __future__ import annotations

import jax
import numpy as np

from memonav_jax.config import Config
from memonav_jax.env import episodes
from memonav_jax.env.navenv import EnvParams, NavEnv, build_params
from memonav_jax.env.scene import Scene, stack_scenes
from memonav_jax.env.simple_scenes import box_room


def scene_bank(cfg: Config, split: str) -> Scene:
    """The bank of `split` ("train" | "val" | "test") named by `cfg.scenes`."""
    sc = cfg.scenes
    if sc.source == "room":
        room = box_room((sc.room_size, sc.room_size), num_boxes=sc.num_boxes, scene_id=0)
        return jax.tree_util.tree_map(np.asarray, stack_scenes([room]))
    from memonav_jax.env import scenes

    count = sc.train_count if split == "train" else sc.val_count
    return scenes.load_bank(split, count, num_boxes=sc.num_boxes)


def make_env(cfg: Config) -> NavEnv:
    return NavEnv(cfg.env, cfg.scenes.num_boxes)


def episode_params(env: NavEnv, bank: Scene, kind: str, count: int, seed: int) -> EnvParams:
    """Env params over a freshly sampled pool of `count` episodes of `kind` on `bank`."""
    _, pool = episodes.sample_pool(bank, kind, count, seed)
    return build_params(env, bank, pool)


def pool_seed(run_seed: int, round_index: int, purpose: int = 0) -> int:
    """Deterministic seed of pool `round_index` (so a resumed run rebuilds the same pools)."""
    return int(np.random.SeedSequence([run_seed, purpose, round_index]).generate_state(1)[0])
