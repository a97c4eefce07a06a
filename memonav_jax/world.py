"""Builds what a job trains and evaluates on: scene banks, the env and episode pools."""

from __future__ import annotations

import dataclasses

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
    elif sc.source == "mjcf":
        bank = stack_scenes(_mjcf_bank(sc))
    else:
        from memonav_jax.env.scenes import procedural

        count = sc.train_count if split == "train" else sc.val_count
        bank = procedural.load_bank(split, count, num_boxes=sc.num_boxes)
    return jax.tree_util.tree_map(jax.numpy.asarray, bank)


def _mjcf_bank(sc) -> list[Scene]:
    """The scenes of `scenes.paths`; a scene that cannot be used is a ConfigError naming the file."""
    from memonav_jax import configlib
    from memonav_jax.env.scenes.source import mjcf_scenes

    try:
        return mjcf_scenes(sc.paths, sc.num_boxes, sc.start)[0]
    except (ValueError, FileNotFoundError) as err:  # MJCFSceneError is a ValueError
        raise configlib.ConfigError(f"scenes.paths: {err}") from err


def make_env(cfg: Config, noise: bool | None = None) -> NavEnv:
    """The env of `cfg`; `noise` True/False overrides `env.motion.noise` (actuation noise)."""
    env_cfg = cfg.env
    if noise is not None:
        env_cfg = dataclasses.replace(env_cfg, motion=dataclasses.replace(env_cfg.motion, noise=noise))
    return NavEnv(env_cfg, cfg.scenes.num_boxes)


def episode_params(env: NavEnv, bank: Scene, kind: str, count: int, seed: int) -> EnvParams:
    """Env params over a freshly sampled pool of `count` episodes of `kind` on `bank`."""
    _, pool = episodes.sample_pool(bank, kind, count, seed)
    return build_params(env, bank, pool)


def pool_seed(run_seed: int, round_index: int, purpose: int = 0) -> int:
    """Deterministic seed of pool `round_index` (so a resumed run rebuilds the same pools)."""
    return int(np.random.SeedSequence([run_seed, purpose, round_index]).generate_state(1)[0])


def dataset_env(env: NavEnv, path: str) -> NavEnv:
    """The env for the scenes of dataset file `path`: `env` when its box count is the file's,
    else an env of the same config with the file's box count (scenes come from the file)."""
    from memonav_jax.env.episodes.dataset import dataset_num_boxes

    num_boxes = dataset_num_boxes(path)
    return env if num_boxes == env.num_boxes else NavEnv(env.config, num_boxes)


def dataset_actor(actor, path: str):
    """`actor` (an `acting.actor.Actor`) with the env of dataset file `path` (`dataset_env`)."""
    env = dataset_env(actor.env, path)
    if env is actor.env:
        return actor
    from memonav_jax.acting.actor import Actor

    return Actor(env, actor.cfg, actor.mesh)


def dataset_params(env: NavEnv, path: str, limit: int | None = None):
    """(episodes, env params) of a JSON episode dataset, its scenes rebuilt from the file's
    "scenes" record (generated procedural houses, the room, or the MJCF files it names).

    `env` must have the file's box count (`dataset_env`).  Raises `episodes.EpisodeError` naming
    the bad episode when the file does not validate, or saying why its scenes cannot be rebuilt.
    """
    from memonav_jax.env.episodes.dataset import dataset_scene_lookup

    lookup = dataset_scene_lookup(path)
    cache: dict[int, Scene] = {}

    def remember(scene_id: int):
        scene = lookup(scene_id)
        if scene is not None:
            cache[scene_id] = scene
        return scene

    eps = episodes.load_dataset(path, remember)[:limit]
    ids = sorted({e.scene_id for e in eps})
    bank = jax.tree_util.tree_map(np.asarray, stack_scenes([cache[i] for i in ids]))
    if bank.num_boxes != env.num_boxes:
        raise episodes.EpisodeError(f"{path}: its scenes have {bank.num_boxes} box slots but the env was built for "
                                    f"{env.num_boxes}; build it with world.dataset_env")
    pool = episodes.build_pool(eps, {sid: k for k, sid in enumerate(ids)}, bank, max(len(e.goals) for e in eps))
    return eps, build_params(env, bank, pool)
