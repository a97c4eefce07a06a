"""Orbax checkpoints of a run: the full train state (and rollout carry) plus JSON metadata.

Layout: `RUN_DIR/checkpoints/<step>/{state, meta, policy}` where `step` counts updates over all
stages, `meta` holds the stage, the stage's update count and the resolved config, and `policy`
(BC and PPO stages) holds just the policy and F_loc variables, so evaluation and export can read
them without rebuilding the training state.  Orbax writes each
step to a temporary folder and renames it when complete, so an interrupted save never replaces the
last good checkpoint.  Any failure to read is raised as `CheckpointError` with the path.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint is missing, partial, corrupted or does not match the run."""


class Checkpointer:
    """Saves and restores `(tree, meta)` pairs under `directory` (keeps the newest `keep`)."""

    def __init__(self, directory: str | os.PathLike, keep: int = 3, create: bool = True):
        self.directory = Path(directory).absolute()
        if not create and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint directory at {self.directory}")
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create, enable_async_checkpointing=False)
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta", "policy"))

    def save(self, step: int, tree: Any, meta: dict, policy: dict | None = None) -> None:
        """Writes checkpoint `step` (blocking, atomic); `policy` = {'variables', 'loc_variables'}."""
        items = dict(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta))
        if policy is not None:
            items["policy"] = ocp.args.StandardSave(policy)
        self.manager.save(step, args=ocp.args.Composite(**items), force=True)
        self.manager.wait_until_finished()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def restore_policy(self, step: int | None = None) -> tuple[dict, dict, int]:
        """(policy item, meta, step) of checkpoint `step`, default the latest that has a policy."""
        steps = [s for s in self.all_steps() if (self.directory / str(s) / "policy").is_dir()]
        if step is None:
            if not steps:
                raise CheckpointError(f"no checkpoint with a trained policy in {self.directory} "
                                      "(only F_loc pretraining ran?)")
            step = steps[-1]
        elif step not in steps:
            raise CheckpointError(f"checkpoint step {step} in {self.directory} has no policy; steps with one: {steps}")
        meta = self.read_meta(step)
        try:
            restored = self.manager.restore(step, args=ocp.args.Composite(policy=ocp.args.StandardRestore()))
        except Exception as exc:
            raise CheckpointError(f"cannot restore the policy of checkpoint {self.directory / str(step)}: "
                                  f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
        return restored["policy"], meta, step

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def read_meta(self, step: int | None = None) -> dict:
        """The metadata of checkpoint `step` (default: the latest)."""
        step = self._require_step(step)
        meta_file = self.directory / str(step) / "meta" / "metadata"
        try:
            return json.loads(meta_file.read_text())
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} has no readable metadata ({exc}); "
                                  "it is partial or corrupted — delete it to fall back to an earlier one") from exc

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restores checkpoint `step` (default latest) into the structure of `like`."""
        step = self._require_step(step)
        meta = self.read_meta(step)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like)
        try:
            restored = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as exc:  # orbax raises many types for damaged files
            raise CheckpointError(f"cannot restore checkpoint {self.directory / str(step)}: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from exc
        tree = restored["state"]
        check_finite_structure(like, tree, self.directory / str(step))
        return tree, meta

    def _require_step(self, step: int | None) -> int:
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        if not (self.directory / str(step)).is_dir():
            raise CheckpointError(f"checkpoint step {step} does not exist in {self.directory}")
        return step


def check_finite_structure(like: Any, tree: Any, where: Path) -> None:
    """Raises CheckpointError if `tree` differs from `like` in structure or shapes."""
    want = jax.tree_util.tree_structure(like)
    got = jax.tree_util.tree_structure(tree)
    if want != got:
        raise CheckpointError(f"checkpoint {where} does not match this run's state structure")
    for a, b in zip(jax.tree_util.tree_leaves(like), jax.tree_util.tree_leaves(tree)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"checkpoint {where} has an array of shape {np.shape(b)} where {np.shape(a)} was expected")


def run_finished(run_dir: str | Path) -> bool:
    """True when the run in `run_dir` has checkpointed the end of its last stage.

    False for a run stopped by `run.time_limit_s`, a preemption or a signal, and for a
    directory with no checkpoint."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return False
    checkpoints = Checkpointer(folder, create=False)
    if checkpoints.latest_step() is None:
        return False
    meta = checkpoints.read_meta()
    return bool(meta.get("completed")) and meta["stage"] == meta["config"]["run"]["stages"][-1]
