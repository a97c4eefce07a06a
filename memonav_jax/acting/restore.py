"""Reads a trained policy back from a run directory (for evaluation, export and pictures)."""

from __future__ import annotations

from pathlib import Path

import jax

from memonav_jax import configlib, world
from memonav_jax.acting.actor import Actor
from memonav_jax.checkpoint import Checkpointer, CheckpointError
from memonav_jax.config import Config


def checkpoint_dir(path: str | Path) -> Path:
    """Accepts a run directory or its `checkpoints/` folder."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path} does not exist; pass a run directory written by python -m memonav_jax.train")
    return path if path.name == "checkpoints" else path / "checkpoints"


def load_policy(path: str | Path, step: int | None = None, overrides: list[str] | tuple[str, ...] = ()):
    """(config, actor, policy variables, F_loc variables) of a run's checkpoint.

    `overrides` (dotted keys) adjust the saved config, e.g. evaluation-time noise or forgetting.
    """
    ckpt = Checkpointer(checkpoint_dir(path), create=False)
    item, meta, _ = ckpt.restore_policy(step)
    if "config" not in meta:
        raise CheckpointError(f"checkpoint in {ckpt.directory} carries no config")
    cfg = configlib.apply_overrides(configlib.from_dict(Config, meta["config"]), list(overrides))
    actor = Actor(world.make_env(cfg), cfg.agent)
    to_device = lambda tree: jax.tree_util.tree_map(jax.numpy.asarray, tree)
    return cfg, actor, to_device(item["variables"]), to_device(item["loc_variables"])
