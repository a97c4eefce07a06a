"""Builds what a job trains and evaluates on: scene banks, the env and episode pools."""

from __future__ import annotations

import jax
import numpy as np

from memonav_jax.config import Config
from memonav_jax.env import episodes
from memonav_jax.env.navenv import EnvParams, NavEnv, build_params
from memonav_jax.env.scenes.scene import Scene, stack_scenes
from memonav_jax.env.scenes.simple import box_room


def scene_bank(cfg: Config, split: str) -> Scene:
    """The bank of `split` ("train" | "val" | "test") named by `cfg.scenes`, as device arrays."""
    sc = cfg.scenes
    if sc.source == "room":
        bank = stack_scenes([box_room((sc.room_size, sc.room_size), num_boxes=sc.num_boxes, scene_id=0)])
    else:
        from memonav_jax.env.scenes import procedural

        count = sc.train_count if split == "train" else sc.val_count
        bank = procedural.load_bank(split, count, num_boxes=sc.num_boxes)
    return jax.tree_util.tree_map(jax.numpy.asarray, bank)


def make_env(cfg: Config) -> NavEnv:
    return NavEnv(cfg.env, cfg.scenes.num_boxes)


def episode_params(env: NavEnv, bank: Scene, kind: str, count: int, seed: int) -> EnvParams:
    """Env params over a freshly sampled pool of `count` episodes of `kind` on `bank`."""
    _, pool = episodes.sample_pool(bank, kind, count, seed)
    return build_params(env, bank, pool)


def pool_seed(run_seed: int, round_index: int, purpose: int = 0) -> int:
    """Deterministic seed of pool `round_index` (so a resumed run rebuilds the same pools)."""
    return int(np.random.SeedSequence([run_seed, purpose, round_index]).generate_state(1)[0])


def dataset_params(env: NavEnv, path: str, num_boxes: int, limit: int | None = None):
    """(episodes, env params) of a JSON episode dataset, its scenes generated (or read from cache).

    Raises `episodes.EpisodeError` naming the bad episode when the file does not validate.
    """
    from memonav_jax.env.scenes import procedural

    cache: dict[int, Scene] = {}

    def lookup(scene_id: int):
        if scene_id < 0:
            return None
        if scene_id not in cache:
            cache[scene_id] = procedural.generate_scene(scene_id, num_boxes)
        return cache[scene_id]

    eps = episodes.load_dataset(path, lookup)[:limit]
    ids = sorted({e.scene_id for e in eps})
    bank = jax.tree_util.tree_map(np.asarray, stack_scenes([cache[i] for i in ids]))
    pool = episodes.build_pool(eps, {sid: k for k, sid in enumerate(ids)}, bank, max(len(e.goals) for e in eps))
    return eps, build_params(env, bank, pool)
