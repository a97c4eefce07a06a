"""A tiny fake run directory for the tools' and the evaluate CLI's end-to-end tests: an untrained
quick.yaml-sized policy (STOP pushed down, so every episode walks to max_steps) saved as a BC
checkpoint, and a 2-episode 1goal_easy dataset on one procedural house."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from memonav_jax import configlib, world
from memonav_jax.acting.actor import Actor
from memonav_jax.checkpoint import Checkpointer
from memonav_jax.config import load_config
from memonav_jax.env import episodes, scenes
from memonav_jax.train import job

ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_STEPS = 16
NUM_BOXES = 16
CONFIG = [f"env.max_steps={MAX_STEPS}", f"scenes.num_boxes={NUM_BOXES}", "agent.similarity_threshold=0.99",
          "agent.vis_blocks=[1, 1, 1, 1]", "agent.graph_layers=1"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def walking_policy(cfg, actor):
    """Untrained variables whose STOP logit is pushed down, so every episode runs to max_steps."""
    # jitted init with an rbg key compiles in a third of the time of eager / threefry init
    variables = jax.jit(job.fresh_policy, static_argnums=0)(cfg, jax.random.key(0, impl="rbg"))
    loc_variables = jax.jit(lambda k: job.fresh_loc(actor, cfg, k))(jax.random.key(1, impl="rbg"))
    params = jax.tree_util.tree_map(lambda x: x, variables["params"])
    params["actor"]["bias"] = jnp.array([-30.0, 0.0, 0.0, 0.0], jnp.float32)
    return {**variables, "params": params}, loc_variables


def write_fake_run(root: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
    """(run directory with one BC checkpoint, the dataset file), written under `root`."""
    cfg = load_config(str(ROOT / "configs" / "quick.yaml"), CONFIG)
    actor = Actor(world.make_env(cfg), cfg.agent)
    variables, loc_variables = walking_policy(cfg, actor)
    meta = {"stage": "bc", "stage_update": 1, "completed": True, "config": configlib.to_dict(cfg)}
    Checkpointer(root / "run" / "checkpoints").save(1, {"update": np.int32(1)}, meta,
                                                    policy={"variables": variables, "loc_variables": loc_variables})
    house_ids = scenes.scene_ids("val", 1)  # by id, so the file records how to rebuild its house
    dataset = episodes.make_dataset(house_ids, "1goal_easy", 2, seed=0, split="val", num_boxes=NUM_BOXES)
    episodes.save_dataset(dataset, str(root / "val_easy.json"))
    return root / "run", root / "val_easy.json"
