"""Pretrained encoders shared between runs: F_loc after the `pretrain` stage and F_vis after
`vis_pretrain`, written at BC's start as `encoders.msgpack` (+ `encoders.json`: the config that
made them and vis_pretrain's scores).

Neither pretraining reads the memory or the policy: F_vis starts from the same initialisation in
every variant and F_loc is its own network, so runs whose configs differ only in `MODEL_KEYS`
pretrain identical encoders.  `run.encoders_from` lets such a run load them instead of computing
them again (tools/compare.py does this for every model after the first).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from memonav_jax import configlib
from memonav_jax.checkpoint import CheckpointError

TREE_FILE, META_FILE = "encoders.msgpack", "encoders.json"
# the keys compare.py varies between models; none of them reaches either pretraining
MODEL_KEYS = frozenset({"agent.variant", "agent.graph", "agent.ltm", "agent.forgetting", "agent.goal_match",
                        "agent.goal_in_fusion"})
VISUAL = "visual_encoder"
# the policy modules that pretraining makes: F_vis, and its direction head where agent.direction_input keeps it
PRETRAINED_PARTS = (VISUAL, "direction_head")


def encoder_tree(variables: dict, loc_variables: dict) -> dict:
    """{"loc_variables", "visual_encoder": {collection: F_vis's part of it}, and "direction_head" likewise
    where the policy has it} of the policy variables."""
    parts = {part: {name: tree[part] for name, tree in variables.items() if part in tree} for part in PRETRAINED_PARTS}
    return {"loc_variables": loc_variables, **{part: trees for part, trees in parts.items() if trees}}


def with_encoders(variables: dict, tree: dict) -> dict:
    """The policy variables with F_vis's parts (and the direction head's) replaced by those of `tree`."""
    return {name: {**coll, **{part: tree[part][name] for part in PRETRAINED_PARTS if name in tree.get(part, {})}}
            for name, coll in variables.items()}


def save(run_dir: str | Path, config: dict, variables: dict, loc_variables: dict, metrics: dict) -> None:
    """Writes the run's encoders and the config (nested dict) that made them, each atomically and the
    tree last, so a run that finds the tree (tools/compare.py's encoder_source) finds both."""
    run_dir = Path(run_dir)
    data = serialization.to_bytes(jax.device_get(encoder_tree(variables, loc_variables)))
    meta = json.dumps({"config": config, "metrics": {k: float(v) for k, v in metrics.items()}}, indent=1)
    for name, content in ((META_FILE, meta.encode()), (TREE_FILE, data)):
        partial = run_dir / (name + ".partial")
        partial.write_bytes(content)
        os.replace(partial, run_dir / name)


def require(source: str | Path) -> Path:
    """`source` as a Path if it holds encoders; CheckpointError otherwise (checked before a job builds anything)."""
    source = Path(source)
    if not (source / META_FILE).is_file() or not (source / TREE_FILE).is_file():
        raise CheckpointError(f"run.encoders_from: {source} holds no {TREE_FILE} (a run writes it when its BC "
                              "starts, after its pretraining); give the directory of such a run, or drop the key")
    return source


def at_this_version(saved: dict) -> dict:
    """A saved nested config dict read at today's code: a key added since takes its default."""
    from memonav_jax.config import Config

    return configlib.to_dict(configlib.from_dict(Config, saved))


def load(source: str | Path, config: dict, ignored: frozenset[str], variables: dict,
         loc_variables: dict) -> tuple[dict, dict, dict]:
    """(policy variables with the source's F_vis, the source's F_loc variables, vis_pretrain's scores).

    `config`: this run's config as a nested dict; the source's may differ from it only in
    `MODEL_KEYS` and `ignored`.  `variables` / `loc_variables`: this run's fresh variables (the
    structure and shapes the source's must have).  Raises CheckpointError saying what is missing or different."""
    source = require(source)
    meta_path, tree_path = source / META_FILE, source / TREE_FILE
    try:
        meta = json.loads(meta_path.read_text())
        differing = sorted(configlib.changed_keys(at_this_version(meta["config"]), config) - MODEL_KEYS - ignored)
    except (OSError, ValueError, KeyError, TypeError, configlib.ConfigError) as exc:
        raise CheckpointError(f"run.encoders_from: {meta_path} is unreadable ({exc}); delete that run's "
                              f"{TREE_FILE} and {META_FILE} and pretrain again") from exc
    if differing:
        shown = ", ".join(differing[:8]) + (f" and {len(differing) - 8} more" if len(differing) > 8 else "")
        raise CheckpointError(f"run.encoders_from: {source} pretrained its encoders with another config ({shown} "
                              f"differ; only {', '.join(sorted(MODEL_KEYS))} may): its encoders are not the ones "
                              "this run would pretrain")
    like = jax.device_get(encoder_tree(variables, loc_variables))
    try:
        tree = serialization.from_bytes(like, tree_path.read_bytes())
    except Exception as exc:  # msgpack / structure errors have no common base class
        raise CheckpointError(f"run.encoders_from: {tree_path} cannot be read into this run's encoders "
                              f"({type(exc).__name__}: {exc}); it is corrupted or from another model size") from exc
    shapes = jax.tree_util.tree_map(np.shape, like), jax.tree_util.tree_map(np.shape, tree)
    if shapes[0] != shapes[1]:
        raise CheckpointError(f"run.encoders_from: the encoders in {tree_path} have other shapes than this run's")
    return with_encoders(variables, tree), tree["loc_variables"], meta["metrics"]
